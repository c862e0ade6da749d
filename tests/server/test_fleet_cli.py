"""The fleet CLI against two live servers: one on SQLite, one on PostgreSQL (docs/cli.md).

Remotes, listing, show, export / import, copy (with its dry run and re-runs after an
interruption), merge, events, keys, and the exit code of each kind of failure.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from safetensors.numpy import save_file

from assetbridge.client.cli import EXIT
from assetbridge.server.cli import main
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, LiveServer
from tests.support.stores import make_database_url

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def servers(request, tmp_path_factory):
    """{"lite": SQLite server, "pg": PostgreSQL server}."""
    made = {}
    for name, kind in (("lite", "sqlite"), ("pg", "postgresql")):
        url = make_database_url(kind, tmp_path_factory.mktemp(name), request)
        made[name] = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY)).start()
    yield made
    for server in made.values():
        server.stop()


@pytest.fixture
def cli(servers, tmp_path, monkeypatch, capsys):
    """cli(*argv) -> (exit code, stdout, stderr), with remotes lite and pg in a fresh config file
    (keys in $LITE_KEY and $PG_KEY)."""
    monkeypatch.setenv("ASSETBRIDGE_CONFIG", str(tmp_path / "remotes.json"))
    monkeypatch.setenv("LITE_KEY", ADMIN_KEY)
    monkeypatch.setenv("PG_KEY", ADMIN_KEY)
    for var in ("ASSETBRIDGE_URL", "ASSETBRIDGE_KEY", "ASSETBRIDGE_API_KEY", "ASSETBRIDGE_DATABASE_URL"):
        monkeypatch.delenv(var, raising=False)

    def run(*argv: str) -> tuple[int, str, str]:
        code = main(list(argv))
        captured = capsys.readouterr()
        return code, captured.out, captured.err

    assert run("remote", "add", "lite", servers["lite"].url, "--key-env", "LITE_KEY")[0] == 0
    assert run("remote", "add", "pg", servers["pg"].url, "--key-env", "PG_KEY")[0] == 0
    return run


def _seed(server, name: str, n: int, k_max: int = 6, seed: int = 0) -> None:
    rng = np.random.default_rng(seed)
    with server.client() as admin:
        make_library(admin, name, k_max=k_max)
        for i in range(n):
            r = admin.post(f"/v1/libraries/{name}/assets", json=asset_body(rng, agent_id=f"robot-{i % 3}"))
            assert r.status_code == 201, r.text


def _library(server, name: str) -> dict:
    with server.client() as admin:
        r = admin.get(f"/v1/libraries/{name}")
        assert r.status_code == 200, r.text
        return r.json()


def test_remote_file_holds_no_key_and_is_private(cli, tmp_path):
    path = tmp_path / "remotes.json"
    assert path.stat().st_mode & 0o777 == 0o600
    assert ADMIN_KEY not in path.read_text()
    code, out, _ = cli("remote", "list", "--json")
    assert code == 0
    assert {r["name"]: r["key_env"] for r in json.loads(out)} == {"lite": "LITE_KEY", "pg": "PG_KEY"}
    code, _, err = cli("remote", "add", "lite", "http://127.0.0.1:1", "--key-env", "X")
    assert code == EXIT["usage"] and "--replace" in err
    code, _, err = cli("remote", "add", "bad name", "http://127.0.0.1:1")
    assert code == EXIT["usage"] and "remote name" in err
    code, _, err = cli("remote", "add", "other", "ftp://x", "--key-env", "X")
    assert code == EXIT["usage"] and "URL" in err
    code, _, err = cli("remote", "add", "other", "http://x", "--key-env", "not-a-var")
    assert code == EXIT["usage"] and "environment variable" in err


def test_list_show_export_import(cli, servers, lib_name, tmp_path):
    _seed(servers["lite"], lib_name, 9)
    code, out, _ = cli("libraries", "list", "-r", "lite", "--json")
    assert code == 0 and lib_name in {item["name"] for item in json.loads(out)}
    code, out, _ = cli("library", "show", f"lite:{lib_name}")
    assert code == 0 and "size 6 / k_max 6" in out and "asset_merged" in out

    target = tmp_path / "lib.safetensors"
    code, out, _ = cli("library", "export", f"lite:{lib_name}", "-o", str(target), "--json")
    assert code == 0
    exported = json.loads(out)
    assert exported["sha256"] == hashlib.sha256(target.read_bytes()).hexdigest()
    assert exported["version"] == _library(servers["lite"], lib_name)["version"]
    assert exported["size"] == 6

    code, _, err = cli("library", "import", f"pg:{lib_name}", str(target))
    assert code == EXIT["not_found"] and "--create" in err
    code, out, _ = cli("library", "import", f"pg:{lib_name}", str(target), "--create", "--json")
    assert code == 0 and json.loads(out)["created"] is True and json.loads(out)["added"] == 6
    copied = _library(servers["pg"], lib_name)
    assert (copied["size"], copied["submissions"], copied["k_max"]) == (6, 9, 6)
    code, _, err = cli("library", "import", f"pg:{lib_name}", str(target))
    assert code == EXIT["conflict"] and "already imported" in err
    # another export of the same version is another file (its export time differs), the same assets
    again = tmp_path / "again.safetensors"
    assert cli("library", "export", f"lite:{lib_name}", "-o", str(again))[0] == 0
    assert hashlib.sha256(again.read_bytes()).hexdigest() != exported["sha256"]
    code, _, err = cli("library", "import", f"pg:{lib_name}", str(again))
    assert code == EXIT["conflict"] and f"version {exported['version']} of library" in err
    assert _library(servers["pg"], lib_name)["submissions"] == 9
    code, out, _ = cli("library", "import", f"pg:{lib_name}", str(again), "--force", "--json")
    assert code == 0 and _library(servers["pg"], lib_name)["submissions"] == 18


def test_names_holding_control_characters_reach_the_terminal_escaped(cli, servers, lib_name):
    """The server refuses control characters in new names, but a database written before it did (or
    another server) may hold them: the CLI prints them as escapes, never as commands to the terminal
    (a title change, a cleared screen, a forged line); --json carries them intact, escaped by JSON."""
    import sqlalchemy

    from assetbridge.client.cli import _table

    _seed(servers["lite"], lib_name, 2)
    hostile = "duet\x1b]0;owned\x07\x1b[2J\nforged line\x9b\u202e"
    engine = sqlalchemy.create_engine(servers["lite"].settings.database_url)
    with engine.begin() as conn:
        update = sqlalchemy.text("update libraries set feature_space = :space where name = :name")
        conn.execute(update, {"space": hostile, "name": lib_name})
    engine.dispose()
    code, out, _ = cli("library", "show", f"lite:{lib_name}")
    assert code == 0 and not any(ch in out for ch in "\x1b\x07\x9b\u202e"), repr(out)
    assert "feature space duet\\x1b]0;owned\\x07\\x1b[2J\\nforged line\\x9b\\u202e " in out
    code, out, _ = cli("library", "show", f"lite:{lib_name}", "--json")
    assert code == 0 and json.loads(out)["library"]["feature_space"] == hostile and "\x1b" not in out
    assert _table([["a\x1b[31mb", "x\ny"]], ["A", "B"]).splitlines() == ["A" + " " * 11 + "B", "a\\x1b[31mb  x\\ny"]


def test_copy_dry_run_agrees_with_the_copy(cli, servers, lib_name):
    _seed(servers["lite"], lib_name, 14, k_max=8, seed=1)
    _seed(servers["pg"], lib_name, 5, k_max=8, seed=2)  # the target already holds assets
    code, out, _ = cli("library", "copy", f"lite:{lib_name}", f"pg:{lib_name}", "--dry-run", "--json")
    assert code == 0
    plan = json.loads(out)
    assert plan["dry_run"] is True and plan["added"] + plan["merged"] == 8
    assert _library(servers["pg"], lib_name)["size"] == 5  # nothing changed
    code, out, _ = cli("library", "copy", f"lite:{lib_name}", f"pg:{lib_name}", "--json")
    assert code == 0
    done = json.loads(out)
    assert (done["added"], done["merged"]) == (plan["added"], plan["merged"])
    after = _library(servers["pg"], lib_name)
    assert after["size"] == plan["size_after"]
    assert after["submissions"] == 5 + 14


def test_a_rerun_copy_lands_exactly_once(cli, servers, lib_name):
    _seed(servers["pg"], lib_name, 7, seed=3)
    source, target = f"pg:{lib_name}", f"lite:{lib_name}-copy"
    assert cli("library", "copy", source, target, "--create")[0] == 0
    code, out, _ = cli("library", "copy", source, target, "--json")  # the same source version again
    assert code == 0 and json.loads(out)["already_copied"] is True
    assert _library(servers["lite"], f"{lib_name}-copy")["submissions"] == 7
    # a new source version is a new copy
    with servers["pg"].client() as admin:
        admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(np.random.default_rng(9)))
    code, out, _ = cli("library", "copy", source, target, "--json")
    assert code == 0 and json.loads(out)["already_copied"] is False
    assert _library(servers["lite"], f"{lib_name}-copy")["submissions"] == 7 + 8


def _cli_process(args: list[str], env: dict) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "assetbridge.server.cli", *args],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


@pytest.mark.parametrize("kill_after", [0.05, 0.4, 1.0])
def test_an_interrupted_copy_rerun_lands_exactly_once(cli, servers, lib_name, kill_after):
    """The copy is killed (SIGKILL) at some point of its run, then run again to the end: the
    target holds the source's submissions once, whenever the kill came."""
    _seed(servers["lite"], lib_name, 10, seed=4)
    args = ["library", "copy", f"lite:{lib_name}", f"pg:{lib_name}", "--create"]
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    first = _cli_process(args, env)
    time.sleep(kill_after)
    first.send_signal(signal.SIGKILL)
    first.communicate(timeout=30)
    again = _cli_process([*args, "--json"], env)
    out, err = again.communicate(timeout=60)
    assert again.returncode == 0, err
    assert _library(servers["pg"], lib_name)["submissions"] == 10


def test_merge_events_and_keys(cli, servers, lib_name, monkeypatch):
    _seed(servers["lite"], lib_name, 4, seed=5)
    _seed(servers["lite"], f"{lib_name}-b", 3, seed=6)
    code, out, _ = cli("library", "merge", f"lite:{lib_name}", "--from", f"{lib_name}-b", "--json")
    assert code == 0 and json.loads(out)["added"] + json.loads(out)["merged"] == 3
    code, out, _ = cli("events", f"lite:{lib_name}", "--kind", "merged_from", "--json")
    assert code == 0 and [e["kind"] for e in json.loads(out)] == ["merged_from"]
    code, out, _ = cli("events", f"lite:{lib_name}", "--kind", "asset_added", "--kind", "merged_from", "--json")
    kinds = {e["kind"] for e in json.loads(out)}
    assert kinds <= {"asset_added", "merged_from"} and "merged_from" in kinds
    code, out, _ = cli("events", f"lite:{lib_name}", "--since", "2999-01-01T00:00:00", "--json")
    assert code == 0 and json.loads(out) == []
    code, out, _ = cli("events", f"lite:{lib_name}", "--since", "2000-01-01T00:00:00+00:00", "--json")
    assert len(json.loads(out)) >= 5

    code, out, _ = cli("keys", "create", "--role", "agent", "--libraries", lib_name, "-r", "lite", "--json")
    assert code == 0
    created = json.loads(out)
    code, out, _ = cli("keys", "list", "-r", "lite", "--json")
    assert created["id"] in {k["id"] for k in json.loads(out)}
    # the agent key may not export: 403
    code, _, _ = cli("remote", "add", "agent", servers["lite"].url, "--key-env", "AGENT_KEY")
    monkeypatch.setenv("AGENT_KEY", created["key"])
    code, _, err = cli("library", "export", f"agent:{lib_name}", "-o", os.devnull)
    assert code == EXIT["forbidden"], err
    code, _, _ = cli("keys", "revoke", created["id"], "-r", "lite")
    assert code == 0
    code, out, _ = cli("keys", "list", "-r", "lite", "--json")
    assert created["id"] not in {k["id"] for k in json.loads(out)}


def test_events_follow_prints_new_events(servers, lib_name, tmp_path):
    _seed(servers["lite"], lib_name, 1, seed=7)
    config = tmp_path / "remotes.json"
    env = {**os.environ, "PYTHONPATH": str(ROOT), "ASSETBRIDGE_CONFIG": str(config), "LITE_KEY": ADMIN_KEY}
    assert (
        subprocess.run(
            [
                sys.executable,
                "-m",
                "assetbridge.server.cli",
                "remote",
                "add",
                "lite",
                servers["lite"].url,
                "--key-env",
                "LITE_KEY",
            ],
            env=env,
            capture_output=True,
        ).returncode
        == 0
    )
    follower = _cli_process(["events", f"lite:{lib_name}", "--follow", "--json", "--interval", "0.1"], env)
    try:
        first = [json.loads(follower.stdout.readline())["kind"] for _ in range(2)]
        assert first == ["library_created", "asset_added"]
        with servers["lite"].client() as admin:
            admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(np.random.default_rng(8)))
        assert json.loads(follower.stdout.readline())["kind"] in ("asset_added", "asset_merged")
    finally:
        follower.kill()
        follower.communicate(timeout=10)


def test_exit_codes_name_the_problem(cli, servers, lib_name, tmp_path, monkeypatch):
    _seed(servers["lite"], lib_name, 2)
    code, _, err = cli("library", "show", "lite:no-such-library")
    assert code == EXIT["not_found"] and "404" in err
    monkeypatch.setenv("LITE_KEY", "wrong")
    code, _, err = cli("library", "show", f"lite:{lib_name}")
    assert code == EXIT["unauthorized"] and "401" in err
    monkeypatch.setenv("LITE_KEY", ADMIN_KEY)
    cli("remote", "add", "down", "http://127.0.0.1:9", "--key-env", "LITE_KEY")
    code, _, err = cli("libraries", "list", "-r", "down")
    assert code == EXIT["unreachable"] and "cannot reach" in err
    code, _, err = cli("library", "show", "nowhere:x")
    assert code == EXIT["usage"] and "no remote named 'nowhere'" in err
    # a file of another width does not fit: 422 naming the body
    other = f"{lib_name}-wide"
    with servers["lite"].client() as admin:
        make_library(admin, other, dim=4)
    wide = tmp_path / "wide.safetensors"
    assert cli("library", "export", f"lite:{other}", "-o", str(wide))[0] == 0
    code, _, err = cli("library", "import", f"lite:{lib_name}", str(wide))
    assert code == EXIT["invalid"] and "422" in err and "body" in err
    code, _, err = cli("library", "import", f"lite:{lib_name}", str(tmp_path / "missing.safetensors"))
    assert code == EXIT["failed"] and "cannot read" in err
    junk = tmp_path / "junk"
    junk.write_bytes(b"not a library")
    code, _, err = cli("library", "import", f"lite:{lib_name}", str(junk))
    assert code == EXIT["invalid"] and "not a library file" in err


def test_the_cli_runs_without_torch(servers, tmp_path):
    """`assetbridge libraries list` and the HTTP client with torch made unimportable."""
    script = (
        "import sys\n"
        "class Block:\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name == 'torch' or name.startswith('torch.'):\n"
        "            raise ImportError('torch is blocked in this test')\n"
        "sys.meta_path.insert(0, Block())\n"
        "import assetbridge.client.http\n"
        "from assetbridge.server.cli import main\n"
        "code = main(['libraries', 'list', '--json'])\n"
        "assert 'torch' not in sys.modules\n"
        "sys.exit(code)\n"
    )
    env = {
        **os.environ,
        "PYTHONPATH": str(ROOT),
        "ASSETBRIDGE_URL": servers["lite"].url,
        "ASSETBRIDGE_KEY": ADMIN_KEY,
        "ASSETBRIDGE_CONFIG": str(tmp_path / "none.json"),
    }
    run = subprocess.run([sys.executable, "-c", script], env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert isinstance(json.loads(run.stdout), list)


# ---- a library's whole lifecycle from the command line -----------------------------------


@pytest.mark.parametrize("remote", ["lite", "pg"])
def test_library_create_settings_and_delete(cli, servers, remote, tmp_path, monkeypatch):
    name = f"life-{remote}"
    stats = np.concatenate([np.zeros((2, 8)), np.ones((2, 8))], axis=1).astype(np.float32)
    stats[1, :8] = 0.5
    prior = np.array([0.3, 0.09, 0.61])
    save_file({"source_stats": stats, "source_actions": prior}, tmp_path / "source.safetensors")
    code, out, err = cli(
        "library", "create", f"{remote}:{name}", "--feature-space", "test@1", "--dim", "8", "--prompt-len", "2",
        "--k-max", "8", "--max-uncertainty", "5", "--source-stats", str(tmp_path / "source.safetensors"), "--json",
    )  # fmt: skip
    assert code == 0, err
    made = json.loads(out)
    assert (made["k_max"], made["admission"]["max_uncertainty"], made["admission"]["max_prompt_norm"]) == (8, 5, None)
    with servers[remote].client() as admin:
        got = admin.get(f"/v1/libraries/{name}/source-stats", params={"encoding": "list"}).json()
    assert "layers" in got, got
    rows = np.array([layer["mean"] + layer["std"] for layer in got["layers"]])
    assert np.allclose(rows, stats) and np.allclose(got["actions"], prior)
    assert (
        cli("library", "create", f"{remote}:{name}", "--feature-space", "x@1", "--dim", "8", "--prompt-len", "2")[0]
        == EXIT["conflict"]
    )

    rng = np.random.default_rng(1)
    with servers[remote].client() as admin:
        for _ in range(6):
            assert admin.post(f"/v1/libraries/{name}/assets", json=asset_body(rng, uncertainty=1.0)).status_code == 201
    code, out, err = cli("library", "settings", f"{remote}:{name}", "--k-max", "4", "--max-prompt-norm", "50")
    assert code == 0, err
    assert "k_max 8 -> 4" in out and "max_prompt_norm None -> 50.0" in out and "2 assets merged to fit" in out
    after = _library(servers[remote], name)
    assert after["k_max"] == 4 and after["size"] == 4
    assert after["admission"]["max_prompt_norm"] == 50 and after["admission"]["max_uncertainty"] == 5  # kept
    code, out, err = cli("library", "settings", f"{remote}:{name}", "--max-uncertainty", "off", "--json")
    assert code == 0 and json.loads(out)["admission"]["max_uncertainty"] is None, err

    # refusals change nothing and say why
    assert cli("library", "settings", f"{remote}:{name}")[0] == EXIT["usage"]
    code, _, err = cli("library", "settings", f"{remote}:{name}", "--k-max", "0")
    assert code == EXIT["invalid"] and "k_max" in err
    assert _library(servers[remote], name)["k_max"] == 4

    monkeypatch.setattr("sys.stdin", __import__("io").StringIO(""))  # not a terminal: no one to ask
    code, _, err = cli("library", "delete", f"{remote}:{name}")
    assert code == EXIT["usage"] and "--yes" in err
    assert _library(servers[remote], name)["size"] == 4
    code, out, err = cli("library", "delete", f"{remote}:{name}", "--yes", "--json")
    assert code == 0 and json.loads(out) == {"deleted": name}, err
    assert cli("library", "show", f"{remote}:{name}")[0] == EXIT["not_found"]


def test_library_create_refuses_bad_source_statistics_and_creates_nothing(cli, servers, tmp_path):
    save_file({"source_stats": np.zeros((2, 9), dtype=np.float32)}, tmp_path / "wrong.safetensors")
    (tmp_path / "negative.json").write_text(json.dumps({"layers": [{"mean": [0.0] * 8, "std": [-1.0] * 8}]}))
    (tmp_path / "garbage.json").write_text("{not json")
    row = {"mean": [0.0] * 8, "std": [1.0] * 8}
    (tmp_path / "prior.json").write_text(json.dumps({"layers": [row], "actions": [0.5, 0.0, 0.5]}))
    for bad, says in (
        ("wrong.safetensors", "expected [M, 16]"),
        ("prior.json", "action prior"),
        ("negative.json", "std >= 0"),
        ("garbage.json", "cannot read"),
    ):
        code, _, err = cli(
            "library", "create", "lite:never", "--feature-space", "t@1", "--dim", "8", "--prompt-len", "2",
            "--source-stats", str(tmp_path / bad),
        )  # fmt: skip
        assert code == EXIT["invalid"] and says in err, (bad, err)
    assert cli("library", "show", "lite:never")[0] == EXIT["not_found"]


def test_libraries_export_all_and_import_restore_every_library(cli, request, tmp_path_factory, tmp_path):
    """Every library, its settings (the admission checks included, which no library file holds), its
    assets and its source statistics, from a SQLite deployment into a PostgreSQL one; again: nothing."""
    made = {}
    for name, kind in (("src", "sqlite"), ("dst", "postgresql")):
        url = make_database_url(kind, tmp_path_factory.mktemp(f"backup-{name}"), request)
        made[name] = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY)).start()
    try:
        rng = np.random.default_rng(2)
        with made["src"].client() as admin:
            make_library(admin, "cams", k_max=5, admission={"max_prompt_norm": 40.0})
            make_library(admin, "arms", k_max=3, lam=0.2)
            admin.put("/v1/libraries/cams/source-stats", json={"layers": [{"mean": [0.1] * 8, "std": [1.0] * 8}]})
            for name, n in (("cams", 4), ("arms", 5)):
                for _ in range(n):
                    admin.post(f"/v1/libraries/{name}/assets", json=asset_body(rng))
        for name in made:
            assert cli("remote", "add", name, made[name].url, "--key-env", "LITE_KEY")[0] == 0
        folder = tmp_path / "backup"
        code, out, err = cli("libraries", "export", "--all", str(folder), "-r", "src")
        assert code == 0 and "wrote 2 libraries (7 assets)" in out, err
        assert sorted(p.name for p in folder.iterdir()) == ["arms.safetensors", "cams.safetensors", "manifest.json"]

        code, out, err = cli("libraries", "import", str(folder), "-r", "dst")
        assert code == 0 and "cams (created): 4 added" in out and "arms (created): 3 added" in out, err
        for name in ("cams", "arms"):
            with made["src"].client() as a, made["dst"].client() as b:
                before, after = a.get(f"/v1/libraries/{name}").json(), b.get(f"/v1/libraries/{name}").json()
                for field in (
                    "feature_space",
                    "dim",
                    "prompt_len",
                    "k_max",
                    "lam",
                    "tau",
                    "merge_rule",
                    "admission",
                    "size",
                ):
                    assert before[field] == after[field], (name, field)
                assert _prompts(a, name) == _prompts(b, name), name
        with made["dst"].client() as b:
            stats = b.get("/v1/libraries/cams/source-stats", params={"encoding": "list"}).json()
            assert stats["layers"][0]["mean"][0] == pytest.approx(0.1)

        code, out, err = cli("libraries", "import", str(folder), "-r", "dst")
        assert code == 0 and out.count("already imported, nothing added") == 2, (out, err)

        (folder / "arms.safetensors").write_bytes((folder / "arms.safetensors").read_bytes()[:-1] + b"\0")
        code, _, err = cli("libraries", "import", str(folder), "-r", "dst", "--force")
        assert code == EXIT["invalid"] and "does not match its sha256" in err
        with made["dst"].client() as b:
            assert b.get("/v1/libraries/arms").json()["size"] == 3  # nothing was sent
    finally:
        for server in made.values():
            server.stop()


def _prompts(client, name: str) -> list[tuple[float, ...]]:
    """A library's prompts, as a sorted list (ids may differ between deployments; the tensors may not)."""
    page = client.get(f"/v1/libraries/{name}/assets", params={"include": "tensors", "encoding": "list"}).json()
    return sorted(tuple(np.round(np.asarray(item["prompt"], dtype=float).ravel(), 5)) for item in page["items"])

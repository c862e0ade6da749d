"""Versions side by side, through the real HTTP stack (docs/compatibility.md):

- the previous release's client and CLI (0.1.0, installed from this repository's history) against
  this server: create -> submit -> bridge -> export -> events;
- this client, CLI and console against a newer server: a test-only layer around this app that adds
  a field to every answer, an event kind, a key role, a snapshot reason and an admission check this
  version does not know;
- a server that serves only newer clients, and a newer client that asks for what this server lacks.
"""

from __future__ import annotations

import json
import subprocess
from datetime import UTC, datetime

import httpx
import numpy as np
import pytest

from assetbridge.client import AssetBridgeClient, ClientTooOld
from assetbridge.schemas import __version__
from assetbridge.server.cli import main
from assetbridge.server.settings import Settings
from tests.support import browser
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, LiveServer

NEXT = "9.0.0"  # the newer server's version
EXTRA = {"added_in_9": {"note": "a field this client does not know"}}


class NewerServer:
    """This app as a newer version would answer: every JSON object at the top of an answer, and each
    of its `items`, gains a field; the events page an event of a new kind, the key list a key of a
    new role, the snapshot list a new reason, a library's admission a new check. A PATCH that sends
    that check back has it taken off before this app sees it, and recorded in `patched`."""

    def __init__(self, app) -> None:
        self.app = app
        self.patched: list[dict] = []

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        path, method = scope["path"], scope["method"]
        if method == "PATCH":
            receive = await self._strip_new_check(receive)
        start: dict = {}
        chunks: list[bytes] = []

        async def rewrite(message):
            if message["type"] == "http.response.start":
                start.update(message)
                return None
            chunks.append(message.get("body", b""))
            if message.get("more_body"):
                return None
            body = b"".join(chunks)
            headers = [
                (k, v) for k, v in start.get("headers", []) if k not in (b"content-length", b"assetbridge-server")
            ]
            if dict(headers).get(b"content-type", b"").startswith(b"application/json") and body:
                body = json.dumps(self._newer(path, method, json.loads(body))).encode()
            headers += [(b"content-length", str(len(body)).encode()), (b"assetbridge-server", NEXT.encode())]
            await send({**start, "headers": headers})
            await send({"type": "http.response.body", "body": body})

        await self.app(scope, receive, rewrite)

    def _newer(self, path: str, method: str, data):
        if isinstance(data, list) and path.endswith("/snapshots"):
            return [{**s, **EXTRA, "reason": "before_compaction"} for s in data]
        if isinstance(data, list) and path == "/v1/keys":
            return [
                *[{**k, **EXTRA} for k in data],
                {"id": "k-auditor", "role": "auditor", "libraries": None, "created_at": _now()},
            ]
        if not isinstance(data, dict) or "detail" in data:
            return data
        data = {**data, **EXTRA}
        if isinstance(data.get("admission"), dict):
            data["admission"] = {**data["admission"], "max_staleness_days": 30}
        if isinstance(data.get("items"), list):
            items = [{**i, **EXTRA} if isinstance(i, dict) else i for i in data["items"]]
            for item in items:
                if isinstance(item.get("admission"), dict):
                    item["admission"] = {**item["admission"], "max_staleness_days": 30}
            if path.endswith("/events"):
                items.append(
                    {"id": 10**9, "library": path.split("/")[3], "kind": "asset_promoted", "actor": "k-auditor",
                     "detail": {"asset": "a1", "tier": "gold"}, "created_at": _now(), **EXTRA}
                )  # fmt: skip
            data["items"] = items
        return data

    async def _strip_new_check(self, receive):
        chunks, more = [], True
        while more:
            message = await receive()
            chunks.append(message.get("body", b""))
            more = message.get("more_body", False)
        body = json.loads(b"".join(chunks) or b"{}")
        self.patched.append(json.loads(json.dumps(body)))
        if isinstance(body.get("admission"), dict):
            body["admission"].pop("max_staleness_days", None)
        sent = json.dumps(body).encode()
        done = False

        async def replay():
            nonlocal done
            if done:
                return {"type": "http.disconnect"}
            done = True
            return {"type": "http.request", "body": sent, "more_body": False}

        return replay


def _now() -> str:
    return datetime.now(UTC).isoformat()


@pytest.fixture(scope="module")
def newer(tmp_path_factory):
    layer: dict = {}

    def wrap(app):
        layer["newer"] = NewerServer(app)
        return layer["newer"]

    url = f"sqlite:///{tmp_path_factory.mktemp('newer') / 'a.db'}"
    server = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY), wrap=wrap).start()
    yield server, layer["newer"]
    server.stop()


def test_this_client_reads_a_newer_server(newer):
    server, layer = newer
    rng = np.random.default_rng(0)
    with AssetBridgeClient(server.url, ADMIN_KEY) as client:
        made = client.create_library("future", "test@1", 8, prompt_len=2, k_max=4)
        assert "added_in_9" not in made.model_dump()  # a field it does not know is ignored
        assert made.admission.model_extra == {"max_staleness_days": 30}  # a check it does not know, kept
        for _ in range(5):
            client.submit_asset("future", rng.normal(size=(2, 8)), rng.normal(size=8), np.ones(8), 1.0)
        bridge = client.bridge("future", np.zeros(8), np.ones(8))
        assert bridge.prompt.shape == (2, 8)
        assert len(client.export_library("future")) > 0
        kinds = [e.kind for e in client.events("future", limit=100).items]
        assert "asset_promoted" in kinds and "library_created" in kinds  # shown as it came
        assert "auditor" in [k.role for k in client.list_keys()]
        client.create_snapshot("future")
        assert [s.reason for s in client.list_snapshots("future")] == ["before_compaction"]
        assert client.server_version() == __version__  # /healthz's own field (this app's)


def test_this_cli_reads_a_newer_server_and_keeps_what_it_does_not_know(newer, monkeypatch, capsys, tmp_path):
    server, layer = newer
    monkeypatch.setenv("ASSETBRIDGE_CONFIG", str(tmp_path / "remotes.json"))
    monkeypatch.setenv("NEXT_KEY", ADMIN_KEY)

    def cli(*argv):
        code = main(list(argv))
        out = capsys.readouterr()
        return code, out.out, out.err

    with server.client() as admin:
        make_library(admin, "cli-future", k_max=6)
        admin.post("/v1/libraries/cli-future/assets", json=asset_body(np.random.default_rng(1)))
    assert cli("remote", "add", "next", server.url, "--key-env", "NEXT_KEY")[0] == 0
    code, out, err = cli("events", "next:cli-future")
    assert code == 0 and "asset_promoted" in out and "tier=gold" in out, err
    code, out, err = cli("keys", "list", "-r", "next")
    assert code == 0 and "auditor" in out, err
    code, out, err = cli("library", "show", "next:cli-future", "--json")
    assert code == 0 and json.loads(out)["library"]["admission"]["max_staleness_days"] == 30, err
    code, out, err = cli("library", "settings", "next:cli-future", "--max-prompt-norm", "40")
    assert code == 0, err
    sent = layer.patched[-1]["admission"]
    assert sent["max_staleness_days"] == 30 and sent["max_prompt_norm"] == 40  # the unknown check went back


def test_this_console_shows_a_newer_servers_values_as_they_came(newer):
    server, _ = newer
    with server.client() as admin:
        make_library(admin, "console-future", k_max=6)
    browser.require()
    driver = browser.chromium()
    try:
        browser.sign_in(driver, server.url, ADMIN_KEY)
        browser.visit(driver, server.url + "/console/#/library/console-future/activity")
        browser.wait_for(driver, lambda d: "asset_promoted" in d.find_element("tag name", "body").text, what="new kind")
        browser.visit(driver, server.url + "/console/#/keys")
        browser.wait_for(driver, lambda d: "auditor" in d.find_element("tag name", "body").text, what="new role")
        problems = [e["message"] for e in driver.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
        assert not problems, problems
    finally:
        driver.quit()


@pytest.mark.slow
def test_the_previous_release_works_against_this_server(previous_release, tmp_path):
    """0.1.0's client, as a robot in the field runs it, and its CLI, against this version's server."""
    server = LiveServer(Settings(database_url=f"sqlite:///{tmp_path / 'a.db'}", admin_key=ADMIN_KEY)).start()
    script = f"""
import numpy as np
from assetbridge.client import AssetBridgeClient
rng = np.random.default_rng(0)
with AssetBridgeClient({server.url!r}, {ADMIN_KEY!r}) as c:
    c.create_library("field", "test@1", 8, prompt_len=2, k_max=4)
    for _ in range(5):
        c.submit_asset("field", rng.normal(size=(2, 8)), rng.normal(size=8), np.ones(8), 1.0)
    b = c.bridge("field", np.zeros(8), np.ones(8))
    assert b.prompt.shape == (2, 8)
    assert len(c.export_library("field")) > 0
    kinds = [e.kind for e in c.events("field", limit=100).items]
    assert kinds[0] == "library_created" and "asset_merged" in kinds, kinds
    c.create_snapshot("field")
    assert [s.reason for s in c.list_snapshots("field")] == ["manual"]
    assert [k.role for k in c.list_keys()] == []
    print("old client ok", c.get_library("field").size)
"""
    try:
        out = subprocess.run(
            [*previous_release.interpreter, "-c", script],
            capture_output=True,
            text=True,
            env=previous_release.env,
            cwd=previous_release.site,
            timeout=300,
        )
        assert out.returncode == 0 and "old client ok 4" in out.stdout, out.stderr[-3000:]
        env = {
            "ASSETBRIDGE_URL": server.url,
            "ASSETBRIDGE_KEY": ADMIN_KEY,
            "ASSETBRIDGE_CONFIG": str(tmp_path / "r.json"),
        }
        for argv in (("libraries", "list", "--json"), ("library", "show", "field"), ("events", "field", "--json")):
            ran = previous_release.run(*argv, env=env, timeout=120)
            assert ran.returncode == 0, (argv, ran.stderr[-2000:])
        exported = previous_release.run("library", "export", "field", "-o", str(tmp_path / "f.safetensors"), env=env)
        assert exported.returncode == 0 and (tmp_path / "f.safetensors").stat().st_size > 0, exported.stderr
    finally:
        server.stop()


def test_a_server_refuses_clients_older_than_it_serves(tmp_path, monkeypatch, capsys):
    server = LiveServer(
        Settings(database_url=f"sqlite:///{tmp_path / 'a.db'}", admin_key=ADMIN_KEY, oldest_client=NEXT)
    ).start()
    try:
        with AssetBridgeClient(server.url, ADMIN_KEY) as client:
            with pytest.raises(ClientTooOld) as refused:
                client.list_libraries()
            assert refused.value.status == 426
            assert f"serves clients from {NEXT} on; this client is {__version__}" in refused.value.message
            assert client.healthz()["status"] == "ok"  # health checks are never refused
        anonymous = httpx.get(server.url + "/v1/libraries", headers={"Authorization": f"Bearer {ADMIN_KEY}"})
        assert anonymous.status_code == 200  # a client that does not say its version is served
        monkeypatch.setenv("ASSETBRIDGE_URL", server.url)
        monkeypatch.setenv("ASSETBRIDGE_KEY", ADMIN_KEY)
        monkeypatch.setenv("ASSETBRIDGE_CONFIG", str(tmp_path / "r.json"))
        assert main(["libraries", "list"]) == 10
        assert "upgrade the client" in capsys.readouterr().err
    finally:
        server.stop()
    with pytest.raises(ValueError, match="oldest_client"):
        Settings(database_url="sqlite://", oldest_client="soon")


def test_a_newer_client_is_told_what_this_server_lacks(server):
    newer = {"Authorization": f"Bearer {ADMIN_KEY}", "Assetbridge-Client": "9.9.9"}
    same = {**newer, "Assetbridge-Client": __version__}
    body = {"name": "hinted", "feature_space": "t@1", "dim": 8, "prompt_len": 2, "retention_days": 7}
    r = httpx.post(server.url + "/v1/libraries", json=body, headers=newer)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "retention_days"]
    assert f"this server is {__version__}, older than the client's 9.9.9" in r.json()["detail"][0]["msg"]
    assert "older than" not in httpx.post(server.url + "/v1/libraries", json=body, headers=same).text
    missing = httpx.get(server.url + "/v1/libraries/x/lineage", headers=newer)
    assert missing.status_code == 404 and "older than the client's 9.9.9" in missing.json()["detail"]
    for response in (r, missing, httpx.get(server.url + "/healthz")):
        assert response.headers["assetbridge-server"] == __version__

"""The torch-free client and CLI, end to end against a live server, as a plain script: it runs on
whatever Python `assetbridge[cli]` is installed for (3.9 - 3.13; tests/client/test_python_versions.py
runs it on each), with nothing but the package and the standard library.

    python client_suite.py SERVER_URL ADMIN_KEY WORK_DIR

Exits 0 after printing "ok: N checks", or with the first failed check's traceback.
"""

import asyncio
import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import numpy as np

import assetbridge.client as client_package
from assetbridge.client import (
    AssetBridgeClient,
    AsyncAssetBridgeClient,
    CachedRemoteLibrary,
    LocalLibrary,
    NotFound,
    RemoteLibrary,
    Unauthorized,
)
from assetbridge.client.cli import EXIT
from assetbridge.schemas import __version__

CHECKS = []


def check(condition, what):
    assert condition, what
    CHECKS.append(what)


def cli(*argv, env):
    out = subprocess.run(
        [sys.executable, "-m", "assetbridge.server.cli", *argv], capture_output=True, text=True, env=env, timeout=120
    )
    return out.returncode, out.stdout, out.stderr


def main(url, key, work):
    work = Path(work)
    rng = np.random.default_rng(0)
    name = "portable-" + uuid.uuid4().hex[:8]
    dim, length = 8, 2
    check("torch" not in sys.modules, "the client imports without torch")
    check(client_package.__version__ == __version__, "__version__")

    with AssetBridgeClient(url, key) as admin:
        check(admin.healthz()["status"] == "ok", "healthz")
        made = admin.create_library(
            name, "portable@1", dim, prompt_len=length, k_max=6, admission={"max_prompt_norm": 100.0}
        )
        check(made.k_max == 6 and made.admission.max_prompt_norm == 100.0, "create_library")
        admin.put_source_stats(name, np.concatenate([np.zeros((1, dim)), np.ones((1, dim))], axis=1))
        check(admin.get_source_stats(name).shape == (1, 2 * dim), "source statistics round trip")
        for i in range(8):
            admin.submit_asset(
                name, rng.normal(size=(length, dim)), rng.normal(size=dim), rng.uniform(0.5, 1.5, size=dim), 1.0,
                agent_id=f"robot-{i % 2}",
            )  # fmt: skip
        library = admin.get_library(name)
        check(library.size == 6 and library.submissions == 8, "submissions under the budget")
        bridge = admin.bridge(name, np.zeros(dim), np.ones(dim))
        check(bridge.prompt.shape == (length, dim) and abs(sum(bridge.weights.values()) - 1) < 1e-4, "bridge")
        many = admin.bridges(name, np.concatenate([np.zeros((3, dim)), np.ones((3, dim))], axis=1))
        check(len(many) == 3, "batched bridges")
        data = admin.export_library(name)
        copy_name = name + "-copy"
        admin.create_library(copy_name, "portable@1", dim, prompt_len=length, k_max=6)
        result = admin.import_library(copy_name, data)
        check(result.added == 6, "export, then import")
        events = admin.events(name, limit=100)
        check(any(e.kind == "asset_added" for e in events.items), "events")
        agent_key = admin.create_key("agent", [name])
        check(agent_key.role == "agent" and agent_key.libraries == [name], "create_key")

    with AssetBridgeClient(url, agent_key.key) as robot:
        remote = RemoteLibrary(robot, name)
        check(
            remote.bridge(np.concatenate([np.zeros(dim), np.ones(dim)])).prompt.shape == (length, dim), "RemoteLibrary"
        )
        try:
            robot.delete_library(name)
            check(False, "an agent key may not delete a library")
        except Exception as exc:  # Forbidden
            check(getattr(exc, "status", None) == 403, "403 for an agent key")
        cached = CachedRemoteLibrary(robot, name, work / "spool")
        try:
            cached.submit(rng.normal(size=(length, dim)), np.concatenate([np.zeros(dim), np.ones(dim)]), 1.0)
            check(cached.flush(timeout=30), "CachedRemoteLibrary delivers its spool")
            check(cached.sync(), "CachedRemoteLibrary syncs its offline copy")
        finally:
            cached.close()

    async def from_async():
        async with AsyncAssetBridgeClient(url, key) as admin:
            answer = await admin.bridge(name, np.zeros(dim), np.ones(dim))
            return answer.prompt.shape

    check(asyncio.run(from_async()) == (length, dim), "AsyncAssetBridgeClient")
    (work / "lib.safetensors").write_bytes(data)
    local = LocalLibrary.load(work / "lib.safetensors")
    check(
        local.bridge(np.concatenate([np.zeros(dim), np.ones(dim)])).prompt.shape == (length, dim),
        "LocalLibrary offline",
    )
    try:
        with AssetBridgeClient(url, "wrong") as nobody:
            nobody.get_library(name)
        check(False, "a wrong key is refused")
    except Unauthorized:
        check(True, "401 for a wrong key")

    # the CLI, as an operator runs it
    env = {k: v for k, v in os.environ.items() if not k.startswith("ASSETBRIDGE_")}
    env.update(ASSETBRIDGE_CONFIG=str(work / "remotes.json"), SITE_KEY=key)
    check(cli("--version", env=env)[1].strip() == "assetbridge " + __version__, "assetbridge --version")
    check(cli("remote", "add", "site", url, "--key-env", "SITE_KEY", env=env)[0] == 0, "remote add")
    code, out, err = cli("libraries", "list", "-r", "site", "--json", env=env)
    check(code == 0 and name in [x["name"] for x in json.loads(out)], "libraries list")
    made = "site:" + name + "-cli"
    code, out, err = cli(
        "library", "create", made, "--feature-space", "portable@1", "--dim", "8", "--prompt-len", "2", "--json", env=env
    )
    check(code == 0 and json.loads(out)["dim"] == 8, "library create: " + err)
    code, out, err = cli("library", "settings", made, "--k-max", "3", "--max-uncertainty", "9", env=env)
    check(code == 0 and "k_max 32 -> 3" in out, "library settings: " + err)
    code, out, err = cli("library", "export", "site:" + name, "-o", str(work / "cli.safetensors"), "--json", env=env)
    check(code == 0 and json.loads(out)["size"] == 6, "library export: " + err)
    code, out, err = cli("library", "import", made, str(work / "cli.safetensors"), env=env)
    check(code == 0 and "added" in out, "library import: " + err)
    code, out, err = cli("library", "show", made, "--json", env=env)
    check(code == 0 and json.loads(out)["library"]["size"] == 3, "library show")
    code, out, err = cli("events", "site:" + name, "--json", env=env)
    check(code == 0 and len(json.loads(out)) >= 8, "events")
    code, out, err = cli("libraries", "export", "--all", str(work / "backup"), "-r", "site", env=env)
    check(code == 0 and (work / "backup" / "manifest.json").exists(), "libraries export --all: " + err)
    check(cli("keys", "list", "-r", "site", env=env)[0] == 0, "keys list")
    check(
        cli(
            "library",
            "delete",
            made,
            env={**env},
        )[0]
        == EXIT["usage"],
        "library delete asks for --yes",
    )
    check(cli("library", "delete", made, "--yes", env=env)[0] == 0, "library delete --yes")
    check(cli("library", "show", made, env=env)[0] == EXIT["not_found"], "exit code: not found")
    check(
        cli("libraries", "list", "-r", "site", env={**env, "SITE_KEY": "wrong"})[0] == EXIT["unauthorized"],
        "exit code: 401",
    )
    check(cli("remote", "add", "gone", "http://127.0.0.1:9", env=env)[0] == 0, "remote add (nothing there)")
    check(
        cli("libraries", "list", "-r", "gone", env={**env, "ASSETBRIDGE_KEY": key})[0] == EXIT["unreachable"],
        "exit code: unreachable",
    )

    with AssetBridgeClient(url, key) as admin:
        admin.delete_library(name)
        admin.delete_library(name + "-copy")
        try:
            admin.get_library(name)
            check(False, "deleted")
        except NotFound:
            check(True, "delete_library")
    print(f"ok: {len(CHECKS)} checks on Python {sys.version.split()[0]}")


if __name__ == "__main__":
    main(*sys.argv[1:4])

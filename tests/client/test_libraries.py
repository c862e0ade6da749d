"""LocalLibrary, RemoteLibrary and CachedRemoteLibrary behind one interface."""

from __future__ import annotations

import time

import numpy as np
import pytest

from assetbridge.client import AssetBridgeClient, CachedRemoteLibrary, LocalLibrary, RemoteLibrary, ServerUnreachable
from assetbridge.core import LibrarySpec
from tests.support.live import ADMIN_KEY, ServerProcess


def asset(rng, dim=8, length=2):
    return (
        rng.normal(size=(length, dim)),
        np.r_[rng.normal(size=dim), rng.uniform(0.5, 1.5, size=dim)],
        float(rng.uniform(0, 1)),
    )


def test_local_library_saves_and_loads_the_server_file_format(tmp_path, server, lib_name, rng):
    local = LocalLibrary(LibrarySpec(dim=8, prompt_len=2, k_max=4, feature_space="tiny@1"))
    for _ in range(6):
        local.submit(*asset(rng))
    local.set_source_stats(np.ones((3, 16)))
    path = tmp_path / "lib.safetensors"
    local.save(path)
    again = LocalLibrary.load(path)
    assert [a.id for a in again.library.assets] == [a.id for a in local.library.assets]
    np.testing.assert_array_equal(again.library.stats_matrix(), local.library.stats_matrix())
    target = asset(rng)[1]
    assert again.bridge(target).weights == local.bridge(target).weights
    # the same file imports into a server library, and a server export loads locally
    with AssetBridgeClient(server.url, api_key=ADMIN_KEY) as c:
        c.create_library(lib_name, "tiny@1", dim=8, prompt_len=2, k_max=4)
        assert c.import_library(lib_name, path.read_bytes()).added == 4
        exported = tmp_path / "export.safetensors"
        exported.write_bytes(c.export_library(lib_name))
    from_server = LocalLibrary.load(exported)
    assert sorted(a.count for a in from_server.library.assets) == sorted(a.count for a in local.library.assets)


def test_remote_and_local_libraries_answer_the_same_bridge(server, lib_name, rng):
    with AssetBridgeClient(server.url, api_key=ADMIN_KEY) as c:
        c.create_library(lib_name, "tiny@1", dim=8, prompt_len=2, k_max=4)
        remote = RemoteLibrary(c, lib_name, bridge_timeout=5.0)
        local = LocalLibrary(remote.spec)
        for _ in range(6):
            a = asset(rng)
            assert remote.submit(*a) == local.submit(*a)
        target = asset(rng)[1]
        r, lo = remote.bridge(target, weights="all"), local.bridge(target, weights="all")
        np.testing.assert_allclose(sorted(r.weights.values()), sorted(lo.weights.values()), atol=1e-6)
        np.testing.assert_allclose(r.prompt, lo.prompt, atol=1e-5)
        assert r.served_by == "remote" and lo.served_by == "local" and r.network_s > 0
        assert len(r.weights) == len(lo.weights) == 4
        # an agent's libraries answer with the assets a bridge mixes unless asked for every asset's
        mixed = {i: w for i, w in r.weights.items() if w > 0}
        assert remote.bridge(target).weights == mixed and len(mixed) < 4
        assert sorted(local.bridge(target).weights.values()) == pytest.approx(sorted(mixed.values()), abs=1e-6)


@pytest.fixture
def process(tmp_path):
    server = ServerProcess(f"sqlite:///{tmp_path / 'srv.db'}").start()
    with server.client() as admin:
        admin.post(
            "/v1/libraries", json={"name": "fleet", "feature_space": "tiny@1", "dim": 8, "prompt_len": 2, "k_max": 16}
        )
    yield server
    server.stop()


def test_cached_library_bridges_from_its_copy_when_the_server_dies(process, tmp_path, rng):
    client = AssetBridgeClient(process.url, api_key=ADMIN_KEY, retries=0)
    lib = CachedRemoteLibrary(client, "fleet", tmp_path / "spool", bridge_timeout=0.05, retry_after=0.2)
    for _ in range(3):
        lib.submit(*asset(rng))
    assert lib.flush(10) and lib.sync()
    target = asset(rng)[1]
    online = lib.bridge(target, weights="all")
    assert online.served_by == "remote" and len(online.weights) == 3
    process.proc.kill()
    process.proc.wait()
    start = time.perf_counter()
    offline = lib.bridge(target, weights="all")
    assert time.perf_counter() - start < 0.5
    assert offline.served_by == "cache" and offline.weights == pytest.approx(online.weights, abs=1e-6)
    assert lib.bridge(target).weights == {i: w for i, w in offline.weights.items() if w > 0}  # the default
    lib.close()
    client.close()


def test_a_robot_that_boots_without_the_server_bridges_from_its_saved_copy(process, tmp_path, rng):
    """copy_path: the copy of the last sync survives a restart, source statistics included, and a
    library that boots while the server is down answers from it (and knows its spec without asking)."""
    saved = tmp_path / "fleet.safetensors"
    with AssetBridgeClient(process.url, api_key=ADMIN_KEY) as admin:
        admin.put_source_stats("fleet", np.ones((2, 16)))
    client = AssetBridgeClient(process.url, api_key=ADMIN_KEY, retries=0)
    lib = CachedRemoteLibrary(client, "fleet", tmp_path / "spool", retry_after=0.2, copy_path=saved)
    for _ in range(3):
        lib.submit(*asset(rng))
    assert lib.flush(10) and lib.sync() and saved.exists()
    target = asset(rng)[1]
    online = lib.bridge(target, weights="all")
    lib.close()
    client.close()
    process.proc.kill()
    process.proc.wait()

    down = AssetBridgeClient(process.url, api_key=ADMIN_KEY, retries=0, timeout=0.5)
    rebooted = CachedRemoteLibrary(down, "fleet", tmp_path / "spool", retry_after=5.0, copy_path=saved)
    try:
        assert rebooted.spec.k_max == 16 and rebooted.source_stats().shape == (2, 16)
        offline = rebooted.bridge(target, weights="all")
        assert offline.served_by == "cache" and offline.weights == pytest.approx(online.weights, abs=1e-6)
        queued = rebooted.submit(*asset(rng))  # spooled for when the server is back
        assert queued == "queued" and rebooted.pending() == 1
    finally:
        rebooted.close()
        down.close()
    without = AssetBridgeClient(process.url, api_key=ADMIN_KEY, retries=0, timeout=0.5)
    with pytest.raises(ServerUnreachable):  # no copy, no spec, no server: it cannot even say its shape
        CachedRemoteLibrary(without, "fleet", tmp_path / "spool2")
    without.close()


def test_spooled_submissions_arrive_exactly_once_after_a_restart(process, tmp_path, rng):
    client = AssetBridgeClient(process.url, api_key=ADMIN_KEY, retries=0, timeout=2.0)
    lib = CachedRemoteLibrary(client, "fleet", tmp_path / "spool", retry_after=0.2)
    for _ in range(4):
        lib.submit(*asset(rng))
    assert lib.flush(10)
    process.proc.kill()  # SIGKILL: no goodbye
    process.proc.wait()
    for _ in range(6):
        assert lib.submit(*asset(rng)) == "queued"
    time.sleep(0.5)
    assert lib.pending() == 6  # nothing lost, nothing delivered yet
    assert lib.bridge(asset(rng)[1]).served_by == "cache"
    restarted = ServerProcess(process.database_url, port=process.port).start()
    try:
        assert lib.flush(30)
        with restarted.client() as admin:
            info = admin.get("/v1/libraries/fleet").json()
            assets = admin.get("/v1/libraries/fleet/assets").json()["items"]
        assert info["submissions"] == 10 and info["size"] == 10 and sum(a["count"] for a in assets) == 10
        assert lib.delivered == 10
    finally:
        lib.close()
        client.close()
        restarted.stop()


def test_refused_submissions_are_kept_aside_with_the_reason(process, tmp_path, rng):
    client = AssetBridgeClient(process.url, api_key=ADMIN_KEY, retries=0)
    lib = CachedRemoteLibrary(client, "fleet", tmp_path / "spool")
    with pytest.raises(ValueError, match="do not fit"):
        lib.submit(np.zeros((3, 8)), np.r_[np.zeros(8), np.ones(8)], 0.1)  # caught before it is spooled
    client.delete_library("fleet")  # an admin removed the library meanwhile
    lib.submit(*asset(rng))
    assert lib.flush(10)
    rejected = list((tmp_path / "spool" / "rejected").glob("*.json"))
    assert len(rejected) == 1 and '"status": 404' in rejected[0].read_text()
    assert lib.delivered == 0
    lib.close()
    client.close()


def test_a_local_library_loads_the_compiled_solver_in_the_background_once():
    """A fresh process: making a LocalLibrary starts one warm-up thread (not one per library), and
    the compiled loop is loaded once it ends, before any bridge asked for it."""
    import subprocess
    import sys

    script = (
        "import sys\n"
        "from assetbridge.client import library\n"
        "from assetbridge.client.library import LocalLibrary, warm_up_solver\n"
        "from assetbridge.core import LibrarySpec\n"
        "assert 'assetbridge.core.active_set' not in sys.modules\n"
        "first = LocalLibrary(LibrarySpec(dim=4, prompt_len=1, k_max=2))\n"
        "thread = library._warming\n"
        "assert thread is not None\n"
        "LocalLibrary(LibrarySpec(dim=4, prompt_len=1, k_max=2))\n"
        "assert warm_up_solver() is thread\n"
        "thread.join(120)\n"
        "assert not thread.is_alive() and 'assetbridge.core.active_set' in sys.modules\n"
        "print('warmed')\n"
    )
    done = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=180)
    assert done.returncode == 0 and "warmed" in done.stdout, done.stderr

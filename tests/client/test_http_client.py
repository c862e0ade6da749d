"""The HTTP clients against a live server: every route, typed errors, retries."""

from __future__ import annotations

import asyncio
import threading
import time

import numpy as np
import pytest
import torch

import assetbridge.schemas
from assetbridge.client import (
    AssetBridgeClient,
    AsyncAssetBridgeClient,
    Conflict,
    Forbidden,
    InvalidRequest,
    NotFound,
    ServerUnreachable,
    Unauthorized,
)
from tests.support.live import ADMIN_KEY, ServerProcess, free_port


@pytest.fixture
def client(server):
    with AssetBridgeClient(server.url, api_key=ADMIN_KEY) as c:
        yield c


def test_every_route_round_trips(client, lib_name, rng):
    lib = client.create_library(lib_name, "tiny@1", dim=8, prompt_len=2, k_max=3)
    assert lib.k_max == 3 and client.get_library(lib_name).size == 0
    assert lib_name in [x.name for x in client.list_libraries(limit=500).items]
    client.put_source_stats(lib_name, np.hstack([rng.normal(size=(2, 8)), np.ones((2, 8))]))
    np.testing.assert_array_equal(client.get_source_stats(lib_name)[:, 8:], np.ones((2, 8), np.float32))
    ids = []
    for i in range(4):
        prompt = torch.randn(2, 8) if i % 2 else rng.normal(size=(2, 8))  # torch and numpy both work
        out = client.submit_asset(lib_name, prompt, rng.normal(size=8), rng.uniform(0.5, 1, size=8), 0.3, agent_id="r1")
        ids.append(out.asset.id)
    page = client.list_assets(lib_name, include_tensors=True)
    assert len(page.items) == 3 and page.items[0].prompt.array.shape == (2, 8)
    asset = client.get_asset(lib_name, page.items[0].id, include_tensors=True)
    assert asset.mean.array.dtype == np.float32
    bridge = client.bridge(lib_name, np.zeros(8), np.ones(8))
    assert not bridge.empty and bridge.prompt.shape == (2, 8) and abs(sum(bridge.weights.values()) - 1) < 1e-9
    assert client.update_library(lib_name, tau=0.5).tau == 0.5
    data = client.export_library(lib_name)
    client.create_library(lib_name + "-b", "tiny@1", dim=8, prompt_len=2)
    assert client.import_library(lib_name + "-b", data).added == 3
    client.create_library(lib_name + "-c", "tiny@1", dim=8, prompt_len=2)
    assert client.merge_libraries(lib_name + "-c", [lib_name]).added == 3
    kinds = [e.kind for e in client.events(lib_name).items]
    assert kinds[0] == "library_created" and "asset_merged" in kinds
    client.delete_asset(lib_name, page.items[0].id)
    client.delete_library(lib_name + "-c")
    key = client.create_key("agent", [lib_name])
    assert key.id in [k.id for k in client.list_keys()]
    client.delete_key(key.id)
    assert client.healthz() == {"status": "ok", "version": assetbridge.schemas.__version__}


def test_errors_are_typed_and_carry_the_servers_message(client, server, lib_name):
    with pytest.raises(NotFound) as info:
        client.get_library("no-such-lib")
    assert info.value.status == 404 and "no-such-lib" in info.value.message
    client.create_library(lib_name, "tiny@1", dim=8, prompt_len=2)
    with pytest.raises(Conflict):
        client.create_library(lib_name, "tiny@1", dim=8, prompt_len=2)
    with pytest.raises(InvalidRequest) as info:
        client.submit_asset(lib_name, np.zeros((3, 8)), np.zeros(8), np.ones(8), 0.1)
    assert info.value.detail[0]["loc"] == ["body", "prompt"] and "prompt" in str(info.value)
    with AssetBridgeClient(server.url, api_key="ab_wrong") as stranger, pytest.raises(Unauthorized):
        stranger.get_library(lib_name)
    agent_key = client.create_key("agent").key
    with AssetBridgeClient(server.url, api_key=agent_key) as agent, pytest.raises(Forbidden):
        agent.delete_library(lib_name)


def test_submissions_retry_until_the_server_comes_up_and_land_once(tmp_path, rng):
    port = free_port()
    server = ServerProcess(f"sqlite:///{tmp_path / 'late.db'}", port=port)
    result = {}
    with AssetBridgeClient(server.url, api_key=ADMIN_KEY, retries=8, backoff=0.25) as late:

        def submit():
            result["out"] = late.submit_asset("lib", rng.normal(size=(2, 8)), np.zeros(8), np.ones(8), 0.2)

        boot = ServerProcess(f"sqlite:///{tmp_path / 'late.db'}", port=port).start()  # create the library first
        with boot.client() as admin:
            admin.post("/v1/libraries", json={"name": "lib", "feature_space": "f", "dim": 8, "prompt_len": 2})
        boot.stop()
        thread = threading.Thread(target=submit)
        thread.start()
        time.sleep(0.6)  # the first attempts hit a closed port
        server.start()
        thread.join(timeout=30)
        try:
            assert result["out"].action == "added"
            with server.client() as admin:
                assert admin.get("/v1/libraries/lib").json()["submissions"] == 1
        finally:
            server.stop()


def test_unreachable_server_is_a_typed_error_after_retries():
    with AssetBridgeClient(f"http://127.0.0.1:{free_port()}", retries=1, backoff=0.01) as c:
        with pytest.raises(ServerUnreachable):
            c.get_library("x")
        with pytest.raises(ServerUnreachable):
            c.bridge("x", np.zeros(4), np.ones(4))


def test_async_client_mirrors_the_sync_one(server, lib_name, rng):
    async def scenario():
        async with AsyncAssetBridgeClient(server.url, api_key=ADMIN_KEY) as c:
            await c.create_library(lib_name, "tiny@1", dim=8, prompt_len=2)
            outs = await asyncio.gather(
                *[
                    c.submit_asset(lib_name, rng.normal(size=(2, 8)), rng.normal(size=8), np.ones(8), 0.1)
                    for _ in range(5)
                ]
            )
            bridge = await c.bridge(lib_name, np.zeros(8), np.ones(8), method="paper")
            with pytest.raises(NotFound):
                await c.get_library("missing-lib")
            return outs, bridge, await c.get_library(lib_name)

    outs, bridge, lib = asyncio.run(scenario())
    assert [o.action for o in outs] == ["added"] * 5 and lib.submissions == 5
    assert len(bridge.weights) == 5


def test_a_503_retry_hint_sets_the_least_wait_before_the_next_attempt():
    from assetbridge.client.errors import ServerError, error_for
    from assetbridge.client.http import MAX_RETRY_AFTER

    client = AssetBridgeClient("http://127.0.0.1:9", retries=3, backoff=0.01)
    hinted = error_for(503, "the database is unavailable; retry later", "GET", "/v1/libraries", "2")
    assert isinstance(hinted, ServerError) and hinted.retry_after == 2.0
    assert all(client._delay(0, hinted) >= 2.0 for _ in range(50))
    assert client._delay(0, error_for(503, "x", "GET", "/", None)) < 0.1  # no hint: the backoff alone
    assert error_for(503, "x", "GET", "/", "Wed, 21 Oct 2015 07:28:00 GMT").retry_after is None  # dates ignored
    huge = error_for(503, "x", "GET", "/", "86400")
    assert client._delay(0, huge) == MAX_RETRY_AFTER  # a day-long hint is not waited out inside one call
    client.close()

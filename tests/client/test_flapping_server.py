"""Agents on a server that flaps: SIGKILLed and restarted every few seconds while they bridge and submit.

The agents run with one BLAS thread, as RELIABILITY.md advises for robots: with OpenBLAS's
default threads, local solves that share 2 cores with a restarting server stall for up to
seconds (measured there). Every submission is spooled by CachedRemoteLibrary and delivered with its Idempotency-Key,
so each must land exactly once: the library ends with one asset per queued submission,
each with count 1, whose prompts are exactly the queued prompts. Bridges never raise and
never wait for the dead server beyond their timeout.
"""

from __future__ import annotations

import random
import threading
import time

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from assetbridge.client import AssetBridgeClient, CachedRemoteLibrary
from tests.support.bodies import decode
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.scale import scaled

AGENTS = 3
K_MAX = 4096  # the schema's largest: no merge, so each landed asset can be matched to one submission
STEP_S, SUBMIT_EVERY = 0.1, 2  # an agent bridges every step and submits every other one
SECONDS = scaled(12.0, 60.0, env="ASSETBRIDGE_FLAP_SECONDS")
UP_S, DOWN_S = (1.0, 3.0), (0.2, 1.0)  # each life and each death of the server, uniformly drawn


class Flapper(threading.Thread):
    """Kills the server (SIGKILL) and restarts it on the same port and database, over and over."""

    def __init__(self, server: ServerProcess, seed: int) -> None:
        super().__init__(name="flapper", daemon=True)
        self.server = server
        self.random = random.Random(seed)
        self.stop = threading.Event()
        self.kills = 0
        self.failure: BaseException | None = None

    def run(self) -> None:
        try:
            while not self.stop.wait(self.random.uniform(*UP_S)):
                self.server.proc.kill()
                self.server.proc.wait()
                self.kills += 1
                time.sleep(self.random.uniform(*DOWN_S))
                self.server.start()
        except BaseException as exc:  # reported by the test
            self.failure = exc


def prompt_key(prompt) -> bytes:
    return np.asarray(prompt, dtype="<f4").tobytes()


@pytest.mark.slow
def test_every_queued_asset_arrives_exactly_once_through_a_flapping_server(tmp_path, figures):
    server = ServerProcess(f"sqlite:///{tmp_path / 'srv.db'}").start()
    with server.client() as admin:
        spec = {"name": "fleet", "feature_space": "tiny@1", "dim": 8, "prompt_len": 2, "k_max": K_MAX}
        assert admin.post("/v1/libraries", json=spec).status_code == 201
    queued: list[bytes] = []
    served_by: dict[str, int] = {}
    bridge_s: list[float] = []
    failures: list[BaseException] = []
    lock = threading.Lock()
    stop = threading.Event()

    def agent(i: int) -> None:
        rng = np.random.default_rng(i)
        try:
            with AssetBridgeClient(server.url, api_key=ADMIN_KEY, retries=0, timeout=2.0) as client:
                lib = CachedRemoteLibrary(
                    client, "fleet", tmp_path / f"spool-{i}", bridge_timeout=0.05, retry_after=0.2, sync_interval=1.0
                )
                step = 0
                while not stop.is_set():
                    step += 1
                    stats = np.r_[rng.normal(size=8), rng.uniform(0.5, 1.5, size=8)]
                    start = time.perf_counter()
                    bridged = lib.bridge(stats)
                    took = time.perf_counter() - start
                    with lock:
                        served_by[bridged.served_by] = served_by.get(bridged.served_by, 0) + 1
                        bridge_s.append(took)
                    if step % SUBMIT_EVERY == 0:
                        prompt = rng.normal(size=(2, 8)).astype(np.float32)
                        assert lib.submit(prompt, stats, float(rng.uniform(0, 1)), agent_id=f"robot-{i}") == "queued"
                        with lock:
                            queued.append(prompt_key(prompt))
                    time.sleep(STEP_S)
                assert lib.flush(120), f"agent {i}: {lib.pending()} submissions still spooled"
                lib.close()
        except BaseException as exc:  # reported by the test
            failures.append(exc)

    flapper = Flapper(server, seed=1)
    threads = [threading.Thread(target=agent, args=(i,)) for i in range(AGENTS)]
    with threadpool_limits(limits=1, user_api="blas"):
        for t in threads:
            t.start()
        flapper.start()
        # SECONDS at least, and on until the server has died twice: a restart includes the server's
        # start-up (imports, the solver's load), which a loaded machine can stretch to several seconds
        started = time.monotonic()
        while time.monotonic() - started < SECONDS or (
            flapper.kills < 2 and time.monotonic() - started < SECONDS + 120
        ):
            time.sleep(0.2)
        flapper.stop.set()
        flapper.join(timeout=60)
        stop.set()  # the server is up for good now; the agents flush their spools
        for t in threads:
            t.join(timeout=180)
    try:
        assert flapper.failure is None, flapper.failure
        assert failures == [], failures
        assert flapper.kills >= 2, "the server never flapped"
        with server.client() as admin:
            info = admin.get("/v1/libraries/fleet").json()
            items = admin.get("/v1/libraries/fleet/assets", params={"limit": 500, "include": "tensors"}).json()
            assets = items["items"]
            while items["next_cursor"]:
                items = admin.get(
                    "/v1/libraries/fleet/assets",
                    params={"limit": 500, "include": "tensors", "cursor": items["next_cursor"]},
                ).json()
                assets += items["items"]
    finally:
        server.stop()
    landed = sorted(prompt_key(decode(a["prompt"])) for a in assets)
    assert info["submissions"] == len(queued) == len(assets)
    assert all(a["count"] == 1 for a in assets)
    assert landed == sorted(queued)  # each queued prompt exactly once, nothing else
    assert served_by.get("cache", 0) > 0 and served_by.get("remote", 0) > 0, served_by
    figures(
        "flapping_server",
        seconds=SECONDS,
        agents=AGENTS,
        kills=flapper.kills,
        queued=len(queued),
        landed=len(assets),
        duplicates=len(landed) - len(set(landed)),
        bridges_by_source=served_by,
        bridge_ms={
            q: round(float(np.percentile(bridge_s, p)) * 1000, 1) for q, p in (("p50", 50), ("p99", 99), ("max", 100))
        },
    )

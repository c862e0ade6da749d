"""The server SIGKILLed while agents submit: nothing acknowledged is lost, nothing half-written stays,
and replaying the unanswered submissions with their keys lands each exactly once."""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest
from bodies import asset_body, make_library
from databases import make_database_url
from live import ADMIN_KEY, ServerProcess

WRITERS, K_MAX = 8, 6


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_sigkill_under_submissions_loses_nothing_acknowledged(kind, request, tmp_path):
    server = ServerProcess(make_database_url(kind, tmp_path, request)).start()
    with server.client() as admin:
        make_library(admin, "lib", k_max=K_MAX)
    acknowledged: set[str] = set()
    unanswered: dict[str, dict] = {}
    lock = threading.Lock()
    stop = threading.Event()

    def writer(i: int) -> None:
        rng = np.random.default_rng(i)
        with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=5) as client:
            for j in range(10_000):
                if stop.is_set():
                    return
                key, body = f"w{i}-{j}", asset_body(rng)
                try:
                    r = client.post("/v1/libraries/lib/assets", json=body, headers={"Idempotency-Key": key})
                except httpx.HTTPError:
                    with lock:
                        unanswered[key] = body  # may or may not have been committed
                    return
                with lock:
                    assert r.status_code == 201, r.text
                    acknowledged.add(key)

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(WRITERS)]
    for t in threads:
        t.start()
    time.sleep(1.5)
    server.proc.kill()  # no goodbye, possibly mid-transaction
    server.proc.wait()
    stop.set()
    for t in threads:
        t.join()
    assert len(acknowledged) > 10

    server = ServerProcess(server.database_url, port=server.port).start()
    try:
        with server.client() as admin:
            before = admin.get("/v1/libraries/lib").json()
            assert len(acknowledged) <= before["submissions"] <= len(acknowledged) + len(unanswered)
            for key, body in unanswered.items():  # the agents retry what got no answer
                assert (
                    admin.post("/v1/libraries/lib/assets", json=body, headers={"Idempotency-Key": key}).status_code
                    == 201
                )
            for key in list(acknowledged)[:5]:  # and a replay of an answered one changes nothing
                r = admin.post(
                    "/v1/libraries/lib/assets",
                    json=asset_body(np.random.default_rng(10_000)),  # no writer draws from this seed
                    headers={"Idempotency-Key": key},
                )
                assert r.status_code == 422  # same key, another body: refused, not added
            lib = admin.get("/v1/libraries/lib").json()
            assets = admin.get("/v1/libraries/lib/assets", params={"limit": 500}).json()["items"]
    finally:
        server.stop()
    assert lib["submissions"] == len(acknowledged) + len(unanswered)
    assert sum(a["count"] for a in assets) == lib["submissions"]
    assert lib["size"] == len(assets) <= K_MAX

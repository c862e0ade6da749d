"""The server SIGKILLed while agents submit: nothing acknowledged is lost, nothing half-written stays,
and replaying the unanswered submissions with their keys lands each exactly once."""

from __future__ import annotations

import threading
import time

import httpx
import numpy as np
import pytest

from assetbridge.client import AssetBridgeClient
from assetbridge.schemas import SubmitResponse
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.scale import scaled
from tests.support.stores import make_database_url

WRITERS, K_MAX = 8, 6


@pytest.mark.slow
@pytest.mark.parametrize("attempt", range(scaled(1, 5)))
@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_sigkill_under_submissions_loses_nothing_acknowledged(kind, attempt, request, tmp_path, figures):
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
    figures(
        f"sigkill_{kind}_{attempt}",
        writers=WRITERS,
        acknowledged=len(acknowledged),
        unanswered=len(unanswered),
        committed_but_unanswered=before["submissions"] - len(acknowledged),
        submissions_after_replay=lib["submissions"],
        size=lib["size"],
    )


class _Traffic:
    """Writers that submit until acknowledged (same key, same body, honouring Retry-After) and bridge readers;
    every answer is tallied by status, and anything but 200/201/503-with-Retry-After is kept as an error."""

    def __init__(self, url: str, writers: int, readers: int) -> None:
        self.url = url
        self.statuses: dict[int, int] = {}
        self.errors: list[str] = []
        self.acknowledged: set[str] = set()
        self.last_ok = 0.0
        self.lock = threading.Lock()
        self.stop = threading.Event()
        self.threads = [threading.Thread(target=self._write, args=(i,)) for i in range(writers)]
        self.threads += [threading.Thread(target=self._read, args=(i,)) for i in range(readers)]

    def __enter__(self) -> _Traffic:
        for t in self.threads:
            t.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(timeout=60)

    def _tally(self, r: httpx.Response, ok: int) -> bool:
        with self.lock:
            self.statuses[r.status_code] = self.statuses.get(r.status_code, 0) + 1
            if r.status_code == ok:
                self.last_ok = time.monotonic()
                return True
            if r.status_code != 503 or not r.headers.get("retry-after", "").isdigit():
                self.errors.append(f"{r.request.method} {r.request.url.path}: {r.status_code} {r.text[:200]}")
        return False

    def _client(self) -> httpx.Client:
        return httpx.Client(base_url=self.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=15)

    def _write(self, i: int) -> None:
        rng = np.random.default_rng(100 + i)
        with self._client() as client:
            j = 0
            while not self.stop.is_set():
                key, body = f"w{i}-{j}", asset_body(rng)
                while True:  # a writer does not give up on a submission; it stops only between them
                    r = client.post("/v1/libraries/lib/assets", json=body, headers={"Idempotency-Key": key})
                    if self._tally(r, 201):
                        with self.lock:
                            self.acknowledged.add(key)
                        break
                    time.sleep(min(float(r.headers.get("retry-after", 1)), 1.0))
                j += 1

    def _read(self, i: int) -> None:
        query = {"mean": [0.0] * 8, "std": [1.0] * 8}
        with self._client() as client:
            while not self.stop.is_set():
                if not self._tally(client.post("/v1/libraries/lib/bridge", json=query), 200):
                    time.sleep(0.2)


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["fast", "immediate"])
def test_postgres_outage_answers_503_then_recovers_without_losing_anything(mode, private_postgres, figures):
    """PostgreSQL stopped under load (`fast`: sessions terminated; `immediate`: as if it crashed):
    503 + Retry-After while it is down, service again without a server restart, every ack kept."""
    outage = scaled(3.0, 10.0)
    server = ServerProcess(private_postgres.url).start()
    try:
        with server.client() as admin:
            make_library(admin, "lib", k_max=K_MAX)
        with (
            _Traffic(server.url, writers=4, readers=2) as traffic,
            AssetBridgeClient(server.url, api_key=ADMIN_KEY, retries=8, backoff=0.1) as sdk,
        ):
            time.sleep(1.5)
            before = dict(traffic.statuses)
            private_postgres.stop(mode)
            stopped = time.monotonic()
            time.sleep(0.5)
            with server.client(None) as anon:
                ready, alive = anon.get("/readyz"), anon.get("/healthz")
            # the SDK rides out the outage on the server's Retry-After hint
            sdk_result: list = []

            def sdk_submit() -> None:
                try:
                    sdk_result.append(sdk.submit_asset("lib", *_sdk_asset(), idempotency_key="sdk-1"))
                except Exception as exc:  # kept for the assertion below
                    sdk_result.append(exc)

            sdk_thread = threading.Thread(target=sdk_submit)
            sdk_thread.start()
            time.sleep(max(0.0, outage - (time.monotonic() - stopped)))
            during = {s: n - before.get(s, 0) for s, n in traffic.statuses.items()}
            private_postgres.start()
            back = time.monotonic()
            deadline = back + 30
            while traffic.last_ok < back and time.monotonic() < deadline:
                time.sleep(0.05)
            recovered_s = traffic.last_ok - back
            sdk_thread.join(timeout=60)
            time.sleep(1.0)  # and it keeps serving
        assert len(sdk_result) == 1 and isinstance(sdk_result[0], SubmitResponse), sdk_result
        assert ready.status_code == 503 and ready.headers["retry-after"].isdigit()
        assert alive.status_code == 200  # the process itself is fine: liveness stays green
        assert during.get(503, 0) > 0, during
        if traffic.errors:  # the server's log says what raised: pytest shows it beside the failure
            print(server.log_text()[-20_000:])
        assert traffic.errors == [], traffic.errors[:5]
        assert 0 <= recovered_s < 30, "no successful request after PostgreSQL came back"
        with server.client() as admin:
            lib = admin.get("/v1/libraries/lib").json()
            assets = admin.get("/v1/libraries/lib/assets", params={"limit": 500}).json()["items"]
            replay = admin.post("/v1/libraries/lib/assets", json=asset_body(np.random.default_rng(8)),
                                headers={"Idempotency-Key": "sdk-1"})  # fmt: skip
    finally:
        server.stop()
    assert replay.status_code == 422  # the SDK's submission landed once, under its key
    assert lib["submissions"] == len(traffic.acknowledged) + 1  # every ack and the SDK's one, nothing more
    assert sum(a["count"] for a in assets) == lib["submissions"]
    assert lib["size"] == len(assets) <= K_MAX
    figures(
        f"postgres_outage_{mode}",
        outage_s=outage,
        answers_during_outage=during,
        answers_total=traffic.statuses,
        recovered_s=round(recovered_s, 3),
        acknowledged=len(traffic.acknowledged) + 1,
        submissions=lib["submissions"],
        errors=len(traffic.errors),
    )


def _sdk_asset():
    rng = np.random.default_rng(7)
    return rng.normal(size=(2, 8)), rng.normal(size=8), rng.uniform(0.5, 1.5, size=8), 0.5


def _pause(postgres, sig) -> None:
    """Send sig to the postmaster and every backend (SIGSTOP: it accepts connections, never answers)."""
    import os
    import subprocess

    master = int((postgres.data / "postmaster.pid").read_text().split()[0])
    children = subprocess.run(["pgrep", "-P", str(master)], capture_output=True, text=True).stdout.split()
    for pid in [master, *map(int, children)]:
        os.kill(pid, sig)


@pytest.mark.slow
def test_a_hung_database_answers_503_within_the_deadline_while_healthz_answers(private_postgres, figures):
    """PostgreSQL paused with SIGSTOP: every API request that needs it gets 503 + Retry-After at the
    request deadline, /healthz keeps answering at once, and service resumes when it wakes."""
    import signal

    from assetbridge.server.settings import Settings
    from tests.support.live import LiveServer

    deadline = 2.0
    settings = Settings(database_url=private_postgres.url, admin_key=ADMIN_KEY, request_deadline_seconds=deadline)
    live = LiveServer(settings).start()
    query = {"mean": [0.0] * 8, "std": [1.0] * 8}
    calls = [
        ("GET", "/v1/libraries/hang", None),
        ("POST", "/v1/libraries/hang/bridge", query),
        ("POST", "/v1/libraries/hang/assets", asset_body(np.random.default_rng(0))),
        ("GET", "/readyz", None),
    ]
    try:
        with live.client() as admin:
            make_library(admin, "hang")
            assert admin.post("/v1/libraries/hang/bridge", json=query).status_code == 200
        _pause(private_postgres, signal.SIGSTOP)
        answers, alive = [], []
        try:
            with live.client() as client:
                for method, path, body in calls:
                    began = time.monotonic()
                    r = client.request(method, path, json=body)
                    answers.append((path, r.status_code, r.headers.get("retry-after"), time.monotonic() - began))
                    began = time.monotonic()
                    alive.append((client.get("/healthz").status_code, time.monotonic() - began))
        finally:
            _pause(private_postgres, signal.SIGCONT)
        with live.client() as admin:
            give_up = time.monotonic() + 30
            while admin.get("/v1/libraries/hang").status_code != 200 and time.monotonic() < give_up:
                time.sleep(0.2)
            back = admin.post("/v1/libraries/hang/bridge", json=query).status_code
    finally:
        live.stop()
    for path, status, retry_after, seconds in answers:
        assert status == 503 and retry_after and retry_after.isdigit(), (path, status)
        assert seconds < deadline + 8, (path, seconds)  # bounded by the deadline, not by the database
    assert all(status == 200 for status, _ in alive)
    assert back == 200
    figures(
        "hung_database",
        deadline_s=deadline,
        answered_s={path: round(s, 2) for path, _, _, s in answers},
        healthz_s_max=round(max(s for _, s in alive), 3),
    )


@pytest.mark.postgres
def test_a_submission_answered_503_at_its_deadline_lands_once_and_its_retry_returns_it(request, tmp_path):
    """The retry-after-503 contract (README, "Running the server"): a submission held past the request
    deadline is answered 503, but its work goes on and may commit. Retried with the same
    Idempotency-Key, it is answered with what committed (201, Idempotent-Replay), or performed once:
    never twice. Here another transaction holds the library's row lock past the deadline."""
    import threading
    import uuid

    import sqlalchemy as sa

    from assetbridge.server.settings import Settings
    from tests.support.live import LiveServer
    from tests.support.stores import make_database_url

    url = make_database_url("postgresql", tmp_path, request)
    live = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY, request_deadline_seconds=0.5)).start()
    blocker = sa.create_engine(url)
    rng = np.random.default_rng(0)
    key = uuid.uuid4().hex
    body = asset_body(rng)
    try:
        with live.client() as admin:
            make_library(admin, "held")
            before = admin.get("/v1/libraries/held").json()["submissions"]
            answers: list = []
            with blocker.connect() as holding:
                holding.execute(sa.text("select id from libraries where name = 'held' for update"))
                first = threading.Thread(
                    target=lambda: answers.append(
                        admin.post("/v1/libraries/held/assets", json=body, headers={"Idempotency-Key": key})
                    )
                )
                first.start()
                first.join(timeout=20)
                # a retry while the first is still held: also past the deadline, also 503
                answers.append(admin.post("/v1/libraries/held/assets", json=body, headers={"Idempotency-Key": key}))
                holding.rollback()  # the lock goes; the held work goes on
            assert [a.status_code for a in answers] == [503, 503], [a.text for a in answers]
            assert all(a.headers.get("retry-after", "").isdigit() for a in answers)
            deadline = time.monotonic() + 20
            while admin.get("/v1/libraries/held").json()["submissions"] == before and time.monotonic() < deadline:
                time.sleep(0.05)
            retry = admin.post("/v1/libraries/held/assets", json=body, headers={"Idempotency-Key": key})
            assert retry.status_code == 201 and retry.headers.get("idempotent-replay") == "true", retry.text
            time.sleep(0.5)  # give a second copy, were there one, the time to land
            after = admin.get("/v1/libraries/held").json()["submissions"]
            assert after == before + 1  # performed once, though asked three times
            again = admin.post("/v1/libraries/held/assets", json=body, headers={"Idempotency-Key": key})
            assert again.json() == retry.json()
    finally:
        blocker.dispose()
        live.stop()

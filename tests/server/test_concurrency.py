"""Budget invariants under concurrent writers, in one server and across two server processes."""

from __future__ import annotations

import threading

import httpx
import numpy as np
import pytest

from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.stores import make_database_url

WRITERS, EACH, K_MAX = 16, 25, 8


def hammer(urls: list[str], library: str) -> list[dict]:
    """WRITERS threads x EACH submissions, spread over the given servers."""
    results: list[dict] = []
    errors: list[str] = []
    lock = threading.Lock()

    def writer(i: int) -> None:
        rng = np.random.default_rng(1000 + i)
        with httpx.Client(
            base_url=urls[i % len(urls)], headers={"Authorization": f"Bearer {ADMIN_KEY}"}, timeout=60
        ) as client:
            for j in range(EACH):
                r = client.post(
                    f"/v1/libraries/{library}/assets",
                    json=asset_body(rng, agent_id=f"w{i}"),
                    headers={"Idempotency-Key": f"{i}-{j}"},
                )
                with lock:
                    (
                        results.append(r.json())
                        if r.status_code == 201
                        else errors.append(f"{r.status_code} {r.text[:200]}")
                    )

    threads = [threading.Thread(target=writer, args=(i,)) for i in range(WRITERS)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors, errors[:3]
    return results


def check_invariants(client: httpx.Client, library: str, results: list[dict]) -> None:
    total = WRITERS * EACH
    assert len(results) == total
    versions = [r["library_version"] for r in results]
    assert len(set(versions)) == total  # every commit got its own version
    lib = client.get(f"/v1/libraries/{library}").json()
    assets = client.get(f"/v1/libraries/{library}/assets", params={"limit": 500}).json()["items"]
    assert lib["size"] == len(assets) <= K_MAX
    assert sum(a["count"] for a in assets) == lib["submissions"] == total
    events, cursor = [], None
    while True:
        page = client.get(
            f"/v1/libraries/{library}/events", params={"limit": 500, **({"cursor": cursor} if cursor else {})}
        ).json()
        events += page["items"]
        cursor = page["next_cursor"]
        if not cursor:
            break
    commits = [e for e in events if e["kind"] in ("asset_added", "asset_merged")]
    assert len(commits) == total
    assert all(e["detail"]["size"] <= K_MAX for e in commits)  # after every commit
    trail = [e["detail"]["version"] for e in commits]
    assert trail == sorted(trail) and len(set(trail)) == total  # strictly increasing in commit order
    assert sum(e["kind"] == "asset_added" for e in commits) == K_MAX


def test_concurrent_writers_keep_the_budget_and_counts(server, admin, lib_name):
    make_library(admin, lib_name, k_max=K_MAX)
    check_invariants(admin, lib_name, hammer([server.url], lib_name))


@pytest.mark.slow
def test_two_server_processes_over_one_postgres_keep_the_invariants(request, tmp_path):
    url = make_database_url("postgresql", tmp_path, request)
    servers = [ServerProcess(url), ServerProcess(url)]
    starters = [threading.Thread(target=s.start) for s in servers]  # both migrate the empty database at once
    for t in starters:
        t.start()
    for t in starters:
        t.join()
    try:
        with servers[0].client() as client:
            make_library(client, "shared", k_max=K_MAX)
            results = hammer([s.url for s in servers], "shared")
            check_invariants(client, "shared", results)
    finally:
        for s in servers:
            s.stop()


@pytest.mark.slow
def test_several_workers_start_on_one_empty_database_and_serve(tmp_path):
    server = ServerProcess(f"sqlite:///{tmp_path / 'workers.db'}", workers=2).start()
    try:
        with server.client() as client:
            make_library(client, "w", k_max=4)
            rng = np.random.default_rng(0)
            for _ in range(12):
                assert client.post("/v1/libraries/w/assets", json=asset_body(rng)).status_code == 201
            lib = client.get("/v1/libraries/w").json()
            assert lib["size"] == 4 and lib["submissions"] == 12
    finally:
        server.stop()


def test_bridges_that_miss_the_cache_together_load_the_library_once(database_url):
    """After a change, every bridge in flight on a worker misses its cache at once: one of them
    reads the library, the others wait for it (a K = 4,096 library is 72 MB of prompts)."""
    import sqlalchemy

    from assetbridge.schemas import AssetSubmission, LibraryCreate
    from assetbridge.server.auth import Principal
    from assetbridge.server.db import open_database
    from assetbridge.server.schema_version import ensure_schema
    from assetbridge.server.service import LibraryService
    from assetbridge.server.settings import Settings

    db = open_database(Settings(database_url=database_url))
    ensure_schema(db.write_engine, database_url)
    service = LibraryService(db)
    admin = Principal("test", "admin", None)
    service.create_library(LibraryCreate(name="herd", feature_space="test@1", dim=8, prompt_len=2, k_max=64), admin)
    rng = np.random.default_rng(0)
    for _ in range(40):
        service.submit("herd", AssetSubmission.model_validate(asset_body(rng)), None, admin)
    loads = []

    def count(conn, cursor, statement, parameters, context, executemany):
        if "FROM assets" in statement and "assets.prompt" in statement:
            loads.append(statement)

    sqlalchemy.event.listen(db.read_engine, "before_cursor_execute", count)
    start = threading.Barrier(8)
    seen = []

    def bridge() -> None:
        start.wait()
        seen.append(service.cached_library("herd").version)

    threads = [threading.Thread(target=bridge) for _ in range(8)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    db.dispose()
    assert len(seen) == 8 and len(set(seen)) == 1
    assert len(loads) == 1, loads

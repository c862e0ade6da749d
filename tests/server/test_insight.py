"""The console's views: the asset map (classical MDS on W2), an asset's provenance, activity."""

from __future__ import annotations

from datetime import UTC, datetime, timedelta

import numpy as np
import pytest

from assetbridge.core import Library, LibrarySpec, pairwise_w2
from assetbridge.server.errors import Unprocessable
from assetbridge.server.insight import asset_map, principal_axes
from assetbridge.server.storage import Summary
from tests.support.bodies import DIM, asset_body, decode, make_library


def summary_of(library: Library) -> Summary:
    return Summary(
        version=library.version,
        ids=[a.id for a in library.assets],
        stats=library.stats_matrix(),
        counts=[a.count for a in library.assets],
        uncertainty=[a.uncertainty for a in library.assets],
        agent_ids=[a.agent_id for a in library.assets],
        source_stats=library.source_stats,
    )


def _stats(admin, name) -> tuple[list[str], np.ndarray]:
    items = admin.get(f"/v1/libraries/{name}/assets", params={"include": "tensors", "limit": 500}).json()["items"]
    return [a["id"] for a in items], np.stack([np.r_[decode(a["mean"]), decode(a["std"])] for a in items])


def test_the_map_is_pca_of_the_statistics_and_its_distances_are_w2(admin, lib_name, rng):
    make_library(admin, lib_name, k_max=12)
    for _ in range(12):
        body = asset_body(rng)
        body["mean"] = (np.array(body["mean"]) * rng.uniform(0.5, 3, size=DIM)).tolist()  # unequal spread
        assert admin.post(f"/v1/libraries/{lib_name}/assets", json=body).status_code == 201
    source = {"mean": [0.0] * DIM, "std": [1.0] * DIM}
    assert admin.put(f"/v1/libraries/{lib_name}/source-stats", json={"layers": [source]}).status_code == 200
    drawn = admin.get(f"/v1/libraries/{lib_name}/map", params={"distances": "true"}).json()
    ids, stats = _stats(admin, lib_name)
    assert drawn["ids"] == ids
    centred = stats.astype(np.float64) - stats.mean(axis=0)
    u, s, vt = np.linalg.svd(centred, full_matrices=False)
    reference = centred @ vt[:2].T
    coords = np.c_[drawn["x"], drawn["y"]]
    for j in range(2):  # the same axes up to sign
        sign = np.sign(coords[:, j] @ reference[:, j])
        np.testing.assert_allclose(coords[:, j], sign * reference[:, j], atol=1e-4)
    np.testing.assert_allclose(drawn["explained"], s[:2] ** 2 / np.sum(s**2), rtol=1e-4)
    np.testing.assert_allclose(np.array(drawn["distances"]), pairwise_w2(stats), atol=1e-4)
    # a projection never lengthens a distance
    planar = np.linalg.norm(coords[:, None, :] - coords[None, :, :], axis=-1)
    assert np.all(planar <= np.array(drawn["distances"]) + 1e-4)
    point = (np.r_[source["mean"], source["std"]] - stats.mean(axis=0)) @ vt[:2].T
    assert abs(abs(drawn["source"]["x"]) - abs(point[0])) < 1e-4
    assert admin.get(f"/v1/libraries/{lib_name}/map").json()["distances"] is None


def test_principal_axes_handle_tiny_and_flat_libraries():
    axes, variance = principal_axes(np.zeros((1, 6)))
    assert axes.shape == (6, 2) and np.all(variance == 0)
    axes, variance = principal_axes(np.zeros((0, 6)))
    assert axes.shape == (6, 2)
    empty = asset_map("x", summary_of(Library(LibrarySpec(dim=3, prompt_len=1))), distances=True)
    assert empty.ids == [] and empty.distances == []


def test_the_distance_matrix_is_refused_for_large_libraries():
    spec = LibrarySpec(dim=2, prompt_len=1, k_max=1100)
    library = Library(spec)
    rng = np.random.default_rng(0)
    for _ in range(1025):
        library.submit(rng.normal(size=(1, 2)), np.r_[rng.normal(size=2), rng.uniform(0.5, 1, size=2)], 0.1)
    with pytest.raises(Unprocessable) as refused:
        asset_map("big", summary_of(library), distances=True)
    assert refused.value.loc == ("query", "distances")
    assert len(asset_map("big", summary_of(library), distances=False).x) == 1025


def test_an_assets_detail_names_its_neighbours_contributor_and_events(server, admin, lib_name, rng):
    make_library(admin, lib_name, k_max=3)
    for _ in range(6):
        assert (
            admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng, agent_id="robot-1")).status_code == 201
        )
    ids, stats = _stats(admin, lib_name)
    detail = admin.get(f"/v1/libraries/{lib_name}/assets/{ids[0]}/detail", params={"neighbours": 5}).json()
    expected = np.sqrt(np.sum((stats.astype(np.float64) - stats[0]) ** 2, axis=1))
    order = [ids[i] for i in np.argsort(expected)[1:]]
    assert [n["id"] for n in detail["neighbours"]] == order
    np.testing.assert_allclose([n["w2"] for n in detail["neighbours"]], np.sort(expected)[1:], rtol=1e-5)
    assert detail["contributor"] == "env-admin" and detail["asset"]["agent_id"] == "robot-1"
    kinds = [e["kind"] for e in detail["events"]]
    assert kinds[0] == "asset_added" and all(e["detail"]["asset_id"] == ids[0] for e in detail["events"])
    assert detail["source_w2"] is None
    agent = admin.post("/v1/keys", json={"role": "agent"}).json()["key"]
    with server.client(agent) as as_agent:
        seen = as_agent.get(f"/v1/libraries/{lib_name}/assets/{ids[0]}/detail").json()
    assert seen["contributor"] is None and seen["events"] == [] and len(seen["neighbours"]) == 2
    missing = admin.get(f"/v1/libraries/{lib_name}/assets/nope/detail")
    assert missing.status_code == 404
    bad = admin.get(f"/v1/libraries/{lib_name}/assets/{ids[0]}/detail", params={"neighbours": 0})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["query", "neighbours"]


def test_activity_counts_submissions_and_bridges(server, admin, lib_name, rng):
    make_library(admin, lib_name, k_max=2)
    for _ in range(5):
        admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    q = {"mean": [0.0] * DIM, "std": [1.0] * DIM}
    for _ in range(3):
        assert admin.post(f"/v1/libraries/{lib_name}/bridge", json=q).status_code == 200
    assert admin.post(f"/v1/libraries/{lib_name}/bridges", json={"targets": [q, q]}).status_code == 200
    since = (datetime.now(UTC) - timedelta(minutes=30)).isoformat()
    seen = admin.get(f"/v1/libraries/{lib_name}/activity", params={"since": since, "interval": "minute"}).json()
    assert seen["bucket_seconds"] == 60 and 30 <= len(seen["buckets"]) <= 32
    total = {k: sum(b[k] for b in seen["buckets"]) for k in ("added", "merged", "refused", "bridges")}
    assert total == {"added": 2, "merged": 3, "refused": 0, "bridges": 5}
    by_day = admin.get(f"/v1/libraries/{lib_name}/activity", params={"interval": "day"}).json()
    assert sum(b["bridges"] for b in by_day["buckets"]) == 5
    too_many = admin.get(
        f"/v1/libraries/{lib_name}/activity", params={"since": "2000-01-01T00:00:00", "interval": "minute"}
    )
    assert too_many.status_code == 422 and too_many.json()["detail"][0]["loc"] == ["query", "interval"]
    bad = admin.get(f"/v1/libraries/{lib_name}/activity", params={"interval": "week"})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["query", "interval"]
    assert admin.get("/v1/libraries/no-such/activity").status_code == 404
    with server.client(None) as anon:
        text = anon.get("/metrics").text
    assert f'assetbridge_bridges_total{{empty="false",library="{lib_name}",method="exact"}} 5.0' in text


def test_events_newest_first_and_large_asset_pages(admin, lib_name, rng):
    make_library(admin, lib_name, k_max=40)
    for _ in range(30):
        admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    oldest = admin.get(f"/v1/libraries/{lib_name}/events", params={"limit": 500}).json()["items"]
    newest, cursor = [], None
    while True:
        params = {"limit": 7, "order": "newest", **({"cursor": cursor} if cursor else {})}
        page = admin.get(f"/v1/libraries/{lib_name}/events", params=params).json()
        newest += page["items"]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert [e["id"] for e in newest] == [e["id"] for e in reversed(oldest)]
    bad = admin.get(f"/v1/libraries/{lib_name}/events", params={"order": "sideways"})
    assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["query", "order"]
    # an event id past what the database stores (found by the full fuzz: a 500 on SQLite at 2^70); events.id
    # is 64-bit on both databases
    for huge in (2**63, 2**70):
        r = admin.get(f"/v1/libraries/{lib_name}/events", params={"after": huge})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["query", "after"], r.text
    last = admin.get(f"/v1/libraries/{lib_name}/events", params={"after": 2**63 - 1}).json()
    assert last["items"] == [] and last["next_cursor"] is None
    page = admin.get(f"/v1/libraries/{lib_name}/assets", params={"limit": 5000}).json()
    assert len(page["items"]) == 30 and page["next_cursor"] is None
    assert admin.get(f"/v1/libraries/{lib_name}/assets", params={"limit": 5000}).json() == page  # kept per version
    admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng))
    again = admin.get(f"/v1/libraries/{lib_name}/assets", params={"limit": 5000}).json()
    assert len(again["items"]) == 31 and again["library_version"] == page["library_version"] + 1
    refused = admin.get(f"/v1/libraries/{lib_name}/assets", params={"limit": 501, "include": "tensors"})
    assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["query", "limit"]
    assert admin.get(f"/v1/libraries/{lib_name}/assets", params={"limit": 5001}).status_code == 422


def test_event_and_idempotency_ids_run_past_32_bits(server, admin, lib_name, rng):
    """A fleet's audit trail gains an event per submission (and an Idempotency-Key's answer a row): ids past
    2^31 - 1, where PostgreSQL's integer and its sequence stopped, are stored and followed."""
    import sqlalchemy

    start = 2**31 + 5
    engine = sqlalchemy.create_engine(server.settings.database_url)
    with engine.begin() as conn:
        if conn.dialect.name == "postgresql":
            for table in ("events", "idempotency_keys"):
                conn.execute(sqlalchemy.text(f"select setval(pg_get_serial_sequence('{table}', 'id'), {start})"))
        else:  # SQLite's rowid goes on from the largest id: an event of another library at start
            conn.execute(
                sqlalchemy.text(
                    "insert into events (id, library, kind, actor, detail, created_at) "
                    "values (:id, 'elsewhere', 'library_created', 'k', '{}', :now)"
                ),
                {"id": start, "now": datetime.now(UTC)},
            )
    make_library(admin, lib_name, k_max=4)
    headers = {"Idempotency-Key": f"{lib_name}/first"}
    body = asset_body(rng)
    first = admin.post(f"/v1/libraries/{lib_name}/assets", json=body, headers=headers)
    assert first.status_code == 201, first.text
    replay = admin.post(f"/v1/libraries/{lib_name}/assets", json=body, headers=headers)
    assert replay.json() == first.json()  # the answer stored under a wide id is found again
    with engine.connect() as conn:
        stored = conn.execute(sqlalchemy.text("select max(id) from idempotency_keys")).scalar()
    engine.dispose()
    trail = admin.get(f"/v1/libraries/{lib_name}/events", params={"after": 2**31}).json()["items"]
    assert [e["kind"] for e in trail] == ["library_created", "asset_added"]
    assert all(e["id"] > start for e in trail)
    assert stored is not None and (stored > start or server.settings.database_url.startswith("sqlite"))
    later = admin.get(f"/v1/libraries/{lib_name}/events", params={"after": trail[0]["id"]}).json()["items"]
    assert [e["id"] for e in later] == [trail[1]["id"]]


def test_migration_0005_widens_the_ids_of_a_database_at_their_limit(database_url):
    """A PostgreSQL database at 0004 whose events sequence is at its last 32-bit value: after the upgrade the
    next ids go past it (SQLite's ids are 64-bit already; the upgrade leaves them be)."""
    import sqlalchemy
    from alembic import command

    from assetbridge.server.schema_version import alembic_config, upgrade

    engine = sqlalchemy.create_engine(database_url)
    with engine.begin() as conn:
        config = alembic_config(database_url)
        config.attributes["connection"] = conn
        command.upgrade(config, "0004")
        postgres = conn.dialect.name == "postgresql"
        if postgres:
            conn.execute(sqlalchemy.text("select setval(pg_get_serial_sequence('events', 'id'), 2147483647)"))
    upgrade(engine, database_url)
    insert = sqlalchemy.text(
        "insert into events (library, kind, actor, detail, created_at) values ('old', 'library_created', 'k', '{}', :now)"
    )
    with engine.begin() as conn:
        for _ in range(2):
            conn.execute(insert, {"now": datetime.now(UTC)})
        ids = conn.execute(sqlalchemy.text("select id from events order by id")).scalars().all()
    engine.dispose()
    assert ids == ([2**31, 2**31 + 1] if postgres else [1, 2])


def test_migration_0004_gives_old_events_their_asset(database_url):
    """A database at revision 0003 holding events: after the upgrade each names its asset."""
    import sqlalchemy
    from alembic import command

    from assetbridge.server.schema_version import alembic_config, upgrade

    engine = sqlalchemy.create_engine(database_url)
    with engine.begin() as conn:
        config = alembic_config(database_url)
        config.attributes["connection"] = conn
        command.upgrade(config, "0003")
        events = sqlalchemy.table(
            "events",
            sqlalchemy.column("library"),
            sqlalchemy.column("kind"),
            sqlalchemy.column("actor"),
            sqlalchemy.column("detail", sqlalchemy.JSON),
            sqlalchemy.column("created_at", sqlalchemy.DateTime(timezone=True)),
        )
        now = datetime.now(UTC)
        conn.execute(
            sqlalchemy.insert(events),
            [
                {
                    "library": "old",
                    "kind": "asset_added",
                    "actor": "k",
                    "detail": {"asset_id": "a1"},
                    "created_at": now,
                },
                {"library": "old", "kind": "library_created", "actor": "k", "detail": {}, "created_at": now},
            ],
        )
    upgrade(engine, database_url)
    with engine.connect() as conn:
        rows = conn.execute(sqlalchemy.text("select kind, asset_id from events order by id")).all()
    engine.dispose()
    assert [tuple(r) for r in rows] == [("asset_added", "a1"), ("library_created", None)]

"""Bounded growth over months (server/retention.py, the snapshot budget in server/service/snapshots.py): the
bridge counts rolled up from minutes to hours to days with every total kept, and a simulated year of
one busy library, clock injected into the sweeps and the console's activity, in which every table
that grows with use stays bounded while every figure the console shows stays right."""

from __future__ import annotations

import random
from collections import defaultdict
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
import sqlalchemy as sa

from assetbridge.server.insight import activity
from assetbridge.server.models import BridgeCountRow, EventRow
from assetbridge.server.retention import DAY, HOUR, Retention, sweep
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, LiveServer

NOW = datetime(2026, 12, 17, 12, 0, tzinfo=UTC)


def _floor(moment: datetime, unit: timedelta) -> datetime:
    epoch = datetime(1970, 1, 1, tzinfo=UTC)
    return epoch + (moment - epoch) // unit * unit


def _counts(db) -> list[tuple[str, datetime, int]]:
    with db.read() as session:
        rows = session.execute(sa.select(BridgeCountRow.library, BridgeCountRow.minute, BridgeCountRow.bridges)).all()
    return [(lib, m if m.tzinfo else m.replace(tzinfo=UTC), int(n)) for lib, m, n in rows]


def _sums(rows, unit: timedelta) -> dict[tuple[str, datetime], int]:
    out: dict[tuple[str, datetime], int] = defaultdict(int)
    for library, minute, n in rows:
        out[(library, _floor(minute, unit))] += n
    return dict(out)


def test_old_minutes_roll_up_to_hours_and_days_and_every_total_stays(db):
    rng = random.Random(0)
    written = []
    with db.write() as session:
        for library in ("a", "b"):
            for minute in range(0, 5 * 24 * 60, 7):  # five days, a bucket every 7 minutes
                at = NOW - timedelta(minutes=minute)
                at = at.replace(second=0, microsecond=0)
                n = rng.randint(1, 50)
                session.add(BridgeCountRow(library=library, minute=at, bridges=n))
                written.append((library, at, n))
    retention = Retention(hourly_after=timedelta(days=1), daily_after=timedelta(days=3))
    removed = sweep(db, retention, now=NOW)["bridge_counts"]
    left = _counts(db)
    assert removed == len(written) - len(left) > 0
    hourly, daily = _floor(NOW - timedelta(days=1), HOUR), _floor(NOW - timedelta(days=3), DAY)
    for _, minute, _ in left:
        if minute < daily:
            assert minute == _floor(minute, DAY)
        elif minute < hourly:
            assert minute == _floor(minute, HOUR)
    assert any(minute >= hourly and minute != _floor(minute, HOUR) for _, minute, _ in left)  # recent: untouched
    assert _sums(left, DAY) == _sums(written, DAY)  # every day's total, per library
    recent = [r for r in written if r[1] >= daily]
    assert _sums([r for r in left if r[1] >= daily], HOUR) == _sums(recent, HOUR)  # and every hour's since
    assert sum(n for *_, n in left) == sum(n for *_, n in written)
    assert sweep(db, retention, now=NOW)["bridge_counts"] == 0  # a second sweep finds nothing to do
    assert sorted(_counts(db)) == sorted(left)


@pytest.mark.slow
def test_a_simulated_year_of_one_busy_library_keeps_every_table_bounded(db, figures, database_url):
    """A year, a day at a time: the library's bridges (a sample of its minutes, 60 a day, each the
    bridges of 24 minutes) and 40 submission events a day, then the day's sweep under the default
    retentions (events 30 days here, bridge counts 90, hours after 2, days after 30). After each
    month the console's daily activity over the last 90 days is checked against what was written."""
    retention = Retention.of_days(events=30, bridge_counts=90, hourly_after=2, daily_after=30)
    rng = random.Random(1)
    start = datetime(2026, 1, 1, tzinfo=UTC)
    truth: dict[datetime, int] = defaultdict(int)  # bridges per day
    most = {"bridge_counts": 0, "events": 0}
    written = {"bridge_counts": 0, "events": 0}
    for day in range(365):
        base = start + timedelta(days=day)
        counts, events = [], []
        for slot in range(60):
            minute = base + timedelta(minutes=24 * slot + rng.randrange(24))
            n = rng.randint(1, 400)
            counts.append({"library": "busy", "minute": minute, "bridges": n})
            truth[base] += n
        for i in range(40):
            at = base + timedelta(seconds=rng.randrange(86_400))
            events.append(
                {"library": "busy", "kind": "asset_added", "actor": "k", "detail": {"i": i}, "created_at": at}
            )
        with db.write() as session:
            session.execute(sa.insert(BridgeCountRow), counts)
            session.execute(sa.insert(EventRow), events)
        written["bridge_counts"] += len(counts)
        written["events"] += len(events)
        now = base + DAY
        sweep(db, retention, now=now)
        with db.read() as session:
            for table, model in (("bridge_counts", BridgeCountRow), ("events", EventRow)):
                most[table] = max(most[table], session.scalar(sa.select(sa.func.count()).select_from(model)))
        if day % 30 == 29:
            with db.read() as session:
                shown = activity(session, "busy", now - timedelta(days=89), 86_400, now - timedelta(seconds=1))
            for bucket in shown.buckets:
                assert bucket.bridges == truth[bucket.start], (day, bucket.start)
    # bounded: 2 days of minutes, 28 of hours (at most 24 a day), 60 of days; 30 days of events
    assert most["bridge_counts"] <= 3 * 60 + 29 * 24 + 61, most
    assert most["events"] <= 31 * 40, most
    figures(
        "simulated_year_" + database_url.split(":")[0].split("+")[0],
        days=365,
        bridge_count_rows_written=written["bridge_counts"],
        bridge_count_rows_most=most["bridge_counts"],
        event_rows_written=written["events"],
        event_rows_most=most["events"],
    )


def test_snapshots_stay_within_their_budget(tmp_path):
    """The oldest automatic snapshots make room; a manual snapshot that cannot fit is refused (409) and
    deletes nothing; an automatic one that cannot fit is not taken, and the change it guards goes on."""
    url = f"sqlite:///{tmp_path / 'snap.db'}"
    probe = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY)).start()
    rng = np.random.default_rng(0)
    with probe.client() as admin:
        make_library(admin, "kept", k_max=30)
        for _ in range(20):
            admin.post("/v1/libraries/kept/assets", json=asset_body(rng))
        one = admin.post("/v1/libraries/kept/snapshots").json()
        size = _snapshot_bytes(url)  # one snapshot of the library as it is (20 assets)
        admin.delete(f"/v1/libraries/kept/snapshots/{one['id']}")
    probe.stop()
    budget = int(2.5 * size)
    server = LiveServer(
        Settings(database_url=url, admin_key=ADMIN_KEY, snapshot_budget_bytes=budget, snapshot_retention=10)
    ).start()
    try:
        with server.client() as admin:
            for k_max in (19, 18, 17, 16, 15):  # each cut merges, and takes an automatic snapshot first
                assert admin.patch("/v1/libraries/kept", json={"k_max": k_max}).status_code == 200
            taken = admin.get("/v1/libraries/kept/snapshots").json()
            used = _snapshot_bytes(url)
            assert used <= budget and 1 <= len(taken) < 5, (used, budget, len(taken))
            assert all(s["reason"] == "before_k_max" for s in taken)
            newest = [s["version"] for s in taken]
            assert newest == sorted(newest, reverse=True)  # the oldest went first
            manual = admin.post("/v1/libraries/kept/snapshots")
            assert manual.status_code == 201  # made room by dropping automatic ones
            made = [admin.post("/v1/libraries/kept/snapshots").status_code for _ in range(4)]
            assert 409 in made and made.index(409) >= 1, made  # manual ones until the budget is full of them
            before = admin.get("/v1/libraries/kept/snapshots").json()
            refused = admin.post("/v1/libraries/kept/snapshots")
            assert refused.status_code == 409 and "ASSETBRIDGE_SNAPSHOT_BUDGET_BYTES" in refused.json()["detail"]
            assert admin.get("/v1/libraries/kept/snapshots").json() == before  # nothing deleted
            cut = admin.patch("/v1/libraries/kept", json={"k_max": 10})  # no room for its snapshot: goes on
            assert cut.status_code == 200 and cut.json()["size"] == 10
            assert admin.get("/v1/libraries/kept/snapshots").json() == before
            assert _snapshot_bytes(url) <= budget
    finally:
        server.stop()


def _snapshot_bytes(url: str) -> int:
    engine = sa.create_engine(url)
    with engine.connect() as conn:
        total = conn.execute(sa.text("select coalesce(sum(length(data)), 0) from snapshots")).scalar()
    engine.dispose()
    return int(total or 0)

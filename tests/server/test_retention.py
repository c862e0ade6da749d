"""Retention of the tables that grow with use (server/retention.py): events and bridge counts older
than their retention are deleted, in batches, and nothing else is."""

from __future__ import annotations

import logging
import time
from datetime import UTC, datetime, timedelta

import pytest
import sqlalchemy as sa
from pydantic import ValidationError

from assetbridge.server.models import BridgeCountRow, EventRow
from assetbridge.server.periodic import Periodic
from assetbridge.server.retention import Retention, sweep
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, LiveServer

NOW = datetime(2026, 12, 17, 12, 0, tzinfo=UTC)


def _fill(db, event_ages_days: list[float], count_ages_minutes: list[int]) -> None:
    with db.write() as session:
        for i, age in enumerate(event_ages_days):
            session.add(
                EventRow(
                    library=f"lib-{i % 3}",
                    kind="asset_added",
                    actor="k",
                    detail={"i": i},
                    created_at=NOW - timedelta(days=age),
                )
            )
        for age in count_ages_minutes:
            minute = (NOW - timedelta(minutes=age)).replace(second=0)
            for library in ("a", "b"):
                session.add(BridgeCountRow(library=library, minute=minute, bridges=age + 1))


def _left(db) -> tuple[list[int], list[tuple[str, datetime]]]:
    with db.read() as session:
        events = [row.detail["i"] for row in session.scalars(sa.select(EventRow).order_by(EventRow.id))]
        counts = session.execute(sa.select(BridgeCountRow.library, BridgeCountRow.minute)).all()
    return events, [(library, minute) for library, minute in counts]


def test_sweep_deletes_exactly_the_rows_past_their_retention_in_batches(db):
    event_ages = [40, 31, 29.9, 45, 1, 30.01, 0, 100, 12, 33, 2]  # days
    count_ages = [0, 59, 60 * 24 * 3, 60 * 24 * 9, 60 * 24 * 10 + 1, 60 * 24 * 12, 60 * 24 * 40]  # minutes
    _fill(db, event_ages, count_ages)
    retention = Retention(events=timedelta(days=30), bridge_counts=timedelta(days=10))
    deleted = sweep(db, retention, now=NOW, batch=2)  # 6 old events: three full batches and an empty one
    old_events = [i for i, age in enumerate(event_ages) if age > 30]
    old_minutes = [age for age in count_ages if age > 60 * 24 * 10]
    assert deleted == {"events": len(old_events), "bridge_counts": 2 * len(old_minutes)}
    events, counts = _left(db)
    assert events == [i for i in range(len(event_ages)) if i not in old_events]
    cutoff = NOW - timedelta(days=10)
    assert len(counts) == 2 * (len(count_ages) - len(old_minutes))
    assert all(minute.replace(tzinfo=UTC) >= cutoff for _, minute in counts)
    assert sweep(db, retention, now=NOW) == {"events": 0, "bridge_counts": 0}  # nothing left to delete


def test_no_retention_keeps_everything(db):
    _fill(db, [400, 3000], [60 * 24 * 365])
    assert sweep(db, Retention(), now=NOW) == {"events": 0, "bridge_counts": 0}
    events, counts = _left(db)
    assert events == [0, 1] and len(counts) == 2
    assert Retention.of_days(0, 0) == Retention()
    assert Retention.of_days(7, 0.5) == Retention(timedelta(days=7), timedelta(hours=12))


@pytest.mark.parametrize("field", ["event_retention_days", "bridge_count_retention_days", "retention_sweep_seconds"])
def test_a_negative_retention_setting_is_refused_naming_it(field):
    with pytest.raises(ValidationError) as caught:
        Settings(**{field: -1})
    assert caught.value.errors()[0]["loc"] == (field,)


def test_a_running_server_sweeps_old_events_and_keeps_new_ones(database_url, rng):
    settings = Settings(
        database_url=database_url, admin_key=ADMIN_KEY, event_retention_days=30, retention_sweep_seconds=1
    )
    live = LiveServer(settings).start()
    try:
        with live.client() as admin:
            make_library(admin, "kept", k_max=4)
            assert admin.post("/v1/libraries/kept/assets", json=asset_body(rng)).status_code == 201
            engine = sa.create_engine(database_url)
            with engine.begin() as conn:
                conn.execute(
                    sa.insert(EventRow.__table__),
                    [
                        {
                            "library": "gone",
                            "kind": "library_created",
                            "actor": "k",
                            "detail": {},
                            "created_at": datetime.now(UTC) - timedelta(days=31),
                        }
                    ],
                )
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                with engine.connect() as conn:
                    old = conn.execute(sa.text("select count(*) from events where library = 'gone'")).scalar()
                if old == 0:
                    break
                time.sleep(0.2)
            engine.dispose()
            assert old == 0, "the server did not sweep the 31-day-old event"
            trail = admin.get("/v1/libraries/kept/events").json()["items"]
            assert [e["kind"] for e in trail] == ["library_created", "asset_added"]
    finally:
        live.stop()


def test_periodic_work_goes_on_after_a_failure_and_stops_when_asked(caplog):
    calls: list[float] = []

    def work() -> None:
        calls.append(time.monotonic())
        if len(calls) == 2:
            raise OSError("the database is down")

    periodic = Periodic("test-periodic", 0.02, work, "work failed (%s)")
    with caplog.at_level(logging.WARNING, logger="assetbridge.server"):
        periodic.start()
        deadline = time.monotonic() + 10
        while len(calls) < 4 and time.monotonic() < deadline:
            time.sleep(0.01)
        periodic.stop()
    assert len(calls) >= 4  # the failed second call did not end the loop
    assert "work failed (OSError)" in caplog.text
    stopped = len(calls)
    time.sleep(0.1)
    assert len(calls) == stopped

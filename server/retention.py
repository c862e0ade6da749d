"""Retention of the two tables that grow with use: the audit trail (events, a row per submission)
and the bridge counts (a row per library and minute with bridges).

Bridge counts are also rolled up as they age: past `hourly_after` a library's minutes become one
row per hour, past `daily_after` one per day, each the sum of what it replaces (the console's
totals stay right; only their resolution goes). A busy library then holds about 2 days x 1,440 +
28 x 24 + 60 rows under the defaults, not 90 x 1,440. Rows are rolled up a day at a time, under a
lock (PostgreSQL: an advisory lock), so workers sweeping at once never count a bucket twice.

Each worker sweeps every `retention_sweep_seconds` (an hour by default) in a daemon thread that the app's lifespan starts and stops.
Rows older than their table's retention are deleted in batches, one short transaction each, so a
sweep never holds many locks for long, even the first one after a retention was set on a year of
rows. Workers sweeping at once delete what is left; none fails for another's work. A retention of
None keeps the table's rows for ever (the events' default: the trail is what the provenance, a
key's contributions and the audit read, and they show only what is kept).
"""

from __future__ import annotations

import logging
from collections import defaultdict
from dataclasses import dataclass
from datetime import UTC, datetime, timedelta

from sqlalchemy import delete, extract, func, select, text
from sqlalchemy.orm import Session

from .db import Database
from .models import BridgeCountRow, EventRow, utcnow
from .periodic import Periodic

log = logging.getLogger("assetbridge.server")

BATCH = 5000  # events deleted per transaction
COUNT_SPAN = timedelta(days=1)  # bridge counts deleted per transaction: at most a day's minutes of every library


@dataclass(frozen=True)
class Retention:
    """How long each table keeps its rows (None: for ever), and when bridge counts are rolled up to
    hours and to days (None: never)."""

    events: timedelta | None = None
    bridge_counts: timedelta | None = None
    hourly_after: timedelta | None = None
    daily_after: timedelta | None = None

    @classmethod
    def of_days(cls, events: float, bridge_counts: float, hourly_after: float = 0, daily_after: float = 0) -> Retention:
        """From the settings' days, where 0 means for ever (or never)."""
        days = [timedelta(days=d) if d > 0 else None for d in (events, bridge_counts, hourly_after, daily_after)]
        return cls(*days)


def sweep(db: Database, retention: Retention, now: datetime | None = None, batch: int = BATCH) -> dict[str, int]:
    """Delete the rows past their retention, events `batch` per transaction; returns how many of each
    table were deleted."""
    now = now or utcnow()
    deleted = {"events": 0, "bridge_counts": 0}
    if retention.events is not None:
        deleted["events"] = _sweep_events(db, now - retention.events, batch)
    if retention.bridge_counts is not None:
        deleted["bridge_counts"] = _sweep_bridge_counts(db, now - retention.bridge_counts)
    if retention.hourly_after is not None:
        deleted["bridge_counts"] += roll_up(db, _floor(now - retention.hourly_after, HOUR), HOUR)
    if retention.daily_after is not None:
        deleted["bridge_counts"] += roll_up(db, _floor(now - retention.daily_after, DAY), DAY)
    return deleted


HOUR, DAY = timedelta(hours=1), timedelta(days=1)
_ROLL_UP_LOCK = 0x61627263  # "abrc"


def _floor(moment: datetime, unit: timedelta) -> datetime:
    epoch = datetime(1970, 1, 1, tzinfo=moment.tzinfo or UTC)
    return epoch + (moment - epoch) // unit * unit


def roll_up(db: Database, before: datetime, unit: timedelta) -> int:
    """Sum the bridge counts older than `before` (a multiple of `unit`) into one row per library and
    unit, a day of rows per transaction; returns how many rows fewer there are."""
    removed = 0
    while True:
        with db.write() as session:
            if session.get_bind().dialect.name == "postgresql":
                session.execute(text("select pg_advisory_xact_lock(:k)"), {"k": _ROLL_UP_LOCK})
                session.execute(text("set local time zone 'UTC'"))  # extract() reads hours in UTC
            start = _oldest_unrolled(session, before, unit)
            if start is None:
                return removed
            upto = min(_floor(start, DAY) + DAY, before)
            rows = session.execute(
                select(BridgeCountRow.library, BridgeCountRow.minute, BridgeCountRow.bridges).where(
                    BridgeCountRow.minute >= _floor(start, DAY), BridgeCountRow.minute < upto
                )
            ).all()
            sums: dict[tuple[str, datetime], int] = defaultdict(int)
            for library, minute, bridges in rows:
                sums[(library, _floor(_aware(minute), unit))] += int(bridges)
            session.execute(
                delete(BridgeCountRow).where(BridgeCountRow.minute >= _floor(start, DAY), BridgeCountRow.minute < upto)
            )
            session.add_all(BridgeCountRow(library=lib, minute=at, bridges=n) for (lib, at), n in sums.items())
        removed += len(rows) - len(sums)


def _oldest_unrolled(session: Session, before: datetime, unit: timedelta) -> datetime | None:
    """The oldest bridge count before `before` that is not at the start of its hour (or day)."""
    off = extract("minute", BridgeCountRow.minute) != 0
    if unit == DAY:
        off = off | (extract("hour", BridgeCountRow.minute) != 0)
    found = session.scalar(select(func.min(BridgeCountRow.minute)).where(BridgeCountRow.minute < before, off))
    return None if found is None else _aware(found)


def _aware(moment: datetime) -> datetime:
    return moment if moment.tzinfo is not None else moment.replace(tzinfo=UTC)


def _sweep_events(db: Database, before: datetime, batch: int) -> int:
    total = 0
    while True:
        with db.write() as session:
            ids = session.scalars(
                select(EventRow.id).where(EventRow.created_at < before).order_by(EventRow.id).limit(batch)
            ).all()
            if ids:
                session.execute(delete(EventRow).where(EventRow.id.in_(ids)))
        total += len(ids)
        if len(ids) < batch:
            return total


def _sweep_bridge_counts(db: Database, before: datetime) -> int:
    total = 0
    while True:
        with db.write() as session:
            oldest = session.scalar(select(func.min(BridgeCountRow.minute)).where(BridgeCountRow.minute < before))
            if oldest is None:
                return total
            upto = min(oldest + COUNT_SPAN, before)
            result = session.execute(delete(BridgeCountRow).where(BridgeCountRow.minute < upto))
        total += int(getattr(result, "rowcount", 0) or 0)


class Sweeper:
    """Sweeps every `every` seconds in a daemon thread, the first time one interval after start; a
    failed sweep (the database down) is logged and tried again at the next interval."""

    def __init__(self, db: Database, retention: Retention, every: float) -> None:
        self.db = db
        self.retention = retention
        self._sweeping = Periodic(
            "assetbridge-retention", every, self._sweep, "retention sweep failed (%s); tried later"
        )

    def start(self) -> None:
        if self.retention != Retention():  # everything kept for ever: nothing to sweep
            self._sweeping.start()

    def stop(self) -> None:
        self._sweeping.stop()

    def _sweep(self) -> None:
        deleted = sweep(self.db, self.retention)
        if any(deleted.values()):
            log.info("retention sweep deleted %d events and %d bridge counts", *deleted.values())

"""Retention of the two tables that grow with use: the audit trail (events, a row per submission)
and the bridge counts (a row per library and minute with bridges).

Each worker sweeps every `retention_sweep_seconds` (an hour by default) in a daemon thread that the app's lifespan starts and stops.
Rows older than their table's retention are deleted in batches, one short transaction each, so a
sweep never holds many locks for long, even the first one after a retention was set on a year of
rows. Workers sweeping at once delete what is left; none fails for another's work. A retention of
None keeps the table's rows for ever (the events' default: the trail is what the provenance, a
key's contributions and the audit read, and they show only what is kept).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from datetime import datetime, timedelta

from sqlalchemy import delete, func, select

from .db import Database
from .models import BridgeCountRow, EventRow, utcnow
from .periodic import Periodic

log = logging.getLogger("assetbridge.server")

BATCH = 5000  # events deleted per transaction
COUNT_SPAN = timedelta(days=1)  # bridge counts deleted per transaction: at most a day's minutes of every library


@dataclass(frozen=True)
class Retention:
    """How long each table keeps its rows (None: for ever)."""

    events: timedelta | None = None
    bridge_counts: timedelta | None = None

    @classmethod
    def of_days(cls, events: float, bridge_counts: float) -> Retention:
        """From the settings' days, where 0 means for ever."""
        return cls(
            timedelta(days=events) if events > 0 else None,
            timedelta(days=bridge_counts) if bridge_counts > 0 else None,
        )


def sweep(db: Database, retention: Retention, now: datetime | None = None, batch: int = BATCH) -> dict[str, int]:
    """Delete the rows past their retention, events `batch` per transaction; returns how many of each
    table were deleted."""
    now = now or utcnow()
    deleted = {"events": 0, "bridge_counts": 0}
    if retention.events is not None:
        deleted["events"] = _sweep_events(db, now - retention.events, batch)
    if retention.bridge_counts is not None:
        deleted["bridge_counts"] = _sweep_bridge_counts(db, now - retention.bridge_counts)
    return deleted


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

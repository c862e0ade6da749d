"""The audit trail: the one way an event is written (`Events`), and how they are listed.

Every write of the service records what it did as events of its library; they are collected
while the write is made and inserted together (one INSERT per transaction), so a group commit
of 64 submissions writes its 64 events in one statement. Recording an event does nothing else:
rate windows count submissions explicitly (service/rate.py).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from typing import Any

from sqlalchemy import Select, insert, select
from sqlalchemy.orm import Session

from assetbridge.schemas import EventPage

from .. import insight, storage
from ..errors import NotFound
from ..models import EventRow, LibraryRow, utcnow


class Events:
    """The events of one write, in order, inserted by `write` (in the write's transaction)."""

    def __init__(self, library: str) -> None:
        self.library = library
        self.rows: list[dict[str, Any]] = []

    def add(self, kind: str, actor: str, **detail: Any) -> None:
        self.rows.append(self.row(kind, actor, detail))

    def row(self, kind: str, actor: str, detail: dict[str, Any], now: datetime | None = None) -> dict[str, Any]:
        """One event of this library as a row, not yet added (detail's asset_id, if any, is also indexed)."""
        return {
            "library": self.library,
            "kind": kind,
            "actor": actor,
            "detail": detail,
            "asset_id": detail.get("asset_id"),
            "created_at": now or utcnow(),
        }

    def write(self, session: Session) -> None:
        if self.rows:
            session.execute(insert(EventRow), self.rows)
            self.rows = []


def record(session: Session, library: str, kind: str, actor: str, **detail: Any) -> None:
    """One event, written now: for the writes that make a single one."""
    events = Events(library)
    events.add(kind, actor, **detail)
    events.write(session)


@dataclass(frozen=True)
class EventFilter:
    """Which events of a library to list (GET .../events): None is no filter."""

    kinds: Sequence[str] | None = None
    actor: str | None = None
    since: datetime | None = None
    after: int | None = None  # an event id
    newest_first: bool = False

    def apply(self, query: Select[EventRow]) -> Select[EventRow]:
        if self.kinds:
            query = query.where(EventRow.kind.in_(self.kinds))
        if self.actor is not None:
            query = query.where(EventRow.actor == self.actor)
        if self.since is not None:
            since = self.since if self.since.tzinfo else self.since.replace(tzinfo=UTC)  # naive: UTC
            query = query.where(EventRow.created_at >= since.astimezone(UTC))
        if self.after is not None:
            query = query.where(EventRow.id > self.after)
        return query


def list_events(session: Session, name: str, cursor: str | None, limit: int, where: EventFilter | None) -> EventPage:
    """A page of a library's events; 404 only when it has none and does not exist (a deleted
    library's trail stays readable)."""
    after = storage.decode_cursor(cursor, int)
    query = select(EventRow).where(EventRow.library == name)
    if where is not None:
        query = where.apply(query)
    descending = where is not None and where.newest_first
    rows, next_cursor = storage.keyset_page(session, query, EventRow.id, after, limit, descending)
    if (
        not rows
        and after is None
        and session.scalars(select(LibraryRow.id).where(LibraryRow.name == name)).first() is None
    ):
        raise NotFound(f"library {name!r} has no events and does not exist")
    return EventPage(items=[insight.event_out(r) for r in rows], next_cursor=next_cursor)

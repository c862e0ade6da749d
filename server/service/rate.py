"""The per-key submission limit: an agent key makes at most a library's `submit_rate_per_minute`
submissions (refused ones included) in any minute; past it, 429 with Retry-After.

The window is counted in the database (the key's submission events of the last minute), so every
server process agrees. A key refused once is refused again by this process without a database
round trip until its window frees (`limited_for`: the request gate asks it before reading a body).
"""

from __future__ import annotations

import math
import threading
from datetime import datetime, timedelta

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from ..auth import Principal
from ..errors import RateLimited, over_limit
from ..models import EventRow, LibraryRow, utcnow

RATE_WINDOW = timedelta(minutes=1)
SUBMISSION_EVENTS = ("asset_added", "asset_merged", "asset_refused")


def _wait(until: datetime, now: datetime) -> int:
    return max(1, math.ceil((until - now).total_seconds()))


class RateLimiter:
    """This process's memory of refused keys, and the windows of one write (`windows`)."""

    def __init__(self, per_minute: int) -> None:
        self.per_minute = per_minute  # the deployment's default; a library's admission may set its own
        self._limited: dict[tuple[str, str], tuple[datetime, int]] = {}  # (library, key) -> (window frees, limit)
        self._lock = threading.Lock()

    def limit_of(self, row: LibraryRow) -> int:
        return int((row.admission or {}).get("submit_rate_per_minute") or self.per_minute)

    def limited_for(self, name: str, key_id: str) -> tuple[int, int] | None:
        """(seconds until this key may submit to this library again, the limit), if this process has
        refused it and its window has not freed; no database access."""
        with self._lock:
            found = self._limited.get((name, key_id))
            if found is None:
                return None
            now = utcnow()
            if found[0] <= now:
                self._limited.pop((name, key_id), None)
                return None
        return _wait(found[0], now), found[1]

    def gate(self, name: str, actor: Principal) -> None:
        """429 now for an agent this process already refused (before its submission is queued)."""
        if actor.role != "agent":
            return
        found = self.limited_for(name, actor.key_id)
        if found is not None:
            raise RateLimited(over_limit(actor.key_id, name, *found), retry_after=found[0])

    def forget_library(self, name: str) -> None:
        """A library's limit changed: this process refuses by the new one at once (other processes
        refuse by the old one until their window frees, at most a minute)."""
        with self._lock:
            self._limited = {k: t for k, t in self._limited.items() if k[0] != name}

    def windows(self, session: Session, row: LibraryRow) -> Windows:
        return Windows(self, session, row)

    def _refused(self, name: str, key_id: str, until: datetime, limit: int, now: datetime) -> None:
        with self._lock:
            self._limited[(name, key_id)] = (until, limit)
            if len(self._limited) > 10_000:  # forget the expired ones
                self._limited = {k: t for k, t in self._limited.items() if t[0] > now}


class Windows:
    """The rate windows of the agent keys submitting in one write: each read once, then counted in
    memory as the write's submissions are decided (`count`), so a batch decides each of its
    submissions as if it came alone."""

    def __init__(self, limiter: RateLimiter, session: Session, row: LibraryRow) -> None:
        self.limiter, self.session, self.row = limiter, session, row
        self.limit = limiter.limit_of(row)
        self._windows: dict[str, tuple[int, datetime | None]] = {}  # key -> (submissions in it, oldest)

    def check(self, actor: Principal, now: datetime) -> None:
        """429 once this agent's submissions in the last minute reach the limit; Retry-After is when
        the oldest of them leaves the window. Admin keys are not limited."""
        if actor.role != "agent":
            return
        count, oldest = self._window(actor.key_id, now)
        if count >= self.limit and oldest is not None:
            until = oldest + RATE_WINDOW
            self.limiter._refused(self.row.name, actor.key_id, until, self.limit, now)
            wait = _wait(until, now)
            raise RateLimited(over_limit(actor.key_id, self.row.name, wait, self.limit), retry_after=wait)

    def count(self, actor: Principal, now: datetime) -> None:
        """One more submission (added, merged or refused) of this key in its window."""
        window = self._windows.get(actor.key_id)
        if window is not None:
            self._windows[actor.key_id] = (window[0] + 1, window[1] or now)

    def _window(self, key_id: str, now: datetime) -> tuple[int, datetime | None]:
        window = self._windows.get(key_id)
        if window is None:
            count, oldest = self.session.execute(
                select(func.count(EventRow.id), func.min(EventRow.created_at)).where(
                    EventRow.library == self.row.name,
                    EventRow.actor == key_id,
                    EventRow.kind.in_(SUBMISSION_EVENTS),
                    EventRow.created_at > now - RATE_WINDOW,
                )
            ).one()
            if oldest is not None and oldest.tzinfo is None:  # SQLite hands back naive UTC
                oldest = oldest.replace(tzinfo=now.tzinfo)
            window = self._windows[key_id] = (int(count), oldest)
        return window

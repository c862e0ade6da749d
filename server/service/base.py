"""What every operation of the service shares: its settings, the database, and the one way a
write takes its library (`Context.locked`).

Writers lock their library row first (PostgreSQL: SELECT ... FOR UPDATE; SQLite: the BEGIN
IMMEDIATE write transaction), so the capacity check, the nearest-asset merge and the version bump
happen as one step, whatever the number of writers or server processes.
"""

from __future__ import annotations

import threading
import uuid
from collections import OrderedDict
from collections.abc import Hashable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import Generic, TypeVar

from sqlalchemy import select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from .. import storage
from ..db import Database
from ..models import DeploymentRow, LibraryRow, utcnow

V = TypeVar("V")  # what a Kept holds


@dataclass(frozen=True)
class ServiceSettings:
    """The service's knobs (server/settings.py maps them from the environment)."""

    idempotency_ttl: timedelta = timedelta(days=1)
    submit_rate_per_minute: int = 600
    snapshot_retention: int = 10  # automatic snapshots kept per library; 0 takes none
    snapshot_budget: int = 0  # bytes of snapshots per library; 0: no budget
    bridge_freshness: float = 0.0  # seconds a confirmed library version answers bridges without a query


class Context:
    """The database and the settings, handed to every part of the service."""

    def __init__(self, db: Database, settings: ServiceSettings) -> None:
        self.db = db
        self.settings = settings
        self._deployment: str | None = None

    @contextmanager
    def locked(self, name: str) -> Iterator[tuple[Session, LibraryRow]]:
        """A write transaction holding the library's row lock until it commits (or rolls back on
        any error): every write of a library goes through here."""
        with self.db.write() as session:
            yield session, storage.get_library(session, name, lock=True)

    @contextmanager
    def reading(self, name: str) -> Iterator[tuple[Session, LibraryRow]]:
        """A read snapshot and the library's row (404 if there is none)."""
        with self.db.read() as session:
            yield session, storage.get_library(session, name)

    def deployment_id(self) -> str:
        """This deployment's stable id: made once (the first worker to ask wins), then read."""
        if self._deployment is None:
            with self.db.read() as session:
                row = session.scalars(select(DeploymentRow)).first()
            if row is None:
                try:
                    with self.db.write() as session:
                        session.add(DeploymentRow(slot=1, id=f"dep_{uuid.uuid4().hex[:20]}", created_at=utcnow()))
                except IntegrityError:
                    pass  # another worker made it first
                with self.db.read() as session:
                    row = session.scalars(select(DeploymentRow)).one()
            self._deployment = row.id
        return self._deployment


class Kept(Generic[V]):
    """A few values by key, least recently used dropped first, safe across threads. The console's
    views key them by (library id, version, ...): what one version of a library holds never changes."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._items: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable) -> V | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key: Hashable, value: V) -> None:
        with self._lock:
            self._items[key] = value
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)

"""Engines and transactions.

SQLite (embedded default): WAL, a busy timeout, and every write transaction
opened with BEGIN IMMEDIATE, so writers queue on the database lock instead of
failing on upgrade. PostgreSQL: writers take a row lock on their library
(SELECT ... FOR UPDATE, see storage.lock_library), which serialises them across
server processes.
"""

from __future__ import annotations

import sqlite3
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field

from sqlalchemy import Engine, create_engine, event
from sqlalchemy.engine import URL, Connection, make_url
from sqlalchemy.orm import Session, sessionmaker

from .settings import Settings


@dataclass
class Database:
    url: str
    read_engine: Engine
    write_engine: Engine
    reader: sessionmaker[Session]
    writer: sessionmaker[Session]
    _sqlite_writers: threading.Lock = field(default_factory=threading.Lock)

    @property
    def is_sqlite(self) -> bool:
        return self.read_engine.dialect.name == "sqlite"

    @contextmanager
    def read(self) -> Iterator[Session]:
        with self.reader() as session:
            yield session

    @contextmanager
    def write(self) -> Iterator[Session]:
        """A session whose transaction commits on success and rolls back on any error.

        On SQLite, writers of this process also queue on a lock first: SQLite's
        own busy handler polls with growing sleeps, which makes waits unfair
        and long under contention. Other processes still queue on the database lock.
        """
        if self.is_sqlite:
            with self._sqlite_writers, self.writer() as session, session.begin():
                yield session
            return
        with self.writer() as session, session.begin():
            yield session

    def dispose(self) -> None:
        self.read_engine.dispose()
        if self.write_engine is not self.read_engine:
            self.write_engine.dispose()


def _timeouts(settings: Settings, url: URL) -> dict[str, str]:
    """Server-side bounds on a statement and on waiting for a lock: a slow or locked database
    answers an error (503) instead of holding a request. Added to the URL's own `options`."""
    ms = settings.db_statement_timeout_ms
    if not ms:
        return {}
    given = url.query.get("options") or ""
    given = " ".join(given) if isinstance(given, tuple) else given
    return {"options": f"{given} -c statement_timeout={ms} -c lock_timeout={ms}".strip()}


def open_database(settings: Settings) -> Database:
    url = make_url(settings.database_url)
    if url.get_backend_name() == "sqlite":
        read_engine = _sqlite_engine(settings, immediate=False)
        write_engine = _sqlite_engine(settings, immediate=True)
    else:
        pool = {
            "pool_size": settings.db_pool_size,
            "max_overflow": settings.db_max_overflow,
            # A connection the database dropped (restart, failover) is noticed at checkout, not by a request.
            "pool_pre_ping": True,
            "connect_args": {"connect_timeout": settings.db_connect_timeout_seconds, **_timeouts(settings, url)},
        }
        # Reads see one snapshot (a library's version and its assets agree);
        # writes stay READ COMMITTED behind their row lock.
        read_engine = create_engine(settings.database_url, isolation_level="REPEATABLE READ", **pool)
        write_engine = create_engine(settings.database_url, **pool)
    return Database(
        url=settings.database_url,
        read_engine=read_engine,
        write_engine=write_engine,
        reader=sessionmaker(read_engine, expire_on_commit=False),
        writer=sessionmaker(write_engine, expire_on_commit=False),
    )


def _use_wal(cursor: sqlite3.Cursor, patience: float) -> None:
    """Put the database in WAL mode (kept in the file: only a new database needs it). Switching needs
    the file to itself, and SQLite answers "database is locked" at once, without waiting, while other
    connections open a new file at the same moment (workers starting together), so it is retried for
    up to `patience` seconds."""
    deadline = time.monotonic() + patience
    while True:
        try:
            cursor.execute("PRAGMA journal_mode=WAL")  # an in-memory database stays "memory": no error
            return
        except sqlite3.OperationalError as exc:
            if "locked" not in str(exc) or time.monotonic() > deadline:
                raise
            time.sleep(0.01)


def _sqlite_engine(settings: Settings, *, immediate: bool) -> Engine:
    engine = create_engine(
        settings.database_url,
        connect_args={"timeout": settings.sqlite_busy_timeout_ms / 1000, "check_same_thread": False},
        pool_size=settings.db_pool_size,
        max_overflow=settings.db_max_overflow,
    )

    @event.listens_for(engine, "connect")
    def _on_connect(dbapi_connection: sqlite3.Connection, _record: object) -> None:
        # Let SQLAlchemy, not pysqlite, decide when transactions begin.
        dbapi_connection.isolation_level = None
        cursor = dbapi_connection.cursor()
        cursor.execute(f"PRAGMA busy_timeout={settings.sqlite_busy_timeout_ms}")
        _use_wal(cursor, settings.sqlite_busy_timeout_ms / 1000)
        cursor.execute("PRAGMA foreign_keys=ON")
        cursor.execute("PRAGMA synchronous=NORMAL")
        cursor.close()

    @event.listens_for(engine, "begin")
    def _on_begin(conn: Connection) -> None:
        conn.exec_driver_sql("BEGIN IMMEDIATE" if immediate else "BEGIN")

    return engine

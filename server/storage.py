"""Queries on the tables: what the service layer reads and locks."""

from __future__ import annotations

import base64
import binascii
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
from sqlalchemy import Engine, Select, delete, func, select
from sqlalchemy.exc import DBAPIError
from sqlalchemy.orm import InstrumentedAttribute, Session

from assetbridge.core import Library

from .errors import BadRequest, NotFound
from .models import AssetRow, IdempotencyRow, LibraryRow

T = TypeVar("T")  # a page's row type


def get_library(session: Session, name: str, *, lock: bool = False) -> LibraryRow:
    """The library row; with lock=True a row lock (PostgreSQL) held until the transaction ends."""
    query = select(LibraryRow).where(LibraryRow.name == name)
    if lock:
        query = query.with_for_update()
    row = session.scalars(query).first()
    if row is None:
        raise NotFound(f"library {name!r} not found")
    return row


def library_version(engine: Engine, name: str) -> tuple[int, int] | None:
    """(id, version) of a library by name, or None: the bridge path's only query.

    A plain DBAPI cursor: through SQLAlchemy's statement layer the same lookup
    costs about ten times as much, and this runs on every bridge.
    """
    marker = "?" if engine.dialect.paramstyle == "qmark" else "%s"
    statement = f"select id, version from libraries where name = {marker}"
    driver_error = engine.dialect.loaded_dbapi.Error
    conn = None
    try:
        conn = engine.raw_connection()
        cursor = conn.cursor()
        cursor.execute(statement, (name,))
        found = cursor.fetchone()
        cursor.close()
    except driver_error as exc:
        # Below SQLAlchemy's statement layer nothing wraps driver errors: do what it would do
        # (a dead connection leaves the pool; the error becomes the one the 503 handler knows).
        lost = conn is None or engine.dialect.is_disconnect(exc, conn.dbapi_connection, None)
        if lost and conn is not None:
            conn.invalidate(exc)
        raise DBAPIError.instance(
            statement, (name,), exc, driver_error, dialect=engine.dialect, connection_invalidated=lost
        ) from exc
    finally:
        if conn is not None:
            conn.close()  # back to the pool, which rolls back on return
    return None if found is None else (int(found[0]), int(found[1]))


def library_size(session: Session, library_id: int) -> int:
    return session.scalar(select(func.count()).select_from(AssetRow).where(AssetRow.library_id == library_id)) or 0


def library_sizes(session: Session, library_ids: list[int]) -> dict[int, int]:
    if not library_ids:
        return {}
    rows = session.execute(
        select(AssetRow.library_id, func.count())
        .where(AssetRow.library_id.in_(library_ids))
        .group_by(AssetRow.library_id)
    )
    sizes = {lid: 0 for lid in library_ids}
    sizes.update({lid: n for lid, n in rows})
    return sizes


def asset_rows(session: Session, library_id: int) -> list[AssetRow]:
    return list(session.scalars(select(AssetRow).where(AssetRow.library_id == library_id).order_by(AssetRow.seq)))


def asset_stats(session: Session, library_id: int) -> list[tuple[str, bytes]]:
    """(id, stats bytes) in insertion order, without loading prompts."""
    query = select(AssetRow.id, AssetRow.stats).where(AssetRow.library_id == library_id).order_by(AssetRow.seq)
    return [(aid, stats) for aid, stats in session.execute(query)]


@dataclass(frozen=True)
class Summary:
    """A library without its prompts: what the console's map and neighbours need."""

    version: int
    ids: list[str]
    stats: np.ndarray  # (K, 2C) float32
    counts: list[int]
    uncertainty: list[float]
    agent_ids: list[str | None]
    source_stats: np.ndarray | None  # (M, 2C)
    source_actions: np.ndarray | None = None  # (A,)

    @property
    def size(self) -> int:
        return len(self.ids)


def summary(session: Session, row: LibraryRow) -> Summary:
    query = (
        select(AssetRow.id, AssetRow.stats, AssetRow.count.label("uses"), AssetRow.uncertainty, AssetRow.agent_id)
        .where(AssetRow.library_id == row.id)
        .order_by(AssetRow.seq)
    )
    found = session.execute(query).all()
    stats = np.frombuffer(b"".join(r.stats for r in found), dtype="<f4").reshape(len(found), 2 * row.dim)
    return Summary(
        version=row.version,
        ids=[r.id for r in found],
        stats=stats,
        counts=[r.uses for r in found],  # not r.count: a row is a tuple, whose count() is a method
        uncertainty=[r.uncertainty for r in found],
        agent_ids=[r.agent_id for r in found],
        source_stats=row.source_matrix(),
        source_actions=row.action_prior(),
    )


def idempotency_answers(session: Session, library_id: int, keys: list[str]) -> list[IdempotencyRow]:
    """The stored answers of a library for these Idempotency-Keys (those it has)."""
    found: list[IdempotencyRow] = []
    for start in range(0, len(keys), 500):
        chunk = keys[start : start + 500]
        query = select(IdempotencyRow).where(IdempotencyRow.library_id == library_id, IdempotencyRow.key.in_(chunk))
        found.extend(session.scalars(query))
    return found


def taken_asset_ids(session: Session, ids: list[str]) -> set[str]:
    """Which of these ids some asset (of any library) already has."""
    taken: set[str] = set()
    for start in range(0, len(ids), 500):
        chunk = ids[start : start + 500]
        taken.update(session.scalars(select(AssetRow.id).where(AssetRow.id.in_(chunk))))
    return taken


def get_asset(session: Session, library: LibraryRow, asset_id: str) -> AssetRow:
    row = session.get(AssetRow, asset_id)
    if row is None or row.library_id != library.id:
        raise NotFound(f"asset {asset_id!r} not found in library {library.name!r}")
    return row


def load_library(session: Session, row: LibraryRow) -> Library:
    """The in-memory core Library of a stored one (same version)."""
    return Library(
        spec=row.spec(),
        assets=[a.to_core() for a in asset_rows(session, row.id)],
        source_stats=row.source_matrix(),
        source_actions=row.action_prior(),
        version=row.version,
        submissions=row.submissions,
    )


def delete_assets(session: Session, ids: list[str]) -> None:
    if ids:
        session.execute(delete(AssetRow).where(AssetRow.id.in_(ids)))


# ---- pages and cursors -----------------------------------------------------------
# Keyset pagination; a cursor is opaque to clients: base64url of the last key of the previous page.


def keyset_page(
    session: Session,
    query: Select[T],
    key: InstrumentedAttribute[Any],
    after: str | int | None,
    limit: int,
    descending: bool = False,
) -> tuple[list[T], str | None]:
    """At most limit rows of query after the key value `after` (None: from the start), in key
    order (descending: newest first), and the cursor of the next page (None on the last one)."""
    query = query.order_by(key.desc() if descending else key).limit(limit + 1)
    if after is not None:
        query = query.where(key < after if descending else key > after)
    rows = list(session.scalars(query))
    if len(rows) <= limit:
        return rows, None
    rows = rows[:limit]
    return rows, encode_cursor(getattr(rows[-1], key.key))


def encode_cursor(value: str | int) -> str:
    return base64.urlsafe_b64encode(str(value).encode()).decode().rstrip("=")


def decode_cursor(cursor: str | None, kind: type[str] | type[int] = str) -> str | int | None:
    if cursor is None:
        return None
    try:
        raw = base64.b64decode(cursor + "=" * (-len(cursor) % 4), altchars=b"-_", validate=True).decode()
        return kind(raw)
    except (binascii.Error, UnicodeDecodeError, ValueError):
        raise BadRequest("cursor is not one this server handed out") from None

"""Storage tables (SQLAlchemy 2 typed ORM).

Tensors are raw little-endian float32 bytes with explicit dtype and shape
columns, never JSON text. A library's size is not stored: it is the number of
its asset rows.
"""

from __future__ import annotations

from datetime import UTC, datetime
from typing import Any

import numpy as np
from sqlalchemy import (
    JSON,
    BigInteger,
    Boolean,
    DateTime,
    Float,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    UniqueConstraint,
)
from sqlalchemy.engine import Dialect
from sqlalchemy.orm import DeclarativeBase, Mapped, mapped_column
from sqlalchemy.types import TypeDecorator

from assetbridge.core import Asset, LibrarySpec

# ids of tables that gain a row per submission: 64-bit on PostgreSQL (migration 0005); on SQLite an
# INTEGER PRIMARY KEY is already 64-bit, and only that exact type is its auto-incrementing rowid
WIDE_ID = BigInteger().with_variant(Integer(), "sqlite")


def utcnow() -> datetime:
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator[datetime]):
    """Timezone-aware UTC on every backend (SQLite hands back naive values)."""

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_result_value(self, value: datetime | None, dialect: Dialect) -> datetime | None:
        if value is not None and value.tzinfo is None:
            return value.replace(tzinfo=UTC)
        return value


class Base(DeclarativeBase):
    type_annotation_map = {datetime: UTCDateTime}


class LibraryRow(Base):
    __tablename__ = "libraries"

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    name: Mapped[str] = mapped_column(String(64), unique=True)
    feature_space: Mapped[str] = mapped_column(String(256))
    dim: Mapped[int] = mapped_column(Integer)
    prompt_len: Mapped[int] = mapped_column(Integer)
    k_max: Mapped[int] = mapped_column(Integer)
    lam: Mapped[float] = mapped_column(Float)
    tau: Mapped[float] = mapped_column(Float)
    merge_rule: Mapped[str] = mapped_column(String(32))
    version: Mapped[int] = mapped_column(BigInteger, default=1)
    submissions: Mapped[int] = mapped_column(BigInteger, default=0)
    next_seq: Mapped[int] = mapped_column(BigInteger, default=1)
    source_stats: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)
    source_layers: Mapped[int | None] = mapped_column(Integer, nullable=True)
    source_actions: Mapped[bytes | None] = mapped_column(LargeBinary, nullable=True)  # (A,) "<f8", migration 0007
    admission: Mapped[dict[str, Any] | None] = mapped_column(JSON, nullable=True)  # schemas.Admission, null: all off
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)

    def spec(self) -> LibrarySpec:
        return LibrarySpec.from_mapping(self)

    def source_matrix(self) -> np.ndarray | None:
        """(M, 2C) float32 or None."""
        if self.source_stats is None or self.source_layers is None:
            return None
        return np.frombuffer(self.source_stats, dtype="<f4").reshape(self.source_layers, 2 * self.dim).copy()

    def action_prior(self) -> np.ndarray | None:
        """(A,) float64, the source's action prior, or None."""
        if self.source_actions is None:
            return None
        return np.frombuffer(self.source_actions, dtype="<f8").copy()

    def touch(self) -> int:
        """Every change bumps the version; returns the new one. (Its commit tells this process's
        bridge cache: service/bridges.py watches every flushed LibraryRow.)"""
        self.version += 1
        self.updated_at = utcnow()
        return self.version


class AssetRow(Base):
    __tablename__ = "assets"
    __table_args__ = (UniqueConstraint("library_id", "seq"), Index("ix_assets_library_seq", "library_id", "seq"))

    id: Mapped[str] = mapped_column(String(64), primary_key=True)
    library_id: Mapped[int] = mapped_column(ForeignKey("libraries.id", ondelete="CASCADE"))
    seq: Mapped[int] = mapped_column(BigInteger)  # insertion order within the library; the list cursor
    dtype: Mapped[str] = mapped_column(String(16), default="float32")
    prompt_rows: Mapped[int] = mapped_column(Integer)
    prompt_cols: Mapped[int] = mapped_column(Integer)
    prompt: Mapped[bytes] = mapped_column(LargeBinary)  # (L, C) float32
    stats: Mapped[bytes] = mapped_column(LargeBinary)  # (2C,) float32 = [mean; std]
    uncertainty: Mapped[float] = mapped_column(Float)
    count: Mapped[int] = mapped_column(BigInteger, default=1)
    agent_id: Mapped[str | None] = mapped_column(String(128), nullable=True)
    contributor: Mapped[str | None] = mapped_column(String(64), nullable=True)  # the key that added it
    mixed: Mapped[bool] = mapped_column(Boolean, default=False)  # something else was merged into it since
    created_at: Mapped[datetime] = mapped_column(default=utcnow)
    updated_at: Mapped[datetime] = mapped_column(default=utcnow)

    def prompt_array(self) -> np.ndarray:
        return np.frombuffer(self.prompt, dtype="<f4").reshape(self.prompt_rows, self.prompt_cols).copy()

    def stats_array(self) -> np.ndarray:
        return np.frombuffer(self.stats, dtype="<f4").copy()

    def to_core(self) -> Asset:
        return Asset(
            id=self.id,
            prompt=self.prompt_array(),
            stats=self.stats_array(),
            uncertainty=self.uncertainty,
            count=self.count,
            agent_id=self.agent_id,
        )

    def set_tensors(self, prompt: np.ndarray, stats: np.ndarray) -> None:
        prompt = np.ascontiguousarray(prompt, dtype="<f4")
        self.prompt_rows, self.prompt_cols = prompt.shape
        self.prompt = prompt.tobytes()
        self.stats = np.ascontiguousarray(stats, dtype="<f4").tobytes()
        self.dtype = "float32"


class IdempotencyRow(Base):
    """The first answer to a submission with an Idempotency-Key, replayed for retries."""

    __tablename__ = "idempotency_keys"
    __table_args__ = (UniqueConstraint("library_id", "key"),)

    id: Mapped[int] = mapped_column(WIDE_ID, primary_key=True, autoincrement=True)
    library_id: Mapped[int] = mapped_column(ForeignKey("libraries.id", ondelete="CASCADE"))
    key: Mapped[str] = mapped_column(String(256))
    request_hash: Mapped[str] = mapped_column(String(64))
    response: Mapped[dict[str, Any]] = mapped_column(JSON)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ApiKeyRow(Base):
    __tablename__ = "api_keys"

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    key_hash: Mapped[str] = mapped_column(String(64), unique=True)
    role: Mapped[str] = mapped_column(String(16))
    libraries: Mapped[list[str] | None] = mapped_column(JSON, nullable=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class EventRow(Base):
    """The audit trail. Keeps the library's name, not a foreign key: deletions stay on record."""

    __tablename__ = "events"
    __table_args__ = (
        Index("ix_events_library_id", "library", "id"),
        Index("ix_events_library_actor_created", "library", "actor", "created_at"),  # rate limits, contributions
        Index("ix_events_library_asset", "library", "asset_id"),  # an asset's history (the console)
    )

    id: Mapped[int] = mapped_column(WIDE_ID, primary_key=True, autoincrement=True)
    library: Mapped[str] = mapped_column(String(64))
    kind: Mapped[str] = mapped_column(String(32))
    actor: Mapped[str] = mapped_column(String(64))
    detail: Mapped[dict[str, Any]] = mapped_column(JSON)
    asset_id: Mapped[str | None] = mapped_column(String(64), nullable=True)  # detail's asset_id, indexed
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class ImportRow(Base):
    """One library file imported into a library: what it was (checksum), where it came from, who and when."""

    __tablename__ = "imports"
    __table_args__ = (Index("ix_imports_library_checksum", "library_id", "checksum"),)

    id: Mapped[int] = mapped_column(Integer, primary_key=True, autoincrement=True)
    library_id: Mapped[int] = mapped_column(ForeignKey("libraries.id", ondelete="CASCADE"))
    checksum: Mapped[str] = mapped_column(String(64))  # sha256 of the file's bytes
    deployment: Mapped[str | None] = mapped_column(String(64), nullable=True)  # the exporting deployment's id
    exported_library: Mapped[str | None] = mapped_column(String(64), nullable=True)
    exported_version: Mapped[int | None] = mapped_column(BigInteger, nullable=True)
    actor: Mapped[str] = mapped_column(String(64))
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class DeploymentRow(Base):
    """This deployment's stable id (one row, made on first use), written into every export."""

    __tablename__ = "deployment"

    slot: Mapped[int] = mapped_column(Integer, primary_key=True)  # always 1: a second insert fails, so workers agree
    id: Mapped[str] = mapped_column(String(64), unique=True)
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class SchemaCompatibilityRow(Base):
    """For each schema revision this database went through, the oldest code revision that can serve it
    (server/schema_version.py: how servers of two versions share one database during an upgrade)."""

    __tablename__ = "schema_compatibility"

    revision: Mapped[str] = mapped_column(String(32), primary_key=True)
    serves_from: Mapped[str] = mapped_column(String(32))


class SnapshotRow(Base):
    """A point-in-time copy of one library: its assets and source statistics as a library file
    (bit-for-bit), its settings, and who contributed each asset."""

    __tablename__ = "snapshots"
    __table_args__ = (Index("ix_snapshots_library_created", "library_id", "created_at"),)

    id: Mapped[str] = mapped_column(String(32), primary_key=True)
    library_id: Mapped[int] = mapped_column(ForeignKey("libraries.id", ondelete="CASCADE"))
    version: Mapped[int] = mapped_column(BigInteger)  # the library's version when it was taken
    submissions: Mapped[int] = mapped_column(BigInteger)
    size: Mapped[int] = mapped_column(Integer)
    reason: Mapped[str] = mapped_column(String(32))  # manual, or before_merge / before_import / ...
    actor: Mapped[str] = mapped_column(String(64))
    settings: Mapped[dict[str, Any]] = mapped_column(JSON)  # k_max, lam, tau, merge_rule, admission
    contributors: Mapped[dict[str, Any]] = mapped_column(JSON)  # asset id -> [contributor key, mixed]
    data: Mapped[bytes] = mapped_column(LargeBinary)  # schemas.library_file encoding
    created_at: Mapped[datetime] = mapped_column(default=utcnow)


class BridgeCountRow(Base):
    """Bridges answered per library and minute, for the console's activity view. Each worker
    counts in memory and adds its counts here every few seconds (server/insight.py), so the
    hot path never writes; the library is kept by name, like the events."""

    __tablename__ = "bridge_counts"

    library: Mapped[str] = mapped_column(String(64), primary_key=True)
    minute: Mapped[datetime] = mapped_column(primary_key=True)
    bridges: Mapped[int] = mapped_column(BigInteger)

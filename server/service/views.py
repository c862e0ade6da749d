"""Answers built from rows: what each operation hands back, in one place."""

from __future__ import annotations

from datetime import datetime

from assetbridge.core import split_stats
from assetbridge.schemas import Admission, AssetOut, Encoding, KeyOut, LibraryOut, Matrix, SnapshotOut, Vector

from ..models import ApiKeyRow, AssetRow, LibraryRow, SnapshotRow


def library_out(row: LibraryRow, size: int) -> LibraryOut:
    return LibraryOut(
        name=row.name,
        **row.spec().as_dict(),
        admission=Admission.model_validate(row.admission or {}),
        size=size,
        version=row.version,
        submissions=row.submissions,
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


def asset_out(row: AssetRow, tensors: bool = False, encoding: Encoding = "b64") -> AssetOut:
    out = asset_meta(row.id, row.count, row.uncertainty, row.agent_id, row.created_at, row.updated_at)
    if tensors:
        mean, std = split_stats(row.stats_array())
        out.prompt = Matrix(row.prompt_array(), encoding)
        out.mean = Vector(mean, encoding)
        out.std = Vector(std, encoding)
    return out


def asset_meta(
    asset_id: str, count: int, uncertainty: float, agent_id: str | None, created_at: datetime, updated_at: datetime
) -> AssetOut:
    """An asset's metadata (no tensors), from its values rather than its row."""
    return AssetOut(
        id=asset_id,
        count=count,
        uncertainty=uncertainty,
        agent_id=agent_id,
        created_at=created_at,
        updated_at=updated_at,
    )


def snapshot_out(snap: SnapshotRow, library: str) -> SnapshotOut:
    return SnapshotOut(
        id=snap.id,
        library=library,
        version=snap.version,
        size=snap.size,
        submissions=snap.submissions,
        reason=snap.reason,
        actor=snap.actor,
        created_at=snap.created_at,
    )


def key_out(row: ApiKeyRow) -> KeyOut:
    return KeyOut(id=row.id, role=row.role, libraries=row.libraries, created_at=row.created_at)

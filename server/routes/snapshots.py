"""/v1/libraries/{name}/snapshots: point-in-time copies of a library, kept in the database.

Admins take them by hand; the server takes one before every merge, import, k_max cut and
restore (kept under ASSETBRIDGE_SNAPSHOT_RETENTION). A restore replaces the library's assets,
source statistics and settings atomically and moves its version forward.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response, status

from assetbridge.schemas import ID_PATTERN, LibraryName, LibraryOut, SnapshotOut

from ..deps import CurrentKey, ServiceDep
from ..errors import ERRORS

router = APIRouter(prefix="/v1/libraries/{name}/snapshots", tags=["snapshots"], responses=ERRORS)
SnapshotId = Annotated[str, Path(pattern=ID_PATTERN, min_length=1, max_length=64)]


@router.post("", status_code=status.HTTP_201_CREATED, response_model=SnapshotOut)
def create_snapshot(name: LibraryName, service: ServiceDep, key: CurrentKey) -> SnapshotOut:
    key.authorize("admin", name)
    return service.create_snapshot(name, key)


@router.get("", response_model=list[SnapshotOut])
def list_snapshots(name: LibraryName, service: ServiceDep, key: CurrentKey) -> list[SnapshotOut]:
    """Newest first."""
    key.authorize("admin", name)
    return service.list_snapshots(name)


@router.get("/{snapshot_id}", response_model=SnapshotOut)
def get_snapshot(name: LibraryName, snapshot_id: SnapshotId, service: ServiceDep, key: CurrentKey) -> SnapshotOut:
    key.authorize("admin", name)
    return service.get_snapshot(name, snapshot_id)


@router.post("/{snapshot_id}/restore", response_model=LibraryOut)
def restore_snapshot(name: LibraryName, snapshot_id: SnapshotId, service: ServiceDep, key: CurrentKey) -> LibraryOut:
    """Put the library back as it was: assets bit for bit, source statistics, settings."""
    key.authorize("admin", name)
    return service.restore_snapshot(name, snapshot_id, key)


@router.delete("/{snapshot_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_snapshot(name: LibraryName, snapshot_id: SnapshotId, service: ServiceDep, key: CurrentKey) -> Response:
    key.authorize("admin", name)
    service.delete_snapshot(name, snapshot_id, key)
    return Response(status_code=status.HTTP_204_NO_CONTENT)

"""/v1/libraries: create, list, read, change, delete; source statistics."""

from __future__ import annotations

from typing import Any

from fastapi import APIRouter, Response, status

from assetbridge.schemas import LibraryCreate, LibraryName, LibraryOut, LibraryPage, LibraryUpdate, SourceStats

from ..deps import AdminKey, CurrentKey, Cursor, EncodingQuery, Limit, ServiceDep
from ..errors import ERRORS

router = APIRouter(prefix="/v1/libraries", tags=["libraries"], responses=ERRORS)


@router.post("", status_code=status.HTTP_201_CREATED, response_model=LibraryOut)
def create_library(body: LibraryCreate, service: ServiceDep, key: AdminKey) -> LibraryOut:
    key.authorize("admin", body=body)  # a scoped admin creates libraries only inside its scope
    return service.create_library(body, key)


@router.get("", response_model=LibraryPage)
def list_libraries(service: ServiceDep, key: CurrentKey, cursor: Cursor = None, limit: Limit = 100) -> LibraryPage:
    key.authorize("read")
    return service.list_libraries(key, cursor, limit)


@router.get("/{name}", response_model=LibraryOut)
def get_library(name: LibraryName, service: ServiceDep, key: CurrentKey) -> LibraryOut:
    key.authorize("read", name)
    return service.get_library(name)


@router.patch("/{name}", response_model=LibraryOut)
def update_library(name: LibraryName, body: LibraryUpdate, service: ServiceDep, key: AdminKey) -> LibraryOut:
    key.authorize("admin", name, body)
    return service.update_library(name, body, key)


@router.delete("/{name}", status_code=status.HTTP_204_NO_CONTENT)
def delete_library(name: LibraryName, service: ServiceDep, key: CurrentKey) -> Response:
    key.authorize("admin", name)
    service.delete_library(name, key)
    return Response(status_code=status.HTTP_204_NO_CONTENT)


@router.put("/{name}/source-stats")
def put_source_stats(name: LibraryName, body: SourceStats, service: ServiceDep, key: AdminKey) -> dict[str, Any]:
    key.authorize("admin", name, body)
    return service.put_source_stats(name, body, key)


@router.get("/{name}/source-stats")
def get_source_stats(
    name: LibraryName, service: ServiceDep, key: CurrentKey, encoding: EncodingQuery = "b64"
) -> dict[str, Any]:
    key.authorize("read", name)
    return service.get_source_stats(name, encoding)

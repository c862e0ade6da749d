"""Moving knowledge between libraries and deployments: export, import, merge; the audit trail."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Query, Request, Response
from fastapi.responses import JSONResponse
from starlette.concurrency import run_in_threadpool

from assetbridge.schemas import (
    ID_PATTERN,
    Contributions,
    ContributionsRemoved,
    EventKind,
    EventPage,
    LibraryName,
    MergeRequest,
    MergeResult,
)

from ..deps import AdminKey, CurrentKey, Cursor, IdempotencyKey, Limit, ServiceDep, SettingsDep
from ..errors import ERRORS, PayloadTooLarge
from ..service import EventFilter

MAX_EVENT_ID = 2**63 - 1  # events.id is a 64-bit integer (migration 0005): a larger id is a 422, not a failed query

router = APIRouter(prefix="/v1/libraries/{name}", tags=["sharing"], responses=ERRORS)

Force = Annotated[
    bool, Query(description="import a file this library has already imported (same sha256); its assets count twice")
]


KeyIdQuery = Annotated[str, Query(pattern=ID_PATTERN, min_length=1, max_length=64, description="the key's id")]


def _answer(response: dict[str, Any], replayed: bool) -> JSONResponse:
    return JSONResponse(response, headers={"Idempotent-Replay": "true"} if replayed else None)


@router.get("/export", response_class=Response, responses={200: {"content": {"application/octet-stream": {}}}})
def export_library(name: LibraryName, service: ServiceDep, key: CurrentKey) -> Response:
    key.authorize("admin", name)
    data = service.export(name)
    headers = {"Content-Disposition": f'attachment; filename="{name}.safetensors"'}
    return Response(data, media_type="application/octet-stream", headers=headers)


@router.post(
    "/import",
    response_model=MergeResult,
    openapi_extra={
        "requestBody": {
            "required": True,
            "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        }
    },
)
async def import_library(
    name: LibraryName,
    request: Request,
    service: ServiceDep,
    settings: SettingsDep,
    key: CurrentKey,
    idempotency_key: IdempotencyKey = None,
    force: Force = False,
) -> JSONResponse:
    """Absorb an exported library file under this library's budget, exactly once: a file already
    imported here (same sha256) is refused with 409 unless force=true; a retry with the same
    Idempotency-Key returns the first answer."""
    key.authorize("admin", name)
    chunks, total = [], 0
    async for chunk in request.stream():
        total += len(chunk)
        if total > settings.max_import_bytes:
            raise PayloadTooLarge(f"library file exceeds {settings.max_import_bytes} bytes")
        chunks.append(chunk)
    upload = await run_in_threadpool(service.read_upload, b"".join(chunks))
    key.authorize("admin", name, copies_from=upload.copies_from)  # an export of another library copies it
    return _answer(*await run_in_threadpool(service.import_file, name, upload, key, idempotency_key, force))


@router.post("/merge", response_model=MergeResult)
def merge_libraries(
    name: LibraryName, body: MergeRequest, service: ServiceDep, key: AdminKey, idempotency_key: IdempotencyKey = None
) -> JSONResponse:
    """Absorb the sources' assets; a retry with the same Idempotency-Key returns the first answer."""
    key.authorize("admin", name, body)  # merging copies the sources' assets: the key must hold them too
    return _answer(*service.merge(name, body.sources, key, idempotency_key))


@router.get("/events", response_model=EventPage)
def list_events(
    name: LibraryName,
    service: ServiceDep,
    key: CurrentKey,
    cursor: Cursor = None,
    limit: Limit = 100,
    kind: Annotated[list[EventKind] | None, Query(description="only these kinds (repeat the parameter)")] = None,
    actor: Annotated[str | None, Query(pattern=ID_PATTERN, max_length=64, description="only this key id")] = None,
    since: Annotated[datetime | None, Query(description="only events at or after this time (ISO 8601)")] = None,
    after: Annotated[
        int | None,
        Query(ge=0, le=MAX_EVENT_ID, description="only events after this event id (to follow the trail)"),
    ] = None,
    order: Annotated[
        Literal["oldest", "newest"], Query(description="oldest first (default) or newest first")
    ] = "oldest",
) -> EventPage:
    """The audit trail, oldest or newest first, filtered by kind, actor and time."""
    key.authorize("admin", name)
    where = EventFilter(kinds=kind, actor=actor, since=since, after=after, newest_first=order == "newest")
    return service.events(name, cursor, limit, where)


@router.get("/contributions", response_model=Contributions)
def get_contributions(name: LibraryName, key_id: KeyIdQuery, service: ServiceDep, key: CurrentKey) -> Contributions:
    """Everything one key contributed to this library: its own assets, the assets it mixed into,
    the merges and imports it ran, its refused submissions."""
    key.authorize("admin", name)
    return service.contributions(name, key_id)


@router.delete("/contributions", response_model=ContributionsRemoved)
def remove_contributions(
    name: LibraryName, key_id: KeyIdQuery, service: ServiceDep, key: CurrentKey
) -> ContributionsRemoved:
    """Delete the assets this key added that hold nothing else. Assets it merged with others'
    stay (their mix cannot be undone exactly); they are listed under `mixed` for review."""
    key.authorize("admin", name)
    left, removed = service.remove_contributions(name, key_id, key)
    return ContributionsRemoved(**left.model_dump(), removed=removed)

"""FastAPI dependencies as Annotated aliases: the service and the calling key."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Query, Request
from starlette.concurrency import run_in_threadpool

from assetbridge.schemas import Encoding

from .auth import Action, Principal
from .metrics import Metrics
from .service import LibraryService
from .settings import Settings

# Dependencies are coroutines on purpose: FastAPI runs plain functions in its
# thread pool, and each hop costs a GIL hand-off (up to the 5 ms switch interval).


async def get_service(request: Request) -> LibraryService:
    return request.app.state.service


async def get_settings(request: Request) -> Settings:
    return request.app.state.settings


async def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


async def current_key(
    request: Request,
    # Out of each operation's parameters: the document declares one bearer scheme instead (app._openapi).
    authorization: Annotated[str | None, Header(include_in_schema=False)] = None,
) -> Principal:
    authenticator = request.app.state.authenticator
    principal = authenticator.cached(authorization)
    if principal is None:  # a database lookup: off the event loop
        principal = await run_in_threadpool(authenticator.authenticate, authorization)
    return principal


ServiceDep = Annotated[LibraryService, Depends(get_service)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
CurrentKey = Annotated[Principal, Depends(current_key)]


def _may(action: Action) -> object:
    async def check(request: Request, key: CurrentKey) -> Principal:
        key.require(action, request.path_params.get("name"))
        return key

    return Depends(check)


# The key of a request with a body, already allowed `action` on the path's library (or at all, where the
# path names none): a key that may not make the request is answered 403 before its body is validated,
# so a refusal says nothing about a body it could not send anyway. The route still authorises every
# library the body names (Principal.authorize).
AdminKey = Annotated[Principal, _may("admin")]
SubmitKey = Annotated[Principal, _may("submit")]
BridgeKey = Annotated[Principal, _may("bridge")]
Cursor = Annotated[str | None, Query(max_length=512, description="next_cursor of the previous page")]
Limit = Annotated[int, Query(ge=1, le=500, description="page size")]
EncodingQuery = Annotated[Encoding, Query(description="tensor encoding of the answer")]
IdempotencyKey = Annotated[
    str | None,
    Header(
        alias="Idempotency-Key",
        min_length=1,
        max_length=256,
        description="replays with the same key and body return the first answer and apply nothing again; the same "
        "key with another body is a 422 (make one key per request)",
    ),
]

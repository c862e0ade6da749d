"""/v1/libraries/{name}/bridge: the prompt that best mixes the library for the posted statistics.

The hot path of the service, so it reads the raw body and lets pydantic-core
parse and validate it in one pass (FastAPI would decode the JSON in Python and
validate afterwards), and answers with pydantic's own JSON encoding.
"""

from __future__ import annotations

import asyncio
from typing import TYPE_CHECKING, Any, TypeVar

from fastapi import APIRouter, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from assetbridge.schemas import BridgeBatchRequest, BridgeBatchResponse, BridgeRequest, BridgeResponse, LibraryName

from ..asgi import route_path
from ..auth import Principal
from ..deps import CurrentKey, MetricsDep, ServiceDep
from ..errors import ERRORS
from . import library_path

if TYPE_CHECKING:
    from assetbridge.core import Library

    from ..metrics import Metrics
    from ..service import LibraryService

Body = TypeVar("Body", bound=BaseModel)
INLINE_SOLVE_MAX_K = 128  # libraries up to this size are solved on the event loop (core.hull.FULL_SOLVE_MAX_K)

router = APIRouter(prefix="/v1/libraries/{name}", tags=["bridge"], responses=ERRORS)


# The routes read their bodies themselves, so FastAPI does not see these models: the app adds
# them to the document's components (app._openapi) and the routes point to them by name.
BODY_MODELS: tuple[type[BaseModel], ...] = (BridgeRequest, BridgeBatchRequest)


def _body_schema(model: type[BaseModel]) -> dict[str, Any]:
    schema = {"$ref": f"#/components/schemas/{model.__name__}"}
    return {"required": True, "content": {"application/json": {"schema": schema}}}


_BODY_SCHEMA = _body_schema(BridgeRequest)


def parse_body(raw: bytes, model: type[Body] = BridgeRequest) -> Body:  # type: ignore[assignment]
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise RequestValidationError(
            [{"loc": ("body", *e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors(include_input=False)]
        ) from None


class VersionChecks:
    """One version check per library at a time on this worker (service.cached_library, in a thread),
    shared by every request that needs it: when a library's freshness window ran out under load, each
    bridge in flight used to make its own query and its own thread hand-off, and those few bridges
    were the route's slowest hundredth. `ahead` starts a check before the window runs out, so that
    under steady load no bridge waits for one at all; the answers are as fresh as before (each comes
    from a version confirmed within BRIDGE_FRESHNESS_SECONDS)."""

    def __init__(self) -> None:
        self._running: dict[str, asyncio.Future[Library]] = {}

    async def library(self, service: LibraryService, name: str) -> Library:
        running = self._running.get(name)
        if running is None:
            running = asyncio.ensure_future(run_in_threadpool(service.cached_library, name))
            self._running[name] = running
            running.add_done_callback(lambda _: self._forget(name))
        return await asyncio.shield(running)  # a request that goes away does not cancel the others' check

    def _forget(self, name: str) -> None:
        self._running.pop(name, None)

    def ahead(self, service: LibraryService, name: str) -> None:
        if name in self._running or not service.due_for_check(name):
            return
        task = asyncio.ensure_future(self.library(service, name))
        task.add_done_callback(_consumed)


def _consumed(task: asyncio.Future[Library]) -> None:
    """A check made ahead of time has no caller: a failure (library deleted, database down) is left
    to the next bridge that needs the check, which reports it."""
    if not task.cancelled():
        task.exception()


async def _library(service: LibraryService, checks: VersionChecks, name: str) -> Library:
    """The library to bridge on: from the cache within the freshness window, else after its one
    query, which runs off the event loop (a hung database must not stall the worker)."""
    library = service.fresh_library(name)
    if library is None:
        library = await checks.library(service, name)
    return library


@router.post("/bridge", response_model=BridgeResponse, openapi_extra={"requestBody": _BODY_SCHEMA})
async def bridge(
    name: LibraryName, request: Request, service: ServiceDep, metrics: MetricsDep, key: CurrentKey
) -> Response:
    answer = await answer_bridge(service, metrics, request.app.state.version_checks, name, key, await request.body())
    assert answer is not None  # read from the database when not cached
    return answer


async def answer_bridge(
    service: LibraryService,
    metrics: Metrics,
    checks: VersionChecks,
    name: str,
    key: Principal,
    raw: bytes,
    cached_only: bool = False,
) -> Response | None:
    """One bridge request, authorised, parsed, solved and counted (the route above and
    BridgeFastPath). cached_only: answer only from the worker's cache within its freshness
    window (None otherwise), so the answer needs no database."""
    key.authorize("bridge", name)
    body: BridgeRequest = parse_body(raw)
    library = service.fresh_library(name) if cached_only else await _library(service, checks, name)
    if library is None:
        return None
    checks.ahead(service, name)
    if library.size <= INLINE_SOLVE_MAX_K:  # well under a millisecond: cheaper here than a thread hand-off
        answer = service.answer(library, body)
    else:  # a large library's solve would hold up every other request of this worker
        answer = await run_in_threadpool(service.answer, library, body)
    metrics.bridges.labels(library=name, method=body.method, empty=str(answer.empty).lower()).inc()
    service.bridge_counts.count(name)
    return Response(answer.model_dump_json(), media_type="application/json")


BRIDGE_PATH = library_path("bridge")


class BridgeFastPath:
    """POST /v1/libraries/{name}/bridge without FastAPI's routing and dependency resolution.

    The service's hot path: FastAPI resolves four dependencies and walks the route table for
    every request, which cost about a third of a cached bridge's time (BENCHMARKS.md). This
    layer answers a bridge whose key is in the authenticator's cache and whose library is in
    the worker's cache within its freshness window with the route's own function
    (answer_bridge). Anything else (a key or a library version to look up, any error) goes on
    to the FastAPI route with the body it has read, so every refusal is the route's own: one
    implementation of the checks and of the error format, and the route stays the operation
    the OpenAPI document describes. What it answers needs no database, so it sits outside the
    request deadline (server/app.py DeadlineMiddleware, which guards requests that wait on one).
    """

    def __init__(self, app: ASGIApp) -> None:
        self.app = app
        # the FastAPI route, for scope["route"] (the metrics label requests by its path template)
        self.route = next(r for r in router.routes if getattr(r, "path", "") == "/v1/libraries/{name}/bridge")

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        matched = (
            BRIDGE_PATH.match(route_path(scope)) if scope["type"] == "http" and scope["method"] == "POST" else None
        )
        if matched is None:
            return await self.app(scope, receive, send)
        chunks: list[bytes] = []
        more = True
        while more:
            message = await receive()
            if message["type"] != "http.request":  # the client went away
                return None
            chunks.append(message.get("body", b""))
            more = message.get("more_body", False)
        raw = b"".join(chunks)
        state = scope["app"].state
        authorization = next((v.decode("latin-1") for k, v in scope["headers"] if k == b"authorization"), None)
        key = state.authenticator.cached(authorization)
        response = None
        if key is not None:
            try:
                response = await answer_bridge(
                    state.service, state.metrics, state.version_checks, matched.group(1), key, raw, True
                )
            except Exception:  # noqa: BLE001 - the route answers it again, with its own error
                response = None
        if response is None:
            state.metrics.bridge_fast_path.labels(outcome="handed_on").inc()
            return await self.app(scope, _replay(raw), send)
        state.metrics.bridge_fast_path.labels(outcome="answered").inc()
        scope["route"] = self.route
        return await response(scope, receive, send)


def _replay(raw: bytes) -> Receive:
    sent = False

    async def receive() -> Message:
        nonlocal sent
        if sent:
            return {"type": "http.disconnect"}
        sent = True
        return {"type": "http.request", "body": raw, "more_body": False}

    return receive


@router.post(
    "/bridges",
    response_model=BridgeBatchResponse,
    openapi_extra={"requestBody": _body_schema(BridgeBatchRequest)},
)
async def bridge_batch(
    name: LibraryName, request: Request, service: ServiceDep, metrics: MetricsDep, key: CurrentKey
) -> Response:
    """Up to 64 targets on one library version in one request (MAX_BATCH)."""
    key.authorize("bridge", name)
    body = parse_body(await request.body(), BridgeBatchRequest)
    library = await _library(service, request.app.state.version_checks, name)
    if library.size * len(body.targets) <= INLINE_SOLVE_MAX_K:
        answer = service.answer_batch(library, body)
    else:
        answer = await run_in_threadpool(service.answer_batch, library, body)
    for one in answer.answers:
        metrics.bridges.labels(library=name, method=body.method, empty=str(one.empty).lower()).inc()
    service.bridge_counts.count(name, len(answer.answers))
    return Response(answer.model_dump_json(), media_type="application/json")

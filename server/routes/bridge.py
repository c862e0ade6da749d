"""/v1/libraries/{name}/bridge: the prompt that best mixes the library for the posted statistics.

The hot path of the service, so it reads the raw body and lets pydantic-core
parse and validate it in one pass (FastAPI would decode the JSON in Python and
validate afterwards), and answers with pydantic's own JSON encoding.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any, TypeVar

from fastapi import APIRouter, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from assetbridge.schemas import BridgeBatchRequest, BridgeBatchResponse, BridgeRequest, BridgeResponse, LibraryName

from ..asgi import route_path
from ..auth import Principal
from ..deps import CurrentKey, MetricsDep, ServiceDep
from ..errors import ERRORS
from . import library_path

if TYPE_CHECKING:
    from ..metrics import Metrics
    from ..service import LibraryService

Body = TypeVar("Body", bound=BaseModel)

router = APIRouter(prefix="/v1/libraries/{name}", tags=["bridge"], responses=ERRORS)


# The routes read their bodies themselves, so FastAPI does not see these models: the app adds
# them to the document's components (app._openapi) and the routes point to them by name.
BODY_MODELS: tuple[type[BaseModel], ...] = (BridgeRequest, BridgeBatchRequest)


def _body_schema(model: type[BaseModel]) -> dict[str, Any]:
    schema = {"$ref": f"#/components/schemas/{model.__name__}"}
    return {"required": True, "content": {"application/json": {"schema": schema}}}


_BODY_SCHEMA = _body_schema(BridgeRequest)


def parse_body(raw: bytes, model: type[Body]) -> Body:
    try:
        return model.model_validate_json(raw)
    except ValidationError as exc:
        raise RequestValidationError(
            [{"loc": ("body", *e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors(include_input=False)]
        ) from None


@router.post("/bridge", response_model=BridgeResponse, openapi_extra={"requestBody": _BODY_SCHEMA})
async def bridge(
    name: LibraryName, request: Request, service: ServiceDep, metrics: MetricsDep, key: CurrentKey
) -> Response:
    answer = await answer_bridge(service, metrics, name, key, await request.body())
    assert answer is not None  # read from the database when not cached
    return answer


async def answer_bridge(
    service: LibraryService, metrics: Metrics, name: str, key: Principal, raw: bytes, cached_only: bool = False
) -> Response | None:
    """One bridge request, authorised, parsed, answered by the service and counted (the route above
    and BridgeFastPath). cached_only: answer only from the worker's cache within its freshness
    window (None otherwise), so the answer needs no database."""
    key.authorize("bridge", name)
    body = parse_body(raw, BridgeRequest)
    answer = await service.bridge_async(name, body, cached_only)
    if answer is None:
        return None
    metrics.bridges.labels(library=name, method=body.method, empty=str(answer.empty).lower()).inc()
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
                response = await answer_bridge(state.service, state.metrics, matched.group(1), key, raw, True)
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
    answer = await service.bridges_async(name, body)
    for one in answer.answers:
        metrics.bridges.labels(library=name, method=body.method, empty=str(one.empty).lower()).inc()
    return Response(answer.model_dump_json(), media_type="application/json")

"""/v1/libraries/{name}/bridge: the prompt that best mixes the library for the posted statistics.

The hot path of the service, so it reads the raw body and lets pydantic-core
parse and validate it in one pass (FastAPI would decode the JSON in Python and
validate afterwards), and answers with pydantic's own JSON encoding.
"""

from __future__ import annotations

from fastapi import APIRouter, Request, Response
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError
from starlette.concurrency import run_in_threadpool

from assetbridge.schemas import BridgeRequest, BridgeResponse, LibraryName

from ..deps import CurrentKey, MetricsDep, ServiceDep
from ..errors import ERRORS

INLINE_SOLVE_MAX_K = 128  # libraries up to this size are solved on the event loop (core.hull.FULL_SOLVE_MAX_K)

router = APIRouter(prefix="/v1/libraries/{name}", tags=["bridge"], responses=ERRORS)

_BODY_SCHEMA = {
    "required": True,
    "content": {
        "application/json": {"schema": BridgeRequest.model_json_schema(ref_template="#/components/schemas/{model}")}
    },
}


def parse_body(raw: bytes) -> BridgeRequest:
    try:
        return BridgeRequest.model_validate_json(raw)
    except ValidationError as exc:
        raise RequestValidationError(
            [{"loc": ("body", *e["loc"]), "msg": e["msg"], "type": e["type"]} for e in exc.errors(include_input=False)]
        ) from None


@router.post("/bridge", response_model=BridgeResponse, openapi_extra={"requestBody": _BODY_SCHEMA})
async def bridge(
    name: LibraryName, request: Request, service: ServiceDep, metrics: MetricsDep, key: CurrentKey
) -> Response:
    key.authorize("bridge", name)
    body = parse_body(await request.body())
    library = service.fresh_library(name)  # confirmed within the freshness window: no query
    if library is None:  # its one query runs off the event loop: a hung database must not stall the worker
        library = await run_in_threadpool(service.cached_library, name)
    if library.size <= INLINE_SOLVE_MAX_K:  # about a millisecond: cheaper here than a thread hand-off
        answer = service.answer(library, body)
    else:  # a large library's solve would hold up every other request of this worker
        answer = await run_in_threadpool(service.answer, library, body)
    metrics.bridges.labels(method=body.method, empty=str(answer.empty).lower()).inc()
    return Response(answer.model_dump_json(), media_type="application/json")

"""/v1/libraries/{name}/bridge: the prompt that best mixes the library for the posted statistics."""

from __future__ import annotations

from fastapi import APIRouter

from assetbridge.schemas import BridgeRequest, BridgeResponse, LibraryName

from ..deps import CurrentKey, MetricsDep, ServiceDep

router = APIRouter(prefix="/v1/libraries/{name}", tags=["bridge"])


@router.post("/bridge", response_model=BridgeResponse)
def bridge(name: LibraryName, body: BridgeRequest, service: ServiceDep, metrics: MetricsDep, key: CurrentKey) -> BridgeResponse:
    key.require("bridge", name)
    answer = service.bridge(name, body)
    metrics.bridges.labels(method=body.method, empty=str(answer.empty).lower()).inc()
    return answer

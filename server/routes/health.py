"""/healthz (the process is up), /readyz (and its database answers), /metrics (Prometheus text); no auth."""

from __future__ import annotations

from fastapi import APIRouter, Response

from assetbridge.schemas import __version__

from ..deps import MetricsDep, ServiceDep
from ..errors import documented

router = APIRouter(tags=["health"], responses=documented(503))


@router.get("/healthz")
async def healthz() -> dict[str, str]:
    """200 while the process is up, with the server's version (a rolling upgrade can watch it change)."""
    return {"status": "ok", "version": __version__}


@router.get("/readyz")
def readyz(service: ServiceDep) -> dict[str, str]:
    """200 once the database answers; 503 with Retry-After while it does not (for load balancers)."""
    service.ping()
    return {"status": "ready"}


@router.get("/metrics", response_class=Response)
def metrics(service: ServiceDep, metrics: MetricsDep) -> Response:
    return Response(metrics.render(service.library_sizes()), media_type=metrics.content_type)

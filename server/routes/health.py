"""/healthz (the process is up), /readyz (and its database answers), /metrics (Prometheus text); no auth."""

from __future__ import annotations

from fastapi import APIRouter, Response
from sqlalchemy import func, select, text

from ..deps import MetricsDep, ServiceDep
from ..errors import documented
from ..models import AssetRow, LibraryRow

router = APIRouter(tags=["health"], responses=documented(503))


@router.get("/healthz")
async def healthz() -> dict:
    return {"status": "ok"}


@router.get("/readyz")
def readyz(service: ServiceDep) -> dict:
    """200 once the database answers; 503 with Retry-After while it does not (for load balancers)."""
    with service.db.read() as session:
        session.execute(text("select 1"))
    return {"status": "ready"}


@router.get("/metrics", response_class=Response)
def metrics(service: ServiceDep, metrics: MetricsDep) -> Response:
    with service.db.read() as session:
        rows = session.execute(
            select(LibraryRow.name, func.count(AssetRow.id))
            .outerjoin(AssetRow, AssetRow.library_id == LibraryRow.id)
            .group_by(LibraryRow.name)
        )
        sizes = {name: n for name, n in rows}
    return Response(metrics.render(sizes), media_type=metrics.content_type)

"""The console's views of a library: the asset map, one asset's provenance, activity over time."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from fastapi import APIRouter, Query
from starlette.concurrency import run_in_threadpool

from assetbridge.schemas import Activity, AssetDetail, AssetMap, LibraryName
from assetbridge.schemas.insight import MAX_BUCKETS, MAX_BUCKETS_EXTENSION

from ..deps import CurrentKey, ServiceDep
from ..errors import ERRORS
from .assets import AssetId

router = APIRouter(prefix="/v1/libraries/{name}", tags=["insight"], responses=ERRORS)

BUCKETS = {"minute": 60, "hour": 3600, "day": 86400}


@router.get("/map", response_model=AssetMap)
async def asset_map(
    name: LibraryName,
    service: ServiceDep,
    key: CurrentKey,
    distances: Annotated[bool, Query(description="add the K x K W2 matrix (libraries up to 1,024 assets)")] = False,
) -> AssetMap:
    """The assets on the two leading axes of classical MDS on their W2 distances (PCA of the
    centred [mean; std] rows), with counts, uncertainty and the source statistics' place."""
    key.authorize("read", name)
    return await run_in_threadpool(service.asset_map, name, distances)


@router.get("/assets/{asset_id}/detail", response_model=AssetDetail)
def asset_detail(
    name: LibraryName,
    asset_id: AssetId,
    service: ServiceDep,
    key: CurrentKey,
    neighbours: Annotated[int, Query(ge=1, le=50, description="how many nearest assets")] = 5,
) -> AssetDetail:
    """Where an asset comes from: its nearest assets in W2 and distance from the source; for an
    admin key also the key that added it and the events that name it."""
    key.authorize("read", name)
    return service.asset_detail(name, asset_id, neighbours, key)


@router.get("/activity", response_model=Activity)
def activity(
    name: LibraryName,
    service: ServiceDep,
    key: CurrentKey,
    since: Annotated[
        datetime | None,
        Query(
            description=f"from this time (ISO 8601; default: 24 h ago); at most {MAX_BUCKETS} buckets from since to "
            "now (a 422 otherwise: a later since or a longer interval)",
            json_schema_extra={MAX_BUCKETS_EXTENSION: MAX_BUCKETS},
        ),
    ] = None,
    interval: Annotated[Literal["minute", "hour", "day"], Query(description="the width of a bucket")] = "hour",
) -> Activity:
    """Submissions added, merged and refused, and bridges answered, per bucket."""
    key.authorize("admin", name)
    return service.activity(name, since, BUCKETS[interval])

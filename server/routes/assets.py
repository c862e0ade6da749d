"""/v1/libraries/{name}/assets: submit (add or merge under the budget), list, read, delete."""

from __future__ import annotations

from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Response, status
from fastapi.responses import JSONResponse

from assetbridge.schemas import ID_PATTERN, AssetOut, AssetPage, AssetSubmission, LibraryName, SubmitResponse

from ..deps import CurrentKey, Cursor, EncodingQuery, IdempotencyKey, MetricsDep, ServiceDep, SubmitKey
from ..errors import ERRORS, RateLimited, Unprocessable

router = APIRouter(prefix="/v1/libraries/{name}/assets", tags=["assets"], responses=ERRORS)

AssetId = Annotated[str, Path(pattern=ID_PATTERN, min_length=1, max_length=64)]
Include = Annotated[Literal["tensors"] | None, Query(description="include=tensors adds prompt, mean and std")]
MAX_PAGE_WITH_TENSORS = 500
AssetLimit = Annotated[
    int, Query(ge=1, le=5000, description=f"page size: up to 5,000, or {MAX_PAGE_WITH_TENSORS} with include=tensors")
]


@router.post("", status_code=status.HTTP_201_CREATED, response_model=SubmitResponse)
async def submit_asset(
    name: LibraryName,
    body: AssetSubmission,
    service: ServiceDep,
    metrics: MetricsDep,
    key: SubmitKey,
    idempotency_key: IdempotencyKey = None,
) -> JSONResponse:
    """Add below the budget or merge into the nearest asset. Concurrent submissions to one library
    are committed together (server/group_commit.py); each answer follows its commit."""
    key.authorize("submit", name, body)
    try:
        response, action = await service.submit_async(name, body, idempotency_key, key)
    except RateLimited:
        metrics.refusals.labels(reason="rate_limited").inc()
        raise
    if action is not None:
        metrics.submissions.labels(action=action).inc()
        if action == "merged":
            metrics.merges.inc()
    headers = {"Idempotent-Replay": "true"} if action is None and idempotency_key else None
    return JSONResponse(response, status_code=status.HTTP_201_CREATED, headers=headers)


@router.get("", response_model=AssetPage)
def list_assets(
    name: LibraryName,
    service: ServiceDep,
    key: CurrentKey,
    cursor: Cursor = None,
    limit: AssetLimit = 100,
    include: Include = None,
    encoding: EncodingQuery = "b64",
) -> Response:
    key.authorize("read", name)
    if include == "tensors" and limit > MAX_PAGE_WITH_TENSORS:
        raise Unprocessable(
            f"at most {MAX_PAGE_WITH_TENSORS} assets per page with include=tensors",
            ("query", "limit"),
            "less_than_equal",
        )
    # An AssetPage as pydantic encodes it (FastAPI would validate a page of 5,000 assets a second time).
    page = service.asset_page_json(name, cursor, limit, include == "tensors", encoding)
    return Response(page, media_type="application/json")


@router.get("/{asset_id}", response_model=AssetOut)
def get_asset(
    name: LibraryName,
    asset_id: AssetId,
    service: ServiceDep,
    key: CurrentKey,
    include: Include = None,
    encoding: EncodingQuery = "b64",
) -> AssetOut:
    key.authorize("read", name)
    return service.get_asset(name, asset_id, include == "tensors", encoding)


@router.delete("/{asset_id}", status_code=status.HTTP_204_NO_CONTENT)
def delete_asset(name: LibraryName, asset_id: AssetId, service: ServiceDep, key: CurrentKey) -> Response:
    key.authorize("admin", name)
    service.delete_asset(name, asset_id, key)
    return Response(status_code=status.HTTP_204_NO_CONTENT)

"""What the operators' console reads: the asset map, one asset's provenance, a library's activity."""

from __future__ import annotations

from datetime import datetime

from pydantic import BaseModel, Field

from .asset import AssetOut
from .library import EventOut

MAP_DISTANCES_MAX_K = 1024  # the K x K W2 matrix is sent only up to this size (4 MiB of JSON at most)
MAX_BUCKETS = 500
# The bound on `since` as the OpenAPI document states it (JSON Schema cannot: it counts from now).
MAX_BUCKETS_EXTENSION = "x-assetbridge-max-buckets"


class MapPoint(BaseModel):
    x: float
    y: float


class AssetMap(BaseModel):
    """A 2-D picture of a library: classical MDS on the W2 distances between the assets' statistics,
    which for diagonal Gaussians is PCA of the centred [mean; std] rows (docs/method.md, "Distance")."""

    library: str
    version: int
    ids: list[str]
    agent_ids: list[str | None]
    counts: list[int]
    uncertainty: list[float]
    x: list[float]
    y: list[float]
    explained: list[float] = Field(description="share of the statistics' variance along each axis")
    source: MapPoint | None = Field(description="the library's source statistics (last layer) on the same axes")
    distances: list[list[float]] | None = Field(
        None, description=f"the K x K W2 matrix, with distances=true (libraries up to {MAP_DISTANCES_MAX_K} assets)"
    )


class Neighbour(BaseModel):
    id: str
    w2: float
    count: int
    agent_id: str | None


class AssetDetail(BaseModel):
    """One asset's provenance: who added it, whether others' submissions are mixed in, its nearest
    assets in W2, its distance from the source statistics, and the events that made it."""

    asset: AssetOut
    contributor: str | None = Field(description="the key that added it")
    mixed: bool = Field(description="it holds submissions of more than one key")
    source_w2: float | None = Field(description="W2 from the library's source statistics (last layer)")
    neighbours: list[Neighbour]
    events: list[EventOut] = Field(description="the events that name this asset, newest last (up to 100)")


class ActivityBucket(BaseModel):
    start: datetime
    added: int
    merged: int
    refused: int
    bridges: int


class Activity(BaseModel):
    """Submissions (added or merged), refusals and bridges per time bucket. Bridges are counted by
    each worker and stored every few seconds: the last bucket may lag by that much."""

    library: str
    bucket_seconds: int
    buckets: list[ActivityBucket]

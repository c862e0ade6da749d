"""What the console shows beyond the CRUD routes: the asset map, an asset's provenance, activity.

The map and the neighbours read the statistics without the prompts (storage.summary). The map
is classical MDS on the W2 distances between the assets' statistics. For diagonal Gaussians W2
is the Euclidean distance between [mean; std] rows (core.distance), and classical MDS on
Euclidean distances is PCA of the centred rows, so the map is the rows' projection on their two
leading principal axes (computed by subspace iteration: O(K C) per step, no K x K or 2C x 2C
matrix). The source statistics are projected on the same axes.

Bridges per library and minute are counted in memory by each worker (BridgeCounter) and added
to the bridge_counts table every few seconds, so a bridge never waits on a write.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict
from datetime import UTC, datetime, timedelta

import numpy as np
from sqlalchemy import select
from sqlalchemy.orm import Session

from assetbridge.schemas import (
    Activity,
    ActivityBucket,
    AssetDetail,
    AssetMap,
    AssetOut,
    EventOut,
    MapPoint,
    Neighbour,
)
from assetbridge.schemas.insight import MAP_DISTANCES_MAX_K, MAX_BUCKETS

from .db import Database
from .errors import Unprocessable
from .models import AssetRow, BridgeCountRow, EventRow
from .periodic import Periodic
from .storage import Summary

log = logging.getLogger("assetbridge.server")
SUBMISSION_KINDS = ("asset_added", "asset_merged", "asset_refused")
FLUSH_SECONDS = 5.0


def principal_axes(
    rows: np.ndarray, k: int = 2, iterations: int = 30, tolerance: float = 1e-4, seed: int = 0
) -> tuple[np.ndarray, np.ndarray]:
    """The k leading principal axes of centred rows (n, d) and the variance along each.

    Subspace iteration on rows^T rows with a few extra vectors, stopped once the leading
    variances move by less than tolerance (relative), then Rayleigh-Ritz; axes come with a
    fixed sign (the largest coordinate positive) so the picture does not flip between calls."""
    n, d = rows.shape
    width = min(d, n, k + 8)
    if width == 0:
        return np.zeros((d, k)), np.zeros(k)
    q = np.linalg.qr(np.random.default_rng(seed).standard_normal((d, width)))[0].astype(rows.dtype)
    previous = None
    for _ in range(iterations):
        z = rows.T @ (rows @ q)
        norms = np.linalg.norm(z, axis=0)[:k]
        q = np.linalg.qr(z)[0]
        if previous is not None and np.all(np.abs(norms - previous) <= tolerance * np.maximum(previous, 1e-300)):
            break
        previous = norms
    projected_q = (rows @ q).astype(np.float64)
    values, vectors = np.linalg.eigh(projected_q.T @ projected_q)
    order = np.argsort(values)[::-1][:k]
    axes = q.astype(np.float64) @ vectors[:, order]
    for j in range(axes.shape[1]):
        projected = rows @ axes[:, j].astype(rows.dtype)
        if projected.size and projected[np.argmax(np.abs(projected))] < 0:
            axes[:, j] = -axes[:, j]
    variance = np.maximum(values[order], 0.0) / max(n - 1, 1)
    if axes.shape[1] < k:  # fewer rows than axes: pad with zeros
        axes = np.pad(axes, ((0, 0), (0, k - axes.shape[1])))
        variance = np.pad(variance, (0, k - variance.shape[0]))
    return axes, variance


def asset_map(name: str, library: Summary, distances: bool) -> AssetMap:
    k = library.size
    if distances and k > MAP_DISTANCES_MAX_K:
        raise Unprocessable(
            f"the W2 matrix is sent for libraries of up to {MAP_DISTANCES_MAX_K} assets (this one holds {k}); "
            "ask for an asset's neighbours instead",
            ("query", "distances"),
            "too_large",
        )
    stats = library.stats.astype(np.float64)
    mean = stats.mean(axis=0) if k else np.zeros(stats.shape[1])
    centred = stats - mean
    # float32 for the iteration (the picture needs no more; the stored statistics are float32)
    axes, variance = principal_axes(centred.astype(np.float32))
    coords = centred @ axes if k else np.zeros((0, 2))
    total = float(np.sum(centred * centred)) / max(k - 1, 1)
    explained = [float(v / total) if total > 0 else 0.0 for v in variance]
    source = None
    if library.source_stats is not None:
        point = (library.source_stats[-1].astype(np.float64) - mean) @ axes
        source = MapPoint(x=float(point[0]), y=float(point[1]))
    matrix = None
    if distances:
        square = np.sum(stats * stats, axis=1)
        gram = square[:, None] + square[None, :] - 2.0 * stats @ stats.T
        matrix = np.sqrt(np.maximum(gram, 0.0))
        np.fill_diagonal(matrix, 0.0)
    return AssetMap(
        library=name,
        version=library.version,
        ids=library.ids,
        agent_ids=library.agent_ids,
        counts=library.counts,
        uncertainty=library.uncertainty,
        x=coords[:, 0].tolist(),
        y=coords[:, 1].tolist(),
        explained=explained,
        source=source,
        distances=None if matrix is None else np.round(matrix, 6).tolist(),
    )


def neighbours(library: Summary, asset_id: str, count: int) -> tuple[list[Neighbour], float | None]:
    """The count nearest assets to asset_id in W2 (O(K C)), and its W2 from the source."""
    index = library.ids.index(asset_id)
    row = library.stats[index].astype(np.float64)
    w2 = np.empty(library.size)
    for start in range(0, library.size, 512):  # row blocks: no K x 2C float64 copy
        diff = library.stats[start : start + 512].astype(np.float64) - row
        w2[start : start + 512] = np.sqrt(np.einsum("ij,ij->i", diff, diff))
    w2[index] = np.inf
    nearest = np.argsort(w2, kind="stable")[: min(count, max(library.size - 1, 0))]
    found = [
        Neighbour(id=library.ids[i], w2=float(w2[i]), count=library.counts[i], agent_id=library.agent_ids[i])
        for i in nearest
    ]
    source_w2 = None
    if library.source_stats is not None:
        source_w2 = float(np.sqrt(np.sum((library.source_stats[-1].astype(np.float64) - row) ** 2)))
    return found, source_w2


def asset_events(session: Session, name: str, asset_id: str, limit: int = 100) -> list[EventOut]:
    query = (
        select(EventRow)
        .where(EventRow.library == name, EventRow.asset_id == asset_id)
        .order_by(EventRow.id.desc())
        .limit(limit)
    )
    return [event_out(r) for r in list(session.scalars(query))[::-1]]


def event_out(row: EventRow) -> EventOut:
    return EventOut(
        id=row.id,
        library=row.library,
        kind=row.kind,
        actor=row.actor,
        detail=row.detail,
        created_at=row.created_at,
    )


def asset_detail(
    session: Session, name: str, library: Summary, row: AssetRow, asset_out: AssetOut, count: int
) -> AssetDetail:
    found, source_w2 = neighbours(library, row.id, count)
    return AssetDetail(
        asset=asset_out,
        contributor=row.contributor,
        mixed=bool(row.mixed),
        source_w2=source_w2,
        neighbours=found,
        events=asset_events(session, name, row.id),
    )


def _aware(moment: datetime) -> datetime:
    return moment if moment.tzinfo else moment.replace(tzinfo=UTC)


def activity(session: Session, name: str, since: datetime, bucket_seconds: int, now: datetime) -> Activity:
    since = _aware(since).astimezone(UTC)
    first = datetime.fromtimestamp(since.timestamp() // bucket_seconds * bucket_seconds, UTC)
    count = int((now - first).total_seconds() // bucket_seconds) + 1
    if count > MAX_BUCKETS:
        raise Unprocessable(
            f"{count} buckets from since to now; at most {MAX_BUCKETS}: a later since or a longer interval",
            ("query", "interval"),
            "too_many_buckets",
        )
    tallies = [{"added": 0, "merged": 0, "refused": 0, "bridges": 0} for _ in range(count)]

    def slot(moment: datetime) -> int | None:
        i = int((_aware(moment) - first).total_seconds() // bucket_seconds)
        return i if 0 <= i < count else None

    kinds = {"asset_added": "added", "asset_merged": "merged", "asset_refused": "refused"}
    events = session.execute(
        select(EventRow.kind, EventRow.created_at).where(
            EventRow.library == name, EventRow.kind.in_(SUBMISSION_KINDS), EventRow.created_at >= first
        )
    )
    for kind, created in events:
        i = slot(created)
        if i is not None:
            tallies[i][kinds[kind]] += 1
    bridges = session.execute(
        select(BridgeCountRow.minute, BridgeCountRow.bridges).where(
            BridgeCountRow.library == name, BridgeCountRow.minute >= first
        )
    )
    for minute, n in bridges:
        i = slot(minute)
        if i is not None:
            tallies[i]["bridges"] += int(n)
    buckets = [
        ActivityBucket(start=first + timedelta(seconds=i * bucket_seconds), **tally) for i, tally in enumerate(tallies)
    ]
    return Activity(library=name, bucket_seconds=bucket_seconds, buckets=buckets)


class BridgeCounter:
    """Bridges per (library, minute) in this worker's memory; flush() adds them to bridge_counts.

    A daemon thread flushes every FLUSH_SECONDS; the activity route flushes first so the console
    sees this worker's latest counts; stop() flushes once more."""

    def __init__(self, db: Database, every: float = FLUSH_SECONDS) -> None:
        self.db = db
        self.every = every
        self._counts: dict[tuple[str, int], int] = defaultdict(int)
        self._lock = threading.Lock()
        self._flushing = Periodic(
            "assetbridge-bridge-counts", every, self.flush, "bridge counts not stored (%s); kept for the next try"
        )

    def count(self, library: str, n: int = 1) -> None:
        minute = int(time.time()) // 60 * 60
        with self._lock:
            self._counts[(library, minute)] += n

    def flush(self) -> None:
        with self._lock:
            counts, self._counts = self._counts, defaultdict(int)
        if not counts:
            return
        try:
            with self.db.write() as session:
                for (library, minute), n in counts.items():
                    self._add(session, library, datetime.fromtimestamp(minute, UTC), n)
        except Exception:  # the database is down: keep the counts for the next flush
            with self._lock:
                for key, n in counts.items():
                    self._counts[key] += n
            raise

    @staticmethod
    def _add(session: Session, library: str, minute: datetime, n: int) -> None:
        dialect = session.get_bind().dialect.name
        if dialect in ("postgresql", "sqlite"):
            if dialect == "postgresql":
                from sqlalchemy.dialects.postgresql import insert
            else:
                from sqlalchemy.dialects.sqlite import insert  # type: ignore[assignment]  # the same upsert, typed apart
            statement = insert(BridgeCountRow).values(library=library, minute=minute, bridges=n)
            statement = statement.on_conflict_do_update(
                index_elements=["library", "minute"],
                set_={"bridges": BridgeCountRow.bridges + statement.excluded.bridges},
            )
            session.execute(statement)
            return
        row = session.get(BridgeCountRow, (library, minute), with_for_update=True)
        if row is None:
            session.add(BridgeCountRow(library=library, minute=minute, bridges=n))
        else:
            row.bridges += n

    def start(self) -> None:
        self._flushing.start()

    def stop(self) -> None:
        self._flushing.stop()
        try:
            self.flush()
        except Exception as exc:
            log.warning(
                "bridge counts of the last %.0f s not stored at shutdown (%s)", self.every, exc.__class__.__name__
            )

"""The budget pass: the one way assets enter a stored library, whoever brings them (a submission,
a group commit, an import, a merge, a restore).

Below `k_max` an incoming asset is added at the end; at the budget it is averaged into its nearest
asset (core.budget.merge_target, core.library.merge_into: the rule core.Library applies in memory;
tests/server/test_parity.py holds the two to the same decisions). A pass reads the library's
statistics once and keeps them current in memory, and writes its new rows in one INSERT.

Each step is split in two: `plan` decides and computes everything, changing nothing, and may
raise anything; `apply` only assigns what the plan computed. So an asset whose plan fails leaves
the pass exactly as it was: what the group commit relies on to commit each submission whole or
not at all (service/submissions.py).
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from dataclasses import dataclass
from datetime import datetime
from typing import Any, Literal

import numpy as np
from sqlalchemy import insert
from sqlalchemy.orm import Session

from assetbridge.core import MAX_COUNT, Asset, merge_into, merge_target, new_asset_id

from .. import storage
from ..models import AssetRow, LibraryRow, utcnow
from .events import Events

HELD_LIBRARIES = 8  # libraries whose statistics a process keeps between group commits (K x 2C float32 each)


class HeldStats:
    """A library's asset statistics (K, 2C) float32 in insertion order, with their ids, as of one
    version: what the budget rule reads. Kept between group commits (HeldLibraries), so that a
    submission to a large library costs O(C) to record instead of a read of all K assets' statistics."""

    def __init__(self, key: tuple[datetime, int], ids: list[str], matrix: np.ndarray) -> None:
        self.key = key  # (created_at, version) of the library row it matches
        self.ids = ids
        self._rows = matrix
        self.size = len(ids)

    @classmethod
    def read(cls, session: Session, row: LibraryRow) -> HeldStats:
        stored = storage.asset_stats(session, row.id)
        matrix = np.empty((max(8, len(stored)), 2 * row.dim), dtype=np.float32)
        if stored:
            matrix[: len(stored)] = np.frombuffer(b"".join(s for _, s in stored), dtype="<f4").reshape(len(stored), -1)
        return cls((row.created_at, row.version), [asset_id for asset_id, _ in stored], matrix)

    @property
    def matrix(self) -> np.ndarray:
        return self._rows[: self.size]

    def reserve(self, more: int) -> None:
        """Room for `more` appends (grown by doubling: appends cost O(C) amortised); the held
        statistics themselves do not change."""
        if self.size + more > len(self._rows):
            grown = np.empty((max(8, 2 * len(self._rows), self.size + more), self._rows.shape[1]), dtype=np.float32)
            grown[: self.size] = self._rows[: self.size]
            self._rows = grown

    def append(self, asset_id: str, stats: np.ndarray) -> None:
        self.reserve(1)
        self._rows[self.size] = stats
        self.ids.append(asset_id)
        self.size += 1


class HeldLibraries:
    """The held statistics of the last few libraries this process wrote, safe across threads."""

    def __init__(self, capacity: int = HELD_LIBRARIES) -> None:
        self.capacity = capacity
        self._held: OrderedDict[int, HeldStats] = OrderedDict()
        self._lock = threading.Lock()

    def take(self, session: Session, row: LibraryRow) -> HeldStats:
        """The library's statistics as of its current version: from memory if this process wrote
        that version last, else read. The caller owns them until `keep`."""
        with self._lock:
            held = self._held.pop(row.id, None)
        if held is not None and held.key == (row.created_at, row.version):
            return held
        return HeldStats.read(session, row)

    def keep(self, library_id: int, held: HeldStats) -> None:
        """Only after the commit: a rolled-back write leaves nothing held."""
        with self._lock:
            self._held[library_id] = held
            self._held.move_to_end(library_id)
            while len(self._held) > self.capacity:
                self._held.popitem(last=False)


@dataclass(frozen=True)
class Placement:
    """Where one incoming asset goes and what it becomes: computed by BudgetPass.plan, written by
    BudgetPass.apply."""

    action: Literal["added", "merged"]
    k: int | None  # the index merged into; None: added at the end
    row: AssetRow  # the new row (in no session yet) or the row merged into
    prompt: bytes  # the row's tensors after the step, little-endian float32
    shape: tuple[int, int]
    stats: np.ndarray  # (2C,) float32, the same values as the bytes
    uncertainty: float
    count: int
    mixed: bool
    now: datetime
    size: int  # the library's size after the step

    def asset(self) -> Asset:
        """The asset as it will be stored (to carry into a cached core.Library)."""
        return Asset(
            id=self.row.id,
            prompt=np.frombuffer(self.prompt, dtype="<f4").reshape(self.shape).copy(),
            stats=self.stats.copy(),
            uncertainty=self.uncertainty,
            count=self.count,
            agent_id=self.row.agent_id,
        )


class BudgetPass:
    """Assets entering one library under its lock, in order, in one transaction."""

    def __init__(self, session: Session, row: LibraryRow, held: HeldStats, events: Events) -> None:
        self.session, self.row, self.held, self.events = session, row, held, events
        self.spec = row.spec()
        self.added: dict[str, AssetRow] = {}  # new rows, kept out of the session for one INSERT
        self.taken: set[str] = set()  # ids an incoming asset may not keep

    def reserve_ids(self, ids: list[str]) -> None:
        """Incoming assets keep their ids unless one of these queries finds them taken."""
        self.taken |= storage.taken_asset_ids(self.session, ids)

    def plan(self, asset: Asset, contributor: str | None, now: datetime, mixed: bool = False) -> Placement:
        """Decide one incoming asset's step; nothing changes (may raise anything)."""
        self.held.reserve(1)  # so that apply needs no allocation
        k = merge_target(self.held.matrix, self.row.k_max, asset.stats)
        if k is None:  # below the budget: a new row at the end
            asset_id = asset.id if asset.id not in self.taken else new_asset_id()
            target = AssetRow(
                id=asset_id,
                library_id=self.row.id,
                seq=self.row.next_seq,
                uncertainty=asset.uncertainty,
                count=asset.count,
                agent_id=asset.agent_id,
                contributor=contributor,
                mixed=mixed,
                created_at=now,
                updated_at=now,
            )
            target.set_tensors(asset.prompt, asset.stats)
            result, size = asset, self.held.size + 1
        else:  # at the budget: averaged into the nearest asset
            target = self.added.get(self.held.ids[k]) or self._stored(self.held.ids[k])
            result, size, mixed = merge_into(target.to_core(), asset, self.spec.merge_rule), self.held.size, True
        prompt = np.ascontiguousarray(result.prompt, dtype="<f4")
        return Placement(
            action="added" if k is None else "merged",
            k=k,
            row=target,
            prompt=prompt.tobytes(),
            shape=(int(prompt.shape[0]), int(prompt.shape[1])),
            stats=np.ascontiguousarray(result.stats, dtype="<f4"),
            uncertainty=float(result.uncertainty),
            count=int(result.count),
            mixed=mixed,
            now=now,
            size=size,
        )

    def _stored(self, asset_id: str) -> AssetRow:
        with self.session.no_autoflush:  # the pass flushes its own writes, once (write)
            return self.session.get_one(AssetRow, asset_id)

    def apply(self, step: Placement) -> None:
        """Write a planned step: assignments only."""
        target = step.row
        if step.k is None:
            self.added[target.id] = target
            self.taken.add(target.id)
            self.held.append(target.id, step.stats)
            self.row.next_seq += 1
            return
        target.prompt_rows, target.prompt_cols = step.shape
        target.prompt, target.stats, target.dtype = step.prompt, step.stats.tobytes(), "float32"
        target.uncertainty, target.count, target.updated_at, target.mixed = (
            step.uncertainty,
            step.count,
            step.now,
            True,
        )
        self.held.matrix[step.k] = step.stats

    def submitted(self, step: Placement, actor: str) -> tuple[int, dict[str, Any]]:
        """(the version after a submitted asset's step, its event row), computed before anything is
        written: each submitted asset moves the version once."""
        version = self.row.version + 1
        detail = {"asset_id": step.row.id, "count": step.count, "size": step.size, "version": version}
        return version, self.events.row(f"asset_{step.action}", actor, detail, step.now)

    def apply_submitted(self, step: Placement, count: int, version: int, event: dict[str, Any]) -> None:
        """Write a submitted asset's step, the submissions it carries, the version and its event:
        assignments only."""
        self.apply(step)
        self.row.submissions = min(self.row.submissions + count, MAX_COUNT)  # saturates, never overflows
        self.row.version, self.row.updated_at = version, step.now
        self.events.rows.append(event)

    def absorb(self, assets: list[Asset], actor: str) -> dict[str, int]:
        """Every asset in order, each carrying its submissions, as a submission would (imports and
        merges): {"added": n, "merged": m}."""
        self.reserve_ids([a.id for a in assets])
        tally = {"added": 0, "merged": 0}
        for asset in assets:
            step = self.plan(asset, actor, utcnow())
            self.apply_submitted(step, asset.count, *self.submitted(step, actor))
            tally[step.action] += 1
        return tally

    def write(self) -> None:
        """The merges into stored rows (flushed), the new rows and the events (one INSERT each)."""
        self.session.flush()
        if self.added:
            columns = [c.key for c in AssetRow.__table__.columns]
            self.session.execute(insert(AssetRow), [{c: getattr(r, c) for c in columns} for r in self.added.values()])
            self.added = {}
        self.events.write(self.session)

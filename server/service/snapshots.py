"""Snapshots: a library's assets, source statistics and settings kept as one library file, taken
by hand or automatically before a change that cannot be undone (a k_max shrink, an import, a
merge, a restore), and restored in one transaction."""

from __future__ import annotations

import logging
import uuid

from sqlalchemy import delete, func, select
from sqlalchemy.orm import Session

from assetbridge.core import Library
from assetbridge.schemas import LibraryOut, SnapshotOut
from assetbridge.schemas.library_file import LibraryFile

from .. import storage
from ..auth import Principal
from ..errors import Conflict, NotFound
from ..models import LibraryRow, SnapshotRow, utcnow
from .base import Context
from .budget import BudgetPass, HeldStats
from .events import Events, record
from .views import library_out, snapshot_out

log = logging.getLogger("assetbridge.server")
SETTINGS = ("k_max", "lam", "tau", "merge_rule", "admission")  # what a snapshot keeps of the library row


class Snapshots:
    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        self.retention = ctx.settings.snapshot_retention
        self.budget = ctx.settings.snapshot_budget

    def take(self, session: Session, row: LibraryRow, actor: Principal, reason: str) -> SnapshotRow | None:
        """Keep a copy of the library as it is now (the caller holds its lock). Automatic ones
        (any reason but manual) are kept under the retention; none are taken when it is 0."""
        if reason != "manual" and self.retention == 0:
            return None
        rows = storage.asset_rows(session, row.id)
        library = Library(
            spec=row.spec(),
            assets=[r.to_core() for r in rows],
            source_stats=row.source_matrix(),
            source_actions=row.action_prior(),
            version=row.version,
            submissions=row.submissions,
        )
        data = LibraryFile.from_library(library, {"library": row.name, "version": row.version}).encode()
        if not self._make_room(session, row, len(data), reason):
            return None
        snap = SnapshotRow(
            id=f"snp_{uuid.uuid4().hex[:20]}",
            library_id=row.id,
            version=row.version,
            submissions=row.submissions,
            size=len(rows),
            reason=reason,
            actor=actor.key_id,
            settings={setting: getattr(row, setting) for setting in SETTINGS},
            contributors={r.id: [r.contributor, r.mixed] for r in rows},
            data=data,
            created_at=utcnow(),
        )
        session.add(snap)
        session.flush()
        if reason != "manual":
            automatic = session.scalars(
                select(SnapshotRow.id)
                .where(SnapshotRow.library_id == row.id, SnapshotRow.reason != "manual")
                .order_by(SnapshotRow.created_at.desc(), SnapshotRow.id)
                .offset(self.retention)
            ).all()
            if automatic:
                session.execute(delete(SnapshotRow).where(SnapshotRow.id.in_(automatic)))
        record(session, row.name, "snapshot_taken", actor.key_id, snapshot=snap.id, reason=reason, version=row.version)
        return snap

    def _make_room(self, session: Session, row: LibraryRow, size: int, reason: str) -> bool:
        """Whether a snapshot of `size` bytes fits the library's snapshot budget, deleting its oldest
        automatic snapshots as far as that makes it fit. One that cannot fit: a manual snapshot is
        refused (409, nothing deleted); an automatic one is not taken (False; logged)."""
        if not self.budget:
            return True
        kept = session.execute(
            select(SnapshotRow.id, SnapshotRow.reason, func.length(SnapshotRow.data))
            .where(SnapshotRow.library_id == row.id)
            .order_by(SnapshotRow.created_at, SnapshotRow.id)
        ).all()
        used = sum(int(n) for _, _, n in kept)
        freed, dropped = 0, []
        for snapshot_id, kind, n in kept:
            if used - freed + size <= self.budget:
                break
            if kind != "manual":
                freed += int(n)
                dropped.append(snapshot_id)
        if used - freed + size > self.budget:
            message = (
                f"a snapshot of library {row.name!r} takes {size} bytes, and its manual snapshots already take "
                f"{used - sum(int(n) for _, k, n in kept if k != 'manual')} of its {self.budget} "
                "(ASSETBRIDGE_SNAPSHOT_BUDGET_BYTES); delete some first"
            )
            if reason == "manual":
                raise Conflict(message)
            log.warning("no %s snapshot taken: %s", reason, message)
            return False
        if dropped:
            session.execute(delete(SnapshotRow).where(SnapshotRow.id.in_(dropped)))
        return True

    def create(self, name: str, actor: Principal) -> SnapshotOut:
        with self.ctx.locked(name) as (session, row):
            snap = self.take(session, row, actor, "manual")
            assert snap is not None  # a manual snapshot is taken or refused (409)
            return snapshot_out(snap, name)

    def list(self, name: str) -> list[SnapshotOut]:
        with self.ctx.reading(name) as (session, row):
            query = select(SnapshotRow).where(SnapshotRow.library_id == row.id)
            snaps = session.scalars(query.order_by(SnapshotRow.created_at.desc(), SnapshotRow.id)).all()
            return [snapshot_out(s, name) for s in snaps]

    def get(self, name: str, snapshot_id: str) -> SnapshotOut:
        with self.ctx.reading(name) as (session, row):
            return snapshot_out(_find(session, row, snapshot_id), name)

    def delete(self, name: str, snapshot_id: str, actor: Principal) -> None:
        with self.ctx.locked(name) as (session, row):
            session.delete(_find(session, row, snapshot_id))
            record(session, name, "snapshot_deleted", actor.key_id, snapshot=snapshot_id)

    def restore(self, name: str, snapshot_id: str, actor: Principal) -> LibraryOut:
        """Replace the library's assets, source statistics and settings by the snapshot's, in one
        transaction under the library's lock; the version moves forward. The state it replaces is
        kept as a before_restore snapshot (under the retention), so a restore can be undone."""
        with self.ctx.locked(name) as (session, row):
            snap = _find(session, row, snapshot_id)
            # read it all first: the before_restore snapshot's retention may drop this very one
            saved, contributors, settings = LibraryFile.decode(snap.data), dict(snap.contributors), dict(snap.settings)
            taken = {"snapshot": snap.id, "snapshot_version": snap.version}
            submissions, size = snap.submissions, snap.size
            self.take(session, row, actor, "before_restore")
            storage.delete_assets(session, [r.id for r in storage.asset_rows(session, row.id)])
            session.flush()
            for setting in SETTINGS:
                setattr(row, setting, settings.get(setting))
            assets = saved.to_library().assets
            events = Events(name)
            budget = BudgetPass(session, row, HeldStats.read(session, row), events)
            budget.reserve_ids([a.id for a in assets])  # each keeps its id unless another library took it
            now = utcnow()
            for asset in assets:  # the snapshot held them within its own k_max: each is added as it was
                contributor, mixed = contributors.get(asset.id, [None, False])
                budget.apply(budget.plan(asset, contributor, now, mixed=bool(mixed)))
            source = saved.source_stats
            row.source_stats = None if source is None else source.astype("<f4").tobytes()
            row.source_layers = None if source is None else source.shape[0]
            prior = saved.source_actions
            row.source_actions = None if prior is None else prior.astype("<f8").tobytes()
            row.submissions = submissions
            version = row.touch()
            events.add("restored", actor.key_id, version=version, **taken)
            budget.write()
            return library_out(row, size)


def _find(session: Session, row: LibraryRow, snapshot_id: str) -> SnapshotRow:
    snap = session.get(SnapshotRow, snapshot_id)
    if snap is None or snap.library_id != row.id:
        raise NotFound(f"snapshot {snapshot_id!r} not found in library {row.name!r}")
    return snap

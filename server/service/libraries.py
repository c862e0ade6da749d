"""Libraries and their settings: create, list, read, change (a k_max shrink merges under the
budget), delete; their source statistics; the deployment-wide reads of /metrics and /readyz."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from assetbridge.core import Library, check_action_prior, split_stats
from assetbridge.schemas import Encoding, LibraryCreate, LibraryOut, LibraryPage, LibraryUpdate, SourceStats, Vector

from .. import storage
from ..auth import Principal
from ..errors import Conflict, NotFound
from ..models import AssetRow, LibraryRow, utcnow
from .base import Context
from .events import record
from .rate import RateLimiter
from .snapshots import Snapshots
from .views import library_out


class Libraries:
    def __init__(self, ctx: Context, snapshots: Snapshots, rate: RateLimiter) -> None:
        self.ctx, self.snapshots, self.rate = ctx, snapshots, rate

    def create(self, body: LibraryCreate, actor: Principal) -> LibraryOut:
        spec = body.to_spec()
        try:
            with self.ctx.db.write() as session:
                if session.scalars(select(LibraryRow.id).where(LibraryRow.name == body.name)).first() is not None:
                    raise Conflict(f"library {body.name!r} already exists")
                now = utcnow()
                row = LibraryRow(
                    name=body.name,
                    feature_space=spec.feature_space,
                    dim=spec.dim,
                    prompt_len=spec.prompt_len,
                    k_max=spec.k_max,
                    lam=spec.lam,
                    tau=spec.tau,
                    merge_rule=spec.merge_rule,
                    admission=body.admission.model_dump(exclude_none=True) or None,
                    version=1,
                    submissions=0,
                    next_seq=1,
                    created_at=now,
                    updated_at=now,
                )
                session.add(row)
                session.flush()
                record(session, row.name, "library_created", actor.key_id, spec=body.model_dump(exclude={"name"}))
                return library_out(row, 0)
        except IntegrityError:  # a concurrent create won the race on the unique name
            raise Conflict(f"library {body.name!r} already exists") from None

    def list(self, principal: Principal, cursor: str | None, limit: int) -> LibraryPage:
        after = storage.decode_cursor(cursor)
        with self.ctx.db.read() as session:
            query = select(LibraryRow)
            if principal.libraries is not None:
                query = query.where(LibraryRow.name.in_(sorted(principal.libraries)))
            rows, next_cursor = storage.keyset_page(session, query, LibraryRow.name, after, limit)
            sizes = storage.library_sizes(session, [r.id for r in rows])
            items = [library_out(r, sizes[r.id]) for r in rows]
        return LibraryPage(items=items, next_cursor=next_cursor)

    def get(self, name: str) -> LibraryOut:
        with self.ctx.reading(name) as (session, row):
            return library_out(row, storage.library_size(session, row.id))

    def update(self, name: str, body: LibraryUpdate, actor: Principal) -> LibraryOut:
        changes = {k: getattr(body, k) for k in body.model_fields_set}
        if "admission" in changes:
            changes["admission"] = changes["admission"].model_dump(exclude_none=True) or None
            self.rate.forget_library(name)  # a new limit applies at once here
        with self.ctx.locked(name) as (session, row):
            merges = 0
            if "k_max" in changes and changes["k_max"] < storage.library_size(session, row.id):
                self.snapshots.take(session, row, actor, "before_k_max")
                merges = _shrink(session, row, changes["k_max"])
            for key, value in changes.items():
                setattr(row, key, value)
            row.touch()
            record(session, name, "library_updated", actor.key_id, changes=changes, merges=merges, version=row.version)
            session.flush()
            return library_out(row, storage.library_size(session, row.id))

    def delete(self, name: str, actor: Principal) -> None:
        with self.ctx.locked(name) as (session, row):
            record(session, name, "library_deleted", actor.key_id, version=row.version, submissions=row.submissions)
            session.delete(row)

    def put_source_stats(self, name: str, body: SourceStats, actor: Principal) -> dict[str, Any]:
        with self.ctx.locked(name) as (session, row):
            body.check_spec(row.spec())
            matrix = body.matrix().astype("<f4")
            row.source_stats, row.source_layers = matrix.tobytes(), matrix.shape[0]
            detail: dict[str, Any] = {"layers": matrix.shape[0]}
            if body.actions is not None:  # omitted: the library's prior stays as it is
                row.source_actions = check_action_prior(body.actions.array).astype("<f8").tobytes()
                detail["actions"] = len(body.actions.array)
            row.touch()
            record(session, name, "source_stats_set", actor.key_id, **detail, version=row.version)
            return {**detail, "library_version": row.version}

    def get_source_stats(self, name: str, encoding: Encoding) -> dict[str, Any]:
        with self.ctx.reading(name) as (_, row):
            matrix, prior, version = row.source_matrix(), row.action_prior(), row.version
        if matrix is None:
            raise NotFound(f"library {name!r} has no source statistics")
        out: dict[str, Any] = {
            "layers": [
                {"mean": Vector(mean).encode(encoding), "std": Vector(std).encode(encoding)}
                for mean, std in (split_stats(m) for m in matrix)
            ],
            "library_version": version,
        }
        if prior is not None:  # only where one was put: the answer of a library without is as it was
            out["actions"] = Vector(prior).encode(encoding)
        return out

    def ping(self) -> None:
        """One round trip to the database; raises (a 503 upstream) while it does not answer."""
        with self.ctx.db.read() as session:
            session.execute(text("select 1"))

    def sizes(self) -> dict[str, int]:
        """Assets per library, by name (the /metrics gauge)."""
        with self.ctx.db.read() as session:
            rows = session.execute(
                select(LibraryRow.name, func.count(AssetRow.id))
                .outerjoin(AssetRow, AssetRow.library_id == LibraryRow.id)
                .group_by(LibraryRow.name)
            )
            return {name: n for name, n in rows}


def _shrink(session: Session, row: LibraryRow, k_max: int) -> int:
    """Merge nearest pairs down to k_max (core.Library.set_k_max, the budget's own pairwise rule)
    and write the result back; returns how many merges it made."""
    rows = storage.asset_rows(session, row.id)
    library = Library(spec=row.spec(), assets=[r.to_core() for r in rows])
    merges = library.set_k_max(k_max)
    kept = {a.id: a for a in library.assets}
    storage.delete_assets(session, [r.id for r in rows if r.id not in kept])
    now = utcnow()
    for r in rows:
        asset = kept.get(r.id)
        if asset is not None and asset.count != r.count:
            r.set_tensors(asset.prompt, asset.stats)
            r.uncertainty, r.count, r.updated_at = asset.uncertainty, asset.count, now
            r.mixed = True
    return merges

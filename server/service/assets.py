"""A library's assets as stored: pages, one asset, deletes; and each key's contributions."""

from __future__ import annotations

from sqlalchemy import func, select
from sqlalchemy.orm import Session, defer

from assetbridge.schemas import AssetOut, AssetPage, Contributions, Encoding

from .. import storage
from ..auth import Principal
from ..models import AssetRow, EventRow, LibraryRow
from .base import Context, Kept
from .events import record
from .views import asset_out


class Assets:
    def __init__(self, ctx: Context) -> None:
        self.ctx = ctx
        self._pages: Kept[bytes] = Kept(32)  # (library id, version, cursor, limit) -> a metadata page's JSON

    def page(self, name: str, cursor: str | None, limit: int, tensors: bool, encoding: Encoding) -> AssetPage:
        after = storage.decode_cursor(cursor, int)
        with self.ctx.reading(name) as (session, row):
            query = select(AssetRow).where(AssetRow.library_id == row.id)
            if not tensors:  # the metadata only: a page of 5,000 assets would otherwise read every prompt
                query = query.options(defer(AssetRow.prompt), defer(AssetRow.stats))
            rows, next_cursor = storage.keyset_page(session, query, AssetRow.seq, after, limit)
            return AssetPage(
                items=[asset_out(r, tensors, encoding) for r in rows],
                next_cursor=next_cursor,
                library_version=row.version,
                library_submissions=row.submissions,
            )

    def page_json(self, name: str, cursor: str | None, limit: int, tensors: bool, encoding: Encoding) -> bytes:
        """A page as JSON. Metadata-only pages are kept per library version (the console reads all
        of a library's assets on every visit; a version's page never changes)."""
        if tensors:
            return self.page(name, cursor, limit, tensors, encoding).model_dump_json().encode()
        with self.ctx.reading(name) as (_, row):
            key = (row.id, row.version, cursor, limit)
        kept = self._pages.get(key)
        if kept is not None:
            return kept
        page = self.page(name, cursor, limit, tensors, encoding)
        data = page.model_dump_json().encode()
        if page.library_version == key[1]:  # not changed in between: safe to keep under this version
            self._pages.put(key, data)
        return data

    def get(self, name: str, asset_id: str, tensors: bool, encoding: Encoding) -> AssetOut:
        with self.ctx.reading(name) as (session, row):
            return asset_out(storage.get_asset(session, row, asset_id), tensors, encoding)

    def delete(self, name: str, asset_id: str, actor: Principal) -> None:
        with self.ctx.locked(name) as (session, row):
            asset = storage.get_asset(session, row, asset_id)
            session.delete(asset)
            version = row.touch()
            record(session, name, "asset_deleted", actor.key_id, asset_id=asset_id, count=asset.count, version=version)

    def contributions(self, name: str, key_id: str) -> Contributions:
        with self.ctx.reading(name) as (session, row):
            return _contributions(session, row, key_id)

    def remove_contributions(self, name: str, key_id: str, actor: Principal) -> tuple[Contributions, int]:
        """Delete the assets this key added that hold nothing else; mixed ones stay. Returns
        (what is left of its contributions, how many assets were removed)."""
        with self.ctx.locked(name) as (session, row):
            own = _contributions(session, row, key_id).own
            if own:
                storage.delete_assets(session, own)
                version = row.touch()
                record(session, name, "contributions_removed", actor.key_id, key_id=key_id, assets=own, version=version)
                session.flush()
            return _contributions(session, row, key_id), len(own)


def _contributions(session: Session, row: LibraryRow, key_id: str) -> Contributions:
    added = session.execute(
        select(AssetRow.id, AssetRow.mixed)
        .where(AssetRow.library_id == row.id, AssetRow.contributor == key_id)
        .order_by(AssetRow.seq)
    ).all()
    mine = EventRow.library == row.name, EventRow.actor == key_id
    kinds = dict(session.execute(select(EventRow.kind, func.count()).where(*mine).group_by(EventRow.kind)).all())
    merged_into = {
        d.get("asset_id")
        for d in session.scalars(select(EventRow.detail).where(*mine, EventRow.kind == "asset_merged"))
    }
    present = set(
        session.scalars(select(AssetRow.id).where(AssetRow.library_id == row.id, AssetRow.id.in_(merged_into)))
    )
    own = [a for a, mixed in added if not mixed]
    mixed = [a for a, m in added if m] + sorted(present - {a for a, _ in added})
    return Contributions(
        library=row.name,
        key_id=key_id,
        submissions=kinds.get("asset_added", 0) + kinds.get("asset_merged", 0),
        refused=kinds.get("asset_refused", 0),
        own=own,
        mixed=mixed,
        merges=kinds.get("merged_from", 0),
        imports=kinds.get("imported", 0),
    )

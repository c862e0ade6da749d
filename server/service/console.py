"""The console's reads (server/insight.py draws them): the asset map, an asset's provenance, a
library's activity. Each view is kept per library version, which never changes."""

from __future__ import annotations

from datetime import datetime, timedelta

from sqlalchemy.orm import Session

from assetbridge.schemas import Activity, AssetDetail, AssetMap

from .. import insight, storage
from ..auth import Principal
from ..models import LibraryRow, utcnow
from .base import Context, Kept
from .bridges import Bridges
from .views import asset_out


class Console:
    def __init__(self, ctx: Context, bridges: Bridges) -> None:
        self.ctx, self.bridges = ctx, bridges
        self._maps: Kept[AssetMap] = Kept(16)  # (id, version, distances) -> AssetMap
        self._summaries: Kept[storage.Summary] = Kept(4)  # (id, version) -> storage.Summary

    def asset_map(self, name: str, distances: bool) -> AssetMap:
        """The map of the library's current version (kept for the last few drawn)."""
        with self.ctx.reading(name) as (session, row):
            key = (row.id, row.version, distances)
            drawn = self._maps.get(key)
            if drawn is not None:
                return drawn
            library = self._summary(session, row)
        drawn = insight.asset_map(name, library, distances)
        self._maps.put(key, drawn)
        return drawn

    def _summary(self, session: Session, row: LibraryRow) -> storage.Summary:
        """The library's statistics without prompts, kept for the last few versions read."""
        key = (row.id, row.version)
        summary = self._summaries.get(key)
        if summary is None:
            summary = storage.summary(session, row)
            self._summaries.put(key, summary)
        return summary

    def asset_detail(self, name: str, asset_id: str, neighbours: int, principal: Principal) -> AssetDetail:
        """An asset's provenance; the contributing key and the events only for admin keys."""
        with self.ctx.reading(name) as (session, library_row):
            row = storage.get_asset(session, library_row, asset_id)
            library = self._summary(session, library_row)
            detail = insight.asset_detail(session, name, library, row, asset_out(row), neighbours)
        if principal.role != "admin":
            detail.contributor, detail.events = None, []
        return detail

    def activity(self, name: str, since: datetime | None, bucket_seconds: int) -> Activity:
        """since None: the last 24 hours."""
        now = utcnow()
        try:
            self.bridges.counts.flush()  # this worker's latest bridges; other workers' within a few seconds
        except Exception:  # noqa: BLE001 - the database may be down: the query below says so
            pass
        with self.ctx.reading(name) as (session, _):
            return insight.activity(session, name, since or now - timedelta(days=1), bucket_seconds, now)

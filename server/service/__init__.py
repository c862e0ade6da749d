"""The service layer: each operation of the API as one transaction over storage and core.

One module per concern; imports run one way, down this list (tests/test_foundation.py):

    base         the settings, the database, `Context.locked` (every write takes its library here)
    views        answers built from rows
    events       the one way an event is written (`Events`), and the trail's pages
    idempotency  stored answers for Idempotency-Keys
    rate         the per-key submission limit
    budget       the budget pass: the one way assets enter a library
    bridges      bridges and their freshness: cache, confirmation, invalidation, single flight
    snapshots    snapshots and restores
    libraries    libraries, their settings and source statistics
    assets       a library's assets and each key's contributions
    submissions  submissions, group-committed, each whole or not at all
    sharing      export, import, merge
    console      the console's reads
    keys         API keys

`LibraryService` is the facade the routes, the CLI and the tests hold: it builds the parts and
hands each call to the one that owns it.
"""

from __future__ import annotations

from collections.abc import Callable
from datetime import datetime, timedelta
from typing import Any

from assetbridge.core import Library
from assetbridge.schemas import (
    Activity,
    AssetDetail,
    AssetMap,
    AssetOut,
    AssetPage,
    AssetSubmission,
    BridgeBatchRequest,
    BridgeBatchResponse,
    BridgeRequest,
    BridgeResponse,
    Contributions,
    Encoding,
    EventPage,
    KeyCreate,
    KeyCreated,
    KeyOut,
    LibraryCreate,
    LibraryOut,
    LibraryPage,
    LibraryUpdate,
    SnapshotOut,
    SourceStats,
)

from ..auth import Principal
from ..db import Database
from ..group_commit import Ticket
from .assets import Assets
from .base import Context, ServiceSettings
from .bridges import INLINE_SOLVE_MAX_K, Bridges, answer, answer_batch
from .console import Console
from .events import EventFilter, list_events
from .idempotency import submission_hash
from .keys import Keys
from .libraries import Libraries
from .rate import RateLimiter
from .sharing import Sharing, Upload
from .snapshots import Snapshots
from .submissions import Outcome, Submission, Submissions, admission_refusal

__all__ = [
    "INLINE_SOLVE_MAX_K",
    "EventFilter",
    "LibraryService",
    "ServiceSettings",
    "Submission",
    "Upload",
    "admission_refusal",
    "submission_hash",
]


class LibraryService:
    """Every operation of the API, by the name the routes call it."""

    def __init__(
        self,
        db: Database,
        idempotency_ttl: float = 86_400.0,
        submit_rate_per_minute: int = 600,
        snapshot_retention: int = 10,
        snapshot_budget: int = 0,
        bridge_freshness: float = 0.0,
        keys_revoked: Callable[[], None] = lambda: None,
    ) -> None:
        settings = ServiceSettings(
            idempotency_ttl=timedelta(seconds=idempotency_ttl),
            submit_rate_per_minute=submit_rate_per_minute,
            snapshot_retention=snapshot_retention,
            snapshot_budget=snapshot_budget,
            bridge_freshness=bridge_freshness,
        )
        self.db = db
        self.ctx = Context(db, settings)
        self.rate = RateLimiter(submit_rate_per_minute)
        self.bridges = Bridges(self.ctx)
        self.snapshots = Snapshots(self.ctx)
        self.libraries = Libraries(self.ctx, self.snapshots, self.rate)
        self.assets = Assets(self.ctx)
        self.submissions = Submissions(self.ctx, self.rate, self.bridges)
        self.sharing = Sharing(self.ctx, self.snapshots)
        self.console = Console(self.ctx, self.bridges)
        self.keys = Keys(self.ctx, keys_revoked)

    def start(self) -> None:
        """Background work of a serving process (the app's lifespan): the bridge counts' flusher."""
        self.bridges.counts.start()

    def stop(self) -> None:
        self.bridges.counts.stop()

    def deployment_id(self) -> str:
        return self.ctx.deployment_id()

    # ---- libraries ---------------------------------------------------------------------
    def create_library(self, body: LibraryCreate, actor: Principal) -> LibraryOut:
        return self.libraries.create(body, actor)

    def list_libraries(self, principal: Principal, cursor: str | None, limit: int) -> LibraryPage:
        return self.libraries.list(principal, cursor, limit)

    def get_library(self, name: str) -> LibraryOut:
        return self.libraries.get(name)

    def update_library(self, name: str, body: LibraryUpdate, actor: Principal) -> LibraryOut:
        return self.libraries.update(name, body, actor)

    def delete_library(self, name: str, actor: Principal) -> None:
        self.libraries.delete(name, actor)

    def put_source_stats(self, name: str, body: SourceStats, actor: Principal) -> dict[str, Any]:
        return self.libraries.put_source_stats(name, body, actor)

    def get_source_stats(self, name: str, encoding: Encoding) -> dict[str, Any]:
        return self.libraries.get_source_stats(name, encoding)

    def ping(self) -> None:
        self.libraries.ping()

    def library_sizes(self) -> dict[str, int]:
        return self.libraries.sizes()

    # ---- submissions and assets ----------------------------------------------------------
    def submit(self, name: str, body: AssetSubmission, idempotency_key: str | None, actor: Principal) -> Outcome:
        return self.submissions.submit(name, body, idempotency_key, actor)

    async def submit_async(
        self, name: str, body: AssetSubmission, idempotency_key: str | None, actor: Principal
    ) -> Outcome:
        return await self.submissions.submit_async(name, body, idempotency_key, actor)

    def _commit_submissions(self, name: str, tickets: list[Ticket]) -> None:
        self.submissions.commit(name, tickets)

    def limited_for(self, name: str, key_id: str) -> tuple[int, int] | None:
        return self.rate.limited_for(name, key_id)

    def list_assets(self, name: str, cursor: str | None, limit: int, tensors: bool, encoding: Encoding) -> AssetPage:
        return self.assets.page(name, cursor, limit, tensors, encoding)

    def asset_page_json(self, name: str, cursor: str | None, limit: int, tensors: bool, encoding: Encoding) -> bytes:
        return self.assets.page_json(name, cursor, limit, tensors, encoding)

    def get_asset(self, name: str, asset_id: str, tensors: bool, encoding: Encoding) -> AssetOut:
        return self.assets.get(name, asset_id, tensors, encoding)

    def delete_asset(self, name: str, asset_id: str, actor: Principal) -> None:
        self.assets.delete(name, asset_id, actor)

    def contributions(self, name: str, key_id: str) -> Contributions:
        return self.assets.contributions(name, key_id)

    def remove_contributions(self, name: str, key_id: str, actor: Principal) -> tuple[Contributions, int]:
        return self.assets.remove_contributions(name, key_id, actor)

    # ---- bridges ---------------------------------------------------------------------------
    def bridge(self, name: str, body: BridgeRequest) -> BridgeResponse:
        return self.bridges.bridge(name, body)

    async def bridge_async(self, name: str, body: BridgeRequest, cached_only: bool = False) -> BridgeResponse | None:
        return await self.bridges.bridge_async(name, body, cached_only)

    async def bridges_async(self, name: str, body: BridgeBatchRequest) -> BridgeBatchResponse:
        return await self.bridges.bridges_async(name, body)

    def cached_library(self, name: str) -> Library:
        return self.bridges.library(name)

    def fresh_library(self, name: str) -> Library | None:
        return self.bridges.fresh(name)

    def due_for_check(self, name: str) -> bool:
        return self.bridges.due_for_check(name)

    @staticmethod
    def answer(library: Library, body: BridgeRequest) -> BridgeResponse:
        return answer(library, body)

    @staticmethod
    def answer_batch(library: Library, body: BridgeBatchRequest) -> BridgeBatchResponse:
        return answer_batch(library, body)

    # ---- sharing -----------------------------------------------------------------------------
    def export(self, name: str) -> bytes:
        return self.sharing.export(name)

    def read_upload(self, data: bytes) -> Upload:
        return self.sharing.read(data)

    def import_file(
        self, name: str, upload: Upload, actor: Principal, idempotency_key: str | None = None, force: bool = False
    ) -> tuple[dict[str, Any], bool]:
        return self.sharing.import_file(name, upload, actor, idempotency_key, force)

    def merge(
        self, name: str, sources: list[str], actor: Principal, idempotency_key: str | None = None
    ) -> tuple[dict[str, Any], bool]:
        return self.sharing.merge(name, sources, actor, idempotency_key)

    # ---- snapshots ---------------------------------------------------------------------------
    def create_snapshot(self, name: str, actor: Principal) -> SnapshotOut:
        return self.snapshots.create(name, actor)

    def list_snapshots(self, name: str) -> list[SnapshotOut]:
        return self.snapshots.list(name)

    def get_snapshot(self, name: str, snapshot_id: str) -> SnapshotOut:
        return self.snapshots.get(name, snapshot_id)

    def delete_snapshot(self, name: str, snapshot_id: str, actor: Principal) -> None:
        self.snapshots.delete(name, snapshot_id, actor)

    def restore_snapshot(self, name: str, snapshot_id: str, actor: Principal) -> LibraryOut:
        return self.snapshots.restore(name, snapshot_id, actor)

    # ---- the console, events, keys -----------------------------------------------------------
    def asset_map(self, name: str, distances: bool) -> AssetMap:
        return self.console.asset_map(name, distances)

    def asset_detail(self, name: str, asset_id: str, neighbours: int, principal: Principal) -> AssetDetail:
        return self.console.asset_detail(name, asset_id, neighbours, principal)

    def activity(self, name: str, since: datetime | None, bucket_seconds: int) -> Activity:
        return self.console.activity(name, since, bucket_seconds)

    def events(self, name: str, cursor: str | None, limit: int, where: EventFilter | None = None) -> EventPage:
        with self.db.read() as session:
            return list_events(session, name, cursor, limit, where)

    def create_key(self, body: KeyCreate) -> KeyCreated:
        return self.keys.create(body)

    def list_keys(self, actor: Principal) -> list[KeyOut]:
        return self.keys.list(actor)

    def revoke_key(self, key_id: str, actor: Principal) -> None:
        self.keys.revoke(key_id, actor)

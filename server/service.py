"""The service layer: each operation of the API as one transaction over storage and core.

Writers lock their library row first (PostgreSQL: SELECT ... FOR UPDATE;
SQLite: the BEGIN IMMEDIATE write transaction), so the capacity check, the
nearest-asset merge and the version bump happen as one step, whatever the
number of writers or server processes. Bridges are read-only and answered from
a per-process cache of core.Library keyed by library version.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import threading
import time
import uuid
from collections import OrderedDict
from collections.abc import Callable, Hashable, Iterable, Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Any, Generic, TypeVar

import numpy as np
from sqlalchemy import Select, delete, event, func, insert, select, text
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, defer

from assetbridge.core import (
    Asset,
    BridgeMethod,
    Library,
    LibrarySpec,
    WeightsShown,
    heaviest_first,
    merge_into,
    merge_target,
    new_asset_id,
    split_stats,
    stats_w2,
)
from assetbridge.schemas import (
    Activity,
    Admission,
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
    Matrix,
    MergeResult,
    SnapshotOut,
    SourceStats,
    SpecMismatch,
    SubmitResponse,
    Vector,
)
from assetbridge.schemas.library_file import LibraryFile, LibraryFileError

from . import insight, storage
from .auth import Principal, create_key
from .db import Database
from .errors import Conflict, NotFound, RateLimited, ServiceError, Unprocessable, over_limit
from .group_commit import GroupCommit, Ticket
from .models import (
    ApiKeyRow,
    AssetRow,
    DeploymentRow,
    EventRow,
    IdempotencyRow,
    ImportRow,
    LibraryRow,
    SnapshotRow,
    utcnow,
)

V = TypeVar("V")  # what a Kept holds


@dataclass
class Submission:
    """One asset submission waiting for its library's next group commit."""

    body: AssetSubmission
    idempotency_key: str | None
    request_hash: str
    actor: Principal


class HeldStats:
    """A library's asset statistics (K, 2C) float32 in insertion order, with their ids, as of one
    version: what the budget rule reads. Kept between group commits, so that a submission to a
    large library costs O(C) to record instead of a read of all K assets' statistics."""

    def __init__(self, key: tuple[datetime, int], ids: list[str], matrix: np.ndarray) -> None:
        self.key = key  # (created_at, version) of the library row it matches
        self.ids = ids
        self._rows = matrix
        self.size = len(ids)

    @property
    def matrix(self) -> np.ndarray:
        return self._rows[: self.size]

    def append(self, asset_id: str, stats: np.ndarray) -> None:
        if self.size == len(self._rows):  # grow by doubling: appends cost O(C) amortised
            grown = np.empty((max(8, 2 * len(self._rows)), self._rows.shape[1]), dtype=np.float32)
            grown[: self.size] = self._rows[: self.size]
            self._rows = grown
        self._rows[self.size] = stats
        self.ids.append(asset_id)
        self.size += 1


@dataclass
class _Batch:
    """What one group commit keeps in memory while it applies its submissions in order."""

    spec: LibrarySpec
    held: HeldStats
    stored: dict[str, IdempotencyRow]  # the batch's idempotency keys already stored
    answered: dict[str, tuple[str, dict[str, Any]]] = field(default_factory=dict)  # key -> (request hash, answer) here
    windows: dict[str, list[Any]] = field(default_factory=dict)  # agent key -> [count, oldest] of its rate window
    added: dict[str, AssetRow] = field(default_factory=dict)  # new rows, kept out of the session for one INSERT
    changes: list[tuple[int | None, Asset]] = field(default_factory=list)  # (None: added | merged into k, asset)
    events: list[dict[str, Any]] = field(default_factory=list)

    def event(self, row: LibraryRow, kind: str, actor: Principal, now: datetime, **detail: Any) -> None:
        self.events.append(
            {
                "library": row.name,
                "kind": kind,
                "actor": actor.key_id,
                "detail": detail,
                "asset_id": detail.get("asset_id"),
                "created_at": now,
            }
        )
        window = self.windows.get(actor.key_id)
        if window is not None:  # this key's later submissions in the batch see this one
            window[0] += 1
            window[1] = window[1] or now


HELD_LIBRARIES = 8  # libraries whose statistics a process keeps between group commits (K x 2C float32 each)


class Kept(Generic[V]):
    """A few values by key, least recently used dropped first, safe across threads. The console's
    views key them by (library id, version, ...): what one version of a library holds never changes."""

    def __init__(self, capacity: int) -> None:
        self.capacity = capacity
        self._items: OrderedDict[Hashable, V] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Hashable) -> V | None:
        with self._lock:
            value = self._items.get(key)
            if value is not None:
                self._items.move_to_end(key)
            return value

    def put(self, key: Hashable, value: V) -> None:
        with self._lock:
            self._items[key] = value
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)


class BridgeCache:
    """core.Library per library id, valid for one version; least recently used evicted.

    It also remembers, per library name, when its version was last confirmed against the
    database, so that a bridge within the freshness window needs no query at all (the bridge
    route then answers without leaving the event loop). This process's writes forget the name
    at commit (LibraryRow.touch marks it; see `forget_committed`)."""

    def __init__(self, capacity: int = 256) -> None:
        self._items: OrderedDict[int, Library] = OrderedDict()
        self._confirmed: dict[str, tuple[int, float]] = {}  # name -> (library id, monotonic time)
        self._lock = threading.Lock()
        self.capacity = capacity

    def fresh(self, name: str, within: float) -> Library | None:
        """The cached library of this name if its version was confirmed less than `within` seconds ago."""
        with self._lock:
            confirmed = self._confirmed.get(name)
            if confirmed is None or time.monotonic() - confirmed[1] >= within:
                return None
            return self._items.get(confirmed[0])

    def age(self, name: str) -> float:
        """Seconds since this name's version was last confirmed (infinite if never, or forgotten)."""
        with self._lock:
            confirmed = self._confirmed.get(name)
        return float("inf") if confirmed is None else time.monotonic() - confirmed[1]

    def confirm(self, name: str, library_id: int) -> None:
        with self._lock:
            self._confirmed[name] = (library_id, time.monotonic())
            if len(self._confirmed) > 4 * self.capacity:
                self._confirmed.clear()

    def forget(self, names: Iterable[str]) -> None:
        with self._lock:
            for name in names:
                self._confirmed.pop(name, None)

    def get(self, library_id: int, version: int) -> Library | None:
        with self._lock:
            lib = self._items.get(library_id)
            if lib is None or lib.version != version:
                return None
            self._items.move_to_end(library_id)
            return lib

    def put(self, library_id: int, library: Library) -> None:
        with self._lock:
            self._items[library_id] = library
            self._items.move_to_end(library_id)
            while len(self._items) > self.capacity:
                self._items.popitem(last=False)


def forget_committed(cache: BridgeCache) -> Callable[[Session], None]:
    """A session hook: after a commit, the libraries whose version it moved (LibraryRow.touch) or
    that it deleted are no longer fresh in this process's bridge cache."""

    def after_commit(session: Session) -> None:
        names = session.info.pop("changed_libraries", None)
        if names:
            cache.forget(names)

    return after_commit


RATE_WINDOW = timedelta(minutes=1)
SUBMISSION_EVENTS = ("asset_added", "asset_merged", "asset_refused")


def admission_refusal(row: LibraryRow, body: AssetSubmission) -> tuple[str, str] | None:
    """(check, message) for the first admission check the submission fails, None if it passes."""
    checks = row.admission or {}
    bound = checks.get("max_prompt_norm")
    if bound is not None:
        norm = float(np.linalg.norm(body.prompt.array))
        if not norm <= bound:
            return "max_prompt_norm", f"the prompt's norm {norm:.4g} is above this library's bound {bound:.4g}"
    bound = checks.get("max_source_w2")
    if bound is not None:
        source = row.source_matrix()
        if source is None:
            return (
                "max_source_w2",
                "this library checks W2 to its source statistics but has none; an admin must PUT them",
            )
        w2 = float(stats_w2(body.stats(), source[-1]))
        if not w2 <= bound:
            return (
                "max_source_w2",
                f"the statistics lie {w2:.4g} (W2) from the source's, beyond this library's radius {bound:.4g}",
            )
    lo, hi = checks.get("min_uncertainty"), checks.get("max_uncertainty")
    u = float(body.uncertainty)
    if lo is not None and not u >= lo:
        return "min_uncertainty", f"uncertainty {u:.4g} is below this library's minimum {lo:.4g}"
    if hi is not None and not u <= hi:
        return "max_uncertainty", f"uncertainty {u:.4g} is above this library's maximum {hi:.4g}"
    return None


def _bridge_out(
    library: Library, stats: np.ndarray, method: BridgeMethod, encoding: Encoding, weights: WeightsShown
) -> BridgeResponse:
    try:
        answer = library.bridge(stats, method, weights)
    except ValueError as exc:  # a method this library's size does not offer (the paper's above 1,024)
        raise Unprocessable(str(exc), ("body", "method"), "bridge_method") from None
    return BridgeResponse.from_bridge(answer, encoding)


def library_out(row: LibraryRow, size: int) -> LibraryOut:
    return LibraryOut(
        name=row.name,
        **row.spec().as_dict(),
        admission=Admission.model_validate(row.admission or {}),
        size=size,
        version=row.version,
        submissions=row.submissions,
        created_at=row.created_at,
        updated_at=row.updated_at,
    )


def _insert_asset(
    session: Session,
    row: LibraryRow,
    asset: Asset,
    keep_id: bool,
    contributor: str | None,
    mixed: bool,
    now: datetime,
) -> AssetRow:
    """A new asset row at the end of the library (its id kept if asked and free). The caller holds the lock."""
    asset_id = asset.id if keep_id and session.get(AssetRow, asset.id) is None else new_asset_id()
    added = _asset_row(row, asset, asset_id, contributor, mixed, now)
    session.add(added)
    return added


def _asset_row(
    row: LibraryRow, asset: Asset, asset_id: str, contributor: str | None, mixed: bool, now: datetime
) -> AssetRow:
    """The row of a new asset at the end of the library (not yet added to the session)."""
    added = AssetRow(
        id=asset_id,
        library_id=row.id,
        seq=row.next_seq,
        uncertainty=asset.uncertainty,
        count=asset.count,
        agent_id=asset.agent_id,
        contributor=contributor,
        mixed=mixed,
        created_at=now,
        updated_at=now,
    )
    added.set_tensors(asset.prompt, asset.stats)
    row.next_seq += 1
    return added


log = logging.getLogger("assetbridge.server")


def snapshot_out(snap: SnapshotRow, library: str) -> SnapshotOut:
    return SnapshotOut(
        id=snap.id,
        library=library,
        version=snap.version,
        size=snap.size,
        submissions=snap.submissions,
        reason=snap.reason,
        actor=snap.actor,
        created_at=snap.created_at,
    )


def asset_out(row: AssetRow, tensors: bool = False, encoding: Encoding = "b64") -> AssetOut:
    out = AssetOut(
        id=row.id,
        count=row.count,
        uncertainty=row.uncertainty,
        agent_id=row.agent_id,
        created_at=row.created_at,
        updated_at=row.updated_at,
    )
    if tensors:
        mean, std = split_stats(row.stats_array())
        out.prompt = Matrix(row.prompt_array(), encoding)
        out.mean = Vector(mean, encoding)
        out.std = Vector(std, encoding)
    return out


def submission_hash(body: AssetSubmission) -> str:
    digest = hashlib.sha256()
    for array in (body.prompt.array, body.mean.array, body.std.array):
        digest.update(str(array.shape).encode())
        digest.update(array.tobytes())
    digest.update(repr((float(body.uncertainty), body.agent_id)).encode())
    return digest.hexdigest()


def _exported_source(provenance: dict[str, Any]) -> tuple[str, str, int] | None:
    """(deployment, library, version) a file was exported from, when its provenance names all three."""
    deployment, library, version = (
        _text(provenance.get("deployment")),
        _text(provenance.get("library")),
        _integer(provenance.get("version")),
    )
    return (deployment, library, version) if deployment and library and version is not None else None


def _text(value: object) -> str | None:
    return None if value is None else str(value)[:64]


def _integer(value: Any) -> int | None:
    try:
        return int(value)
    except (TypeError, ValueError):
        return None


def _hash(kind: str, payload: bytes) -> str:
    """The request hash an Idempotency-Key is bound to: the operation and its body."""
    return hashlib.sha256(kind.encode() + b"\0" + payload).hexdigest()


@dataclass(frozen=True)
class EventFilter:
    """Which events of a library to list (GET .../events): None is no filter."""

    kinds: Sequence[str] | None = None
    actor: str | None = None
    since: datetime | None = None
    after: int | None = None  # an event id
    newest_first: bool = False

    def apply(self, query: Select[EventRow]) -> Select[EventRow]:
        if self.kinds:
            query = query.where(EventRow.kind.in_(self.kinds))
        if self.actor is not None:
            query = query.where(EventRow.actor == self.actor)
        if self.since is not None:
            since = self.since if self.since.tzinfo else self.since.replace(tzinfo=UTC)  # naive: UTC
            query = query.where(EventRow.created_at >= since.astimezone(UTC))
        if self.after is not None:
            query = query.where(EventRow.id > self.after)
        return query


class LibraryService:
    def __init__(
        self,
        db: Database,
        idempotency_ttl: float = 86_400.0,
        submit_rate_per_minute: int = 600,
        snapshot_retention: int = 10,
        snapshot_budget: int = 0,
        bridge_freshness: float = 0.0,
    ) -> None:
        self.db = db
        self.bridge_freshness = bridge_freshness
        self.snapshot_retention = snapshot_retention
        self.snapshot_budget = snapshot_budget
        self.submit_rate_per_minute = submit_rate_per_minute
        # (library, key) -> when its window frees: a key refused once is refused again without a
        # database round trip until then (per process; the window itself is counted in the database)
        self._limited: dict[tuple[str, str], datetime] = {}
        self.cache = BridgeCache()
        self._commits = GroupCommit(self._commit_submissions)
        self._held: OrderedDict[int, HeldStats] = OrderedDict()  # library id -> its statistics (_take_held)
        self._held_lock = threading.Lock()
        event.listen(db.writer, "after_commit", forget_committed(self.cache))
        self.idempotency_ttl = timedelta(seconds=idempotency_ttl)
        self._deployment: str | None = None
        self.bridge_counts = insight.BridgeCounter(db)  # started and stopped by the app's lifespan
        self._loading: dict[int, threading.Lock] = {}  # library id -> its load gate (see _load_once)
        self._loading_lock = threading.Lock()
        # the console's views, per library version: (id, version, distances) -> AssetMap,
        # (id, version, cursor, limit) -> asset page JSON, (id, version) -> storage.Summary
        self._maps: Kept[AssetMap] = Kept(16)
        self._pages: Kept[bytes] = Kept(32)
        self._summaries: Kept[storage.Summary] = Kept(4)

    def deployment_id(self) -> str:
        """This deployment's stable id: made once (the first worker to ask wins), then read."""
        if self._deployment is None:
            with self.db.read() as session:
                row = session.scalars(select(DeploymentRow)).first()
            if row is None:
                try:
                    with self.db.write() as session:
                        session.add(DeploymentRow(slot=1, id=f"dep_{uuid.uuid4().hex[:20]}", created_at=utcnow()))
                except IntegrityError:
                    pass  # another worker made it first
                with self.db.read() as session:
                    row = session.scalars(select(DeploymentRow)).one()
            self._deployment = row.id
        return self._deployment

    # ---- idempotency -------------------------------------------------------------

    def _replay(self, session: Session, row: LibraryRow, key: str | None, request_hash: str) -> dict[str, Any] | None:
        """The stored answer for this Idempotency-Key, None if the key is new or its answer expired;
        422 if it came with another body. Every keyed write first sweeps the library's expired answers."""
        if not key:
            return None
        self._sweep_answers(session, row)
        previous = next(iter(storage.idempotency_answers(session, row.id, [key])), None)
        if previous is None:
            return None
        if previous.request_hash != request_hash:
            raise Unprocessable(
                "this Idempotency-Key was used with a different body",
                ("header", "Idempotency-Key"),
                "idempotency_conflict",
            )
        return previous.response

    def _sweep_answers(self, session: Session, row: LibraryRow) -> None:
        session.execute(
            delete(IdempotencyRow).where(
                IdempotencyRow.library_id == row.id, IdempotencyRow.created_at < utcnow() - self.idempotency_ttl
            )
        )

    @staticmethod
    def _remember(
        session: Session, row: LibraryRow, key: str | None, request_hash: str, response: dict[str, Any]
    ) -> None:
        if key:
            session.add(
                IdempotencyRow(
                    library_id=row.id, key=key, request_hash=request_hash, response=response, created_at=utcnow()
                )
            )

    # ---- libraries ---------------------------------------------------------------

    def create_library(self, body: LibraryCreate, actor: Principal) -> LibraryOut:
        spec = body.to_spec()
        try:
            with self.db.write() as session:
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
                storage.record_event(
                    session, row.name, "library_created", actor.key_id, spec=body.model_dump(exclude={"name"})
                )
                return library_out(row, 0)
        except IntegrityError:  # a concurrent create won the race on the unique name
            raise Conflict(f"library {body.name!r} already exists") from None

    def list_libraries(self, principal: Principal, cursor: str | None, limit: int) -> LibraryPage:
        after = storage.decode_cursor(cursor)
        with self.db.read() as session:
            query = select(LibraryRow)
            if principal.libraries is not None:
                query = query.where(LibraryRow.name.in_(sorted(principal.libraries)))
            rows, next_cursor = storage.keyset_page(session, query, LibraryRow.name, after, limit)
            sizes = storage.library_sizes(session, [r.id for r in rows])
            items = [library_out(r, sizes[r.id]) for r in rows]
        return LibraryPage(items=items, next_cursor=next_cursor)

    def get_library(self, name: str) -> LibraryOut:
        with self.db.read() as session:
            row = storage.get_library(session, name)
            return library_out(row, storage.library_size(session, row.id))

    def update_library(self, name: str, body: LibraryUpdate, actor: Principal) -> LibraryOut:
        changes = {k: getattr(body, k) for k in body.model_fields_set}
        if "admission" in changes:
            changes["admission"] = changes["admission"].model_dump(exclude_none=True) or None
            # a new limit applies at once here; other worker processes refuse until their window frees (<= 1 min)
            self._limited = {k: t for k, t in self._limited.items() if k[0] != name}
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            merges = 0
            if "k_max" in changes and changes["k_max"] < storage.library_size(session, row.id):
                self._snapshot(session, row, actor, "before_k_max")
                merges = self._shrink(session, row, changes["k_max"])
            for key, value in changes.items():
                setattr(row, key, value)
            row.touch()
            storage.record_event(
                session, name, "library_updated", actor.key_id, changes=changes, merges=merges, version=row.version
            )
            session.flush()
            return library_out(row, storage.library_size(session, row.id))

    def _shrink(self, session: Session, row: LibraryRow, k_max: int) -> int:
        """Merge nearest pairs (core.Library.set_k_max) and write the result back."""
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

    def delete_library(self, name: str, actor: Principal) -> None:
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            storage.record_event(
                session, name, "library_deleted", actor.key_id, version=row.version, submissions=row.submissions
            )
            session.info.setdefault("changed_libraries", set()).add(name)
            session.delete(row)

    def put_source_stats(self, name: str, body: SourceStats, actor: Principal) -> dict[str, Any]:
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            body.check_spec(row.spec())
            matrix = body.matrix().astype("<f4")
            row.source_stats, row.source_layers = matrix.tobytes(), matrix.shape[0]
            row.touch()
            storage.record_event(
                session, name, "source_stats_set", actor.key_id, layers=matrix.shape[0], version=row.version
            )
            return {"layers": matrix.shape[0], "library_version": row.version}

    def get_source_stats(self, name: str, encoding: Encoding) -> dict[str, Any]:
        with self.db.read() as session:
            row = storage.get_library(session, name)
            matrix = row.source_matrix()
        if matrix is None:
            raise NotFound(f"library {name!r} has no source statistics")
        return {
            "layers": [
                {"mean": Vector(mean).encode(encoding), "std": Vector(std).encode(encoding)}
                for mean, std in (split_stats(m) for m in matrix)
            ],
            "library_version": row.version,
        }

    # ---- assets ------------------------------------------------------------------

    def submit(
        self, name: str, body: AssetSubmission, idempotency_key: str | None, actor: Principal
    ) -> tuple[dict[str, Any], str | None]:
        """Returns (response JSON, action or None for a replay): one submission in its own transaction.
        The HTTP route goes through submit_async, which commits concurrent submissions together."""
        ticket = Ticket(self._submission(name, body, idempotency_key, actor))
        self._commit_submissions(name, [ticket])
        return ticket.outcome()

    async def submit_async(
        self, name: str, body: AssetSubmission, idempotency_key: str | None, actor: Principal
    ) -> tuple[dict[str, Any], str | None]:
        """submit, group-committed: concurrent submissions to one library are applied together, in
        one transaction under the library's lock (`_commit_submissions`); each is decided as if it
        came alone, in the order they queued, and answered only after the commit that holds it."""
        return await self._commits.submit(name, self._submission(name, body, idempotency_key, actor))

    def _submission(
        self, name: str, body: AssetSubmission, idempotency_key: str | None, actor: Principal
    ) -> Submission:
        if actor.role == "agent":
            self._still_limited(name, actor)
        return Submission(body, idempotency_key, submission_hash(body) if idempotency_key else "", actor)

    def _commit_submissions(self, name: str, tickets: list[Ticket]) -> None:
        """Apply queued submissions to one library in one transaction, then settle their tickets.
        If the transaction fails as a whole, each submission is tried again alone, so one that
        breaks it cannot take the others down with it."""
        try:
            outcomes = self._apply_submissions(name, [ticket.payload for ticket in tickets])
        except Exception as exc:
            if len(tickets) == 1:
                tickets[0].fail(exc)
                return
            for ticket in tickets:
                self._commit_submissions(name, [ticket])
            return
        for ticket, outcome in zip(tickets, outcomes, strict=True):
            if isinstance(outcome, BaseException):
                ticket.fail(outcome)
            else:
                ticket.resolve(outcome)

    def _apply_submissions(
        self, name: str, items: list[Submission]
    ) -> list[tuple[dict[str, Any], str | None] | Exception]:
        """Each submission's answer, or the error it gets; all written by one commit.

        The decisions and events are those of one submission at a time (core.budget.merge_target,
        core.library.merge_into; tests/server/test_parity.py): the statistics come from memory
        (HeldStats) or one read, the idempotency keys from one query, the
        rate windows from one query per key, and the new assets and events go in one INSERT each."""
        outcomes: list[tuple[dict[str, Any], str | None] | Exception] = []
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            before = row.version
            keys = [item.idempotency_key for item in items if item.idempotency_key]
            if keys:
                self._sweep_answers(session, row)
            batch = _Batch(
                spec=row.spec(),
                held=self._take_held(session, row),
                stored={answer.key: answer for answer in storage.idempotency_answers(session, row.id, keys)},
            )
            with session.no_autoflush:
                for item in items:
                    try:
                        outcomes.append(self._apply_one(session, row, batch, item))
                    except (ServiceError, SpecMismatch) as exc:  # raised before the item changed anything
                        outcomes.append(exc)
            session.flush()  # the merges into stored assets
            if batch.added:
                columns = [c.key for c in AssetRow.__table__.columns]
                session.execute(insert(AssetRow), [{c: getattr(r, c) for c in columns} for r in batch.added.values()])
            if batch.events:
                session.execute(insert(EventRow), batch.events)
            batch.held.key = (row.created_at, row.version)
        self._keep_held(row.id, batch.held)  # only after the commit: a rolled-back batch leaves nothing held
        self._carry_into_cache(row.id, before, row.version, batch.changes)
        return outcomes

    def _carry_into_cache(
        self, library_id: int, before: int, after: int, changes: list[tuple[int | None, Asset]]
    ) -> None:
        """This process's committed submissions, applied to its cached library (a copy, see
        core.Library.applied), so the next bridge needs no reload: a K = 4,096 library is 72 MB."""
        cached = self.cache.get(library_id, before)
        if cached is not None and changes and before + len(changes) == after:
            self.cache.put(library_id, cached.applied(changes))

    def _apply_one(
        self, session: Session, row: LibraryRow, batch: _Batch, item: Submission
    ) -> tuple[dict[str, Any], str | None] | Exception:
        body, actor, key = item.body, item.actor, item.idempotency_key
        body.check_spec(batch.spec)
        if key:
            replay = self._batched_replay(batch, key, item.request_hash)
            if replay is not None:
                return replay, None
        if actor.role == "agent":
            self._check_rate(session, row, actor, batch.windows)
        now = utcnow()
        refusal = admission_refusal(row, body)
        if refusal is not None:  # changes nothing but the record of the refusal, committed before the 422
            batch.event(row, "asset_refused", actor, now, check=refusal[0], agent_id=body.agent_id)
            return Unprocessable(refusal[1], ("body",), f"admission.{refusal[0]}")
        incoming = Asset(
            id=new_asset_id(),  # 122 random bits; a clash would fail the batch, whose retry draws new ids
            prompt=body.prompt.array,
            stats=body.stats(),
            uncertainty=float(body.uncertainty),
            count=1,
            agent_id=body.agent_id,
        )
        held = batch.held
        row.submissions += incoming.count
        k = merge_target(held.matrix, row.k_max, incoming.stats)
        if k is None:  # below the budget: a new asset at the end
            asset = _asset_row(row, incoming, incoming.id, actor.key_id, mixed=False, now=now)
            batch.added[asset.id] = asset
            held.append(asset.id, np.frombuffer(asset.stats, dtype="<f4"))
            batch.changes.append((None, asset.to_core()))
            action = "added"
        else:  # at the budget: averaged into the nearest asset
            asset = batch.added.get(held.ids[k]) or session.get_one(AssetRow, held.ids[k])
            merged = merge_into(asset.to_core(), incoming, batch.spec.merge_rule)
            asset.set_tensors(merged.prompt, merged.stats)
            asset.uncertainty, asset.count, asset.updated_at = merged.uncertainty, merged.count, now
            asset.mixed = True
            held.matrix[k] = np.frombuffer(asset.stats, dtype="<f4")
            batch.changes.append((k, asset.to_core()))
            action = "merged"
        version = row.touch()
        batch.event(
            row, f"asset_{action}", actor, now, asset_id=asset.id, count=asset.count, size=held.size, version=version
        )
        response = SubmitResponse(action=action, asset=asset_out(asset), library_version=version).model_dump(
            mode="json"
        )
        if key:
            self._remember(session, row, key, item.request_hash, response)
            batch.answered[key] = (item.request_hash, response)
        return response, action

    @staticmethod
    def _batched_replay(batch: _Batch, key: str, request_hash: str) -> dict[str, Any] | None:
        """_replay for a submission in a batch: the keys stored before it, and those answered earlier in it."""
        if key in batch.answered:
            stored_hash, response = batch.answered[key]
        elif key in batch.stored:
            stored_hash, response = batch.stored[key].request_hash, batch.stored[key].response
        else:
            return None
        if stored_hash != request_hash:
            raise Unprocessable(
                "this Idempotency-Key was used with a different body",
                ("header", "Idempotency-Key"),
                "idempotency_conflict",
            )
        return response

    def _take_held(self, session: Session, row: LibraryRow) -> HeldStats:
        """This library's statistics as of its current version: from memory if this process wrote
        that version last, else read. The caller owns them until _keep_held."""
        with self._held_lock:
            held = self._held.pop(row.id, None)
        if held is not None and held.key == (row.created_at, row.version):
            return held
        stored = storage.asset_stats(session, row.id)
        matrix = np.empty((max(8, len(stored)), 2 * row.dim), dtype=np.float32)
        if stored:
            matrix[: len(stored)] = np.frombuffer(b"".join(s for _, s in stored), dtype="<f4").reshape(len(stored), -1)
        return HeldStats((row.created_at, row.version), [asset_id for asset_id, _ in stored], matrix)

    def _keep_held(self, library_id: int, held: HeldStats) -> None:
        with self._held_lock:
            self._held[library_id] = held
            self._held.move_to_end(library_id)
            while len(self._held) > HELD_LIBRARIES:
                self._held.popitem(last=False)

    def limited_for(self, name: str, key_id: str) -> int | None:
        """Seconds until this key may submit to this library again, if this process has refused
        it and its window has not freed (no database access: the request gate asks this first)."""
        until = self._limited.get((name, key_id))
        if until is None:
            return None
        now = utcnow()
        if until <= now:
            self._limited.pop((name, key_id), None)
            return None
        return max(1, math.ceil((until - now).total_seconds()))

    def _still_limited(self, name: str, actor: Principal) -> None:
        wait = self.limited_for(name, actor.key_id)
        if wait is not None:
            raise RateLimited(over_limit(actor.key_id, name, wait), retry_after=wait)

    def _check_rate(self, session: Session, row: LibraryRow, actor: Principal, windows: dict[str, list[Any]]) -> None:
        """429 once this key's submissions to this library (refused ones included) in the last
        minute reach the limit; Retry-After is when the oldest of them leaves the window.
        windows holds each key's [count, oldest] for the batch: read once, then counted in memory."""
        limit = (row.admission or {}).get("submit_rate_per_minute") or self.submit_rate_per_minute
        now = utcnow()
        window = windows.get(actor.key_id)
        if window is None:
            count, oldest = session.execute(
                select(func.count(EventRow.id), func.min(EventRow.created_at)).where(
                    EventRow.library == row.name,
                    EventRow.actor == actor.key_id,
                    EventRow.kind.in_(SUBMISSION_EVENTS),
                    EventRow.created_at > now - RATE_WINDOW,
                )
            ).one()
            if oldest is not None and oldest.tzinfo is None:  # SQLite hands back naive UTC
                oldest = oldest.replace(tzinfo=now.tzinfo)
            window = windows[actor.key_id] = [count, oldest]
        count, oldest = window
        if count >= limit:
            self._limited[(row.name, actor.key_id)] = oldest + RATE_WINDOW
            if len(self._limited) > 10_000:  # forget the expired ones
                self._limited = {k: t for k, t in self._limited.items() if t > now}
            wait = max(1, math.ceil((oldest + RATE_WINDOW - now).total_seconds()))
            raise RateLimited(
                f"key {actor.key_id} made {count} submissions to {row.name!r} in the last minute; "
                f"this library allows {limit} per key per minute",
                retry_after=wait,
            )

    def list_assets(self, name: str, cursor: str | None, limit: int, tensors: bool, encoding: Encoding) -> AssetPage:
        after = storage.decode_cursor(cursor, int)
        with self.db.read() as session:
            row = storage.get_library(session, name)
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

    def asset_page_json(self, name: str, cursor: str | None, limit: int, tensors: bool, encoding: Encoding) -> bytes:
        """A page of list_assets as JSON. Metadata-only pages are kept per library version (the
        console reads all of a library's assets on every visit; a version's page never changes)."""
        if tensors:
            return self.list_assets(name, cursor, limit, tensors, encoding).model_dump_json().encode()
        with self.db.read() as session:
            row = storage.get_library(session, name)
            key = (row.id, row.version, cursor, limit)
        kept = self._pages.get(key)
        if kept is not None:
            return kept
        page = self.list_assets(name, cursor, limit, tensors, encoding)
        data = page.model_dump_json().encode()
        if page.library_version == key[1]:  # not changed in between: safe to keep under this version
            self._pages.put(key, data)
        return data

    def get_asset(self, name: str, asset_id: str, tensors: bool, encoding: Encoding) -> AssetOut:
        with self.db.read() as session:
            return asset_out(
                storage.get_asset(session, storage.get_library(session, name), asset_id), tensors, encoding
            )

    def delete_asset(self, name: str, asset_id: str, actor: Principal) -> None:
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            asset = storage.get_asset(session, row, asset_id)
            session.delete(asset)
            version = row.touch()
            storage.record_event(
                session, name, "asset_deleted", actor.key_id, asset_id=asset_id, count=asset.count, version=version
            )

    # ---- contributions -----------------------------------------------------------

    def contributions(self, name: str, key_id: str) -> Contributions:
        with self.db.read() as session:
            return self._contributions(session, storage.get_library(session, name), key_id)

    def _contributions(self, session: Session, row: LibraryRow, key_id: str) -> Contributions:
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

    def remove_contributions(self, name: str, key_id: str, actor: Principal) -> tuple[Contributions, int]:
        """Delete the assets this key added that hold nothing else; mixed ones stay. Returns
        (what is left of its contributions, how many assets were removed)."""
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            own = self._contributions(session, row, key_id).own
            if own:
                storage.delete_assets(session, own)
                version = row.touch()
                storage.record_event(
                    session, name, "contributions_removed", actor.key_id, key_id=key_id, assets=own, version=version
                )
                session.flush()
            return self._contributions(session, row, key_id), len(own)

    # ---- bridges -----------------------------------------------------------------

    def bridge(self, name: str, body: BridgeRequest) -> BridgeResponse:
        return self.answer(self.cached_library(name), body)

    def fresh_library(self, name: str) -> Library | None:
        """The cached library if its version was confirmed within the freshness window: no query."""
        return self.cache.fresh(name, self.bridge_freshness) if self.bridge_freshness > 0 else None

    def due_for_check(self, name: str) -> bool:
        """True when the cached library's confirmation is past half its freshness window: a check
        made now keeps it fresh for the bridges that follow (the bridge route makes it in the
        background, so that under load no bridge ever waits for one)."""
        return self.bridge_freshness > 0 and self.cache.age(name) >= self.bridge_freshness / 2

    def answer_batch(self, library: Library, body: BridgeBatchRequest) -> BridgeBatchResponse:
        """Every target of a batch on the one library version read."""
        body.check_spec(library.spec)
        answers = [
            _bridge_out(library, t.stats(), body.method, body.answer_encoding, body.weights) for t in body.targets
        ]
        return BridgeBatchResponse(answers=answers, library_version=library.version)

    def answer(self, library: Library, body: BridgeRequest) -> BridgeResponse:
        """The bridge of one request on a library read at some version (the answer names it)."""
        body.check_spec(library.spec)
        return _bridge_out(library, body.stats(), body.method, body.answer_encoding, body.weights)

    def cached_library(self, name: str) -> Library:
        """The library as core.Library, from the cache when its version is current.

        The hot path is one light query for (id, version); a miss loads the row
        and its assets in one read snapshot.
        """
        found = storage.library_version(self.db.read_engine, name)
        if found is None:
            raise NotFound(f"library {name!r} not found")
        library = self.cache.get(*found)
        if library is None:
            library = self._load_once(name, found)
        self.cache.confirm(name, found[0])
        return library

    def _load_once(self, name: str, found: tuple[int, int]) -> Library:
        """Load a library into the cache, once however many requests miss at the same moment (after
        a change, every bridge in flight on this worker would otherwise read the whole library);
        the hull is prepared before the waiters are let in."""
        with self._loading_lock:
            gate = self._loading.setdefault(found[0], threading.Lock())
        with gate:
            library = self.cache.get(*found)
            if library is not None:  # another request loaded it while this one waited
                return library
            with self.db.read() as session:
                row = storage.get_library(session, name)
                library = storage.load_library(session, row)
            library.hull()
            self.cache.put(row.id, library)
            return library

    # ---- sharing -----------------------------------------------------------------

    def export(self, name: str) -> bytes:
        with self.db.read() as session:
            row = storage.get_library(session, name)
            library = storage.load_library(session, row)
        provenance = {
            "library": name,
            "version": row.version,
            "submissions": row.submissions,
            "exported_at": utcnow().isoformat(),
            "deployment": self.deployment_id(),
        }
        return LibraryFile.from_library(library, provenance).encode()

    @staticmethod
    def _refuse_second_import(
        session: Session, row: LibraryRow, checksum: str, source: tuple[str, str, int] | None
    ) -> None:
        """409 (its message says "already imported") for a file, or a source version, this
        library has imported before."""
        earlier = session.scalars(
            select(ImportRow)
            .where(ImportRow.library_id == row.id, ImportRow.checksum == checksum)
            .order_by(ImportRow.id)
        ).first()
        what = f"this file (sha256 {checksum[:16]}...)"
        if earlier is None and source is not None:
            deployment, library, version = source
            earlier = session.scalars(
                select(ImportRow)
                .where(
                    ImportRow.library_id == row.id,
                    ImportRow.deployment == deployment,
                    ImportRow.exported_library == library,
                    ImportRow.exported_version == version,
                )
                .order_by(ImportRow.id)
            ).first()
            what = f"version {version} of library {library!r} of deployment {deployment}"
        if earlier is not None:
            raise Conflict(
                f"{what} was already imported into {row.name!r} at {earlier.created_at.isoformat()} by key "
                f"{earlier.actor}; importing it again would count its assets twice. Add ?force=true to import it anyway"
            )

    def import_file(
        self, name: str, data: bytes, actor: Principal, idempotency_key: str | None = None, force: bool = False
    ) -> tuple[dict[str, Any], bool]:
        """Absorb a library file once. Returns (MergeResult JSON, replayed).

        The same Idempotency-Key with the same file replays the first answer; a file this
        library has already imported (same sha256) is refused with 409 unless force."""
        checksum = hashlib.sha256(data).hexdigest()
        try:
            incoming = LibraryFile.decode(data)
        except LibraryFileError as exc:
            raise Unprocessable(str(exc), ("body",), "library_file") from None
        origin = incoming.provenance or {}
        exported_from = _text(origin.get("library"))
        if exported_from and exported_from != name and _text(origin.get("deployment")) == self.deployment_id():
            # a file of this deployment's own library is a merge by another route: the same rights
            actor.authorize("admin", exported_from)
        # A file names its source (deployment, library, version); two exports of one version are
        # the same assets under different export times, so they are one import (a re-run copy).
        source = _exported_source(origin)
        request_hash = _hash("import", (repr(source) if source else checksum).encode())
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            replay = self._replay(session, row, idempotency_key, request_hash)
            if replay is not None:
                return replay, True
            if not force:
                self._refuse_second_import(session, row, checksum, source)
            try:
                incoming.check_fits(row.spec())
            except LibraryFileError as exc:
                raise Unprocessable(str(exc), ("body",), "library_file") from None
            self._snapshot(session, row, actor, "before_import")
            tally = self._absorb(session, row, incoming.to_library().assets, actor)
            if incoming.source_stats is not None and row.source_stats is None:
                row.source_stats, row.source_layers = (
                    incoming.source_stats.astype("<f4").tobytes(),
                    incoming.source_stats.shape[0],
                )
                row.touch()
            record = ImportRow(
                library_id=row.id,
                checksum=checksum,
                deployment=_text(origin.get("deployment")),
                exported_library=_text(origin.get("library")),
                exported_version=_integer(origin.get("version")),
                actor=actor.key_id,
                created_at=utcnow(),
            )
            session.add(record)
            storage.record_event(
                session,
                name,
                "imported",
                actor.key_id,
                provenance=incoming.provenance,
                checksum=checksum,
                deployment=record.deployment,
                exported_version=record.exported_version,
                forced=bool(force),
                version=row.version,
                **tally,
            )
            response = MergeResult(library_version=row.version, **tally).model_dump(mode="json")
            self._remember(session, row, idempotency_key, request_hash, response)
            return response, False

    def merge(
        self, name: str, sources: list[str], actor: Principal, idempotency_key: str | None = None
    ) -> tuple[dict[str, Any], bool]:
        """Absorb the sources' assets. Returns (MergeResult JSON, replayed); the same Idempotency-Key
        with the same sources replays the first answer instead of merging twice."""
        unique = list(dict.fromkeys(sources))
        request_hash = _hash("merge", json.dumps(unique).encode())
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            replay = self._replay(session, row, idempotency_key, request_hash)
            if replay is not None:
                return replay, True
            spec = row.spec()
            assets: list[Asset] = []
            for source in unique:
                if source == name:
                    raise Unprocessable("a library cannot be merged into itself", ("body", "sources"))
                other = storage.get_library(session, source)
                field = spec.mismatch(other.spec())
                if field is not None:
                    raise Unprocessable(
                        f"library {source!r} has {field} {getattr(other, field)!r}, {name!r} has {getattr(spec, field)!r}",
                        ("body", "sources"),
                    )
                assets.extend(r.to_core() for r in storage.asset_rows(session, other.id))
            self._snapshot(session, row, actor, "before_merge")
            tally = self._absorb(session, row, assets, actor)
            storage.record_event(
                session, name, "merged_from", actor.key_id, sources=unique, version=row.version, **tally
            )
            response = MergeResult(library_version=row.version, **tally).model_dump(mode="json")
            self._remember(session, row, idempotency_key, request_hash, response)
            return response, False

    def _absorb(self, session: Session, row: LibraryRow, assets: list[Asset], actor: Principal) -> dict[str, int]:
        """Submit assets heaviest first (stable), each carrying its count, under row's budget.

        The decisions and events of _apply_one one asset at a time (core.budget.merge_target,
        core.library.merge_into; tests/server/test_parity.py), made in one pass: the statistics
        are read once and kept current in memory, ids are checked in one query, and the new
        assets and the events are written by one bulk INSERT each. An import of K assets costs
        O(K) row writes, not K reads of the library."""
        incoming = heaviest_first(assets)
        stored = storage.asset_stats(session, row.id)
        ids = [asset_id for asset_id, _ in stored]
        matrix = np.empty((len(stored) + len(incoming), 2 * row.dim), dtype=np.float32)
        if stored:
            matrix[: len(stored)] = np.frombuffer(b"".join(s for _, s in stored), dtype="<f4").reshape(len(stored), -1)
        size = len(stored)
        taken = storage.taken_asset_ids(session, [a.id for a in incoming])
        added_here: dict[str, AssetRow] = {}  # new rows, kept out of the session until the bulk insert
        events: list[dict[str, Any]] = []
        rule = row.spec().merge_rule
        tally = {"added": 0, "merged": 0}
        with session.no_autoflush:
            for asset in incoming:
                now = utcnow()
                row.submissions += asset.count
                k = merge_target(matrix[:size], row.k_max, asset.stats)
                if k is None:
                    target = _asset_row(
                        row, asset, asset.id if asset.id not in taken else new_asset_id(), actor.key_id, False, now
                    )
                    taken.add(target.id)
                    added_here[target.id] = target
                    ids.append(target.id)
                    matrix[size] = target.stats_array()
                    size += 1
                    action = "added"
                else:
                    target = added_here.get(ids[k]) or session.get_one(AssetRow, ids[k])
                    merged = merge_into(target.to_core(), asset, rule)
                    target.set_tensors(merged.prompt, merged.stats)
                    target.uncertainty, target.count, target.updated_at = merged.uncertainty, merged.count, now
                    target.mixed = True
                    matrix[k] = target.stats_array()
                    action = "merged"
                detail = {"asset_id": target.id, "count": target.count, "size": size, "version": row.touch()}
                events.append(
                    {
                        "library": row.name,
                        "kind": f"asset_{action}",
                        "actor": actor.key_id,
                        "detail": detail,
                        "asset_id": target.id,
                        "created_at": now,
                    }
                )
                tally[action] += 1
        session.flush()  # the merges into stored assets
        if added_here:
            columns = [c.key for c in AssetRow.__table__.columns]
            session.execute(insert(AssetRow), [{c: getattr(r, c) for c in columns} for r in added_here.values()])
        if events:
            session.execute(insert(EventRow), events)
        return tally

    # ---- the console's views (server/insight.py) -------------------------------------

    def asset_map(self, name: str, distances: bool) -> AssetMap:
        """The map of the library's current version (kept for the last few drawn)."""
        with self.db.read() as session:
            row = storage.get_library(session, name)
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
        with self.db.read() as session:
            library_row = storage.get_library(session, name)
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
            self.bridge_counts.flush()  # this worker's latest bridges; other workers' within a few seconds
        except Exception:  # the database may be down: the query below says so
            pass
        with self.db.read() as session:
            storage.get_library(session, name)
            return insight.activity(session, name, since or now - timedelta(days=1), bucket_seconds, now)

    # ---- snapshots ---------------------------------------------------------------

    def _snapshot(self, session: Session, row: LibraryRow, actor: Principal, reason: str) -> SnapshotRow | None:
        """Keep a copy of the library as it is now (the caller holds its lock). Automatic ones
        (any reason but manual) are kept under the retention; none are taken when it is 0."""
        if reason != "manual" and self.snapshot_retention == 0:
            return None
        rows = storage.asset_rows(session, row.id)
        library = Library(
            spec=row.spec(),
            assets=[r.to_core() for r in rows],
            source_stats=row.source_matrix(),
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
            settings={
                "k_max": row.k_max,
                "lam": row.lam,
                "tau": row.tau,
                "merge_rule": row.merge_rule,
                "admission": row.admission,
            },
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
                .offset(self.snapshot_retention)
            ).all()
            if automatic:
                session.execute(delete(SnapshotRow).where(SnapshotRow.id.in_(automatic)))
        storage.record_event(
            session, row.name, "snapshot_taken", actor.key_id, snapshot=snap.id, reason=reason, version=row.version
        )
        return snap

    def _make_room(self, session: Session, row: LibraryRow, size: int, reason: str) -> bool:
        """Whether a snapshot of `size` bytes fits the library's snapshot budget, deleting its oldest
        automatic snapshots as far as that makes it fit. One that cannot fit: a manual snapshot is
        refused (409, nothing deleted); an automatic one is not taken (False; logged)."""
        if not self.snapshot_budget:
            return True
        kept = session.execute(
            select(SnapshotRow.id, SnapshotRow.reason, func.length(SnapshotRow.data))
            .where(SnapshotRow.library_id == row.id)
            .order_by(SnapshotRow.created_at, SnapshotRow.id)
        ).all()
        used = sum(int(n) for _, _, n in kept)
        freed, dropped = 0, []
        for snapshot_id, kind, n in kept:
            if used - freed + size <= self.snapshot_budget:
                break
            if kind != "manual":
                freed += int(n)
                dropped.append(snapshot_id)
        if used - freed + size > self.snapshot_budget:
            message = (
                f"a snapshot of library {row.name!r} takes {size} bytes, and its manual snapshots already take "
                f"{used - sum(int(n) for _, k, n in kept if k != 'manual')} of its {self.snapshot_budget} "
                "(ASSETBRIDGE_SNAPSHOT_BUDGET_BYTES); delete some first"
            )
            if reason == "manual":
                raise Conflict(message)
            log.warning("no %s snapshot taken: %s", reason, message)
            return False
        if dropped:
            session.execute(delete(SnapshotRow).where(SnapshotRow.id.in_(dropped)))
        return True

    def create_snapshot(self, name: str, actor: Principal) -> SnapshotOut:
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            return snapshot_out(self._snapshot(session, row, actor, "manual"), name)  # type: ignore[arg-type]

    def list_snapshots(self, name: str) -> list[SnapshotOut]:
        with self.db.read() as session:
            row = storage.get_library(session, name)
            query = select(SnapshotRow).where(SnapshotRow.library_id == row.id)
            snaps = session.scalars(query.order_by(SnapshotRow.created_at.desc(), SnapshotRow.id)).all()
            return [snapshot_out(s, name) for s in snaps]

    def get_snapshot(self, name: str, snapshot_id: str) -> SnapshotOut:
        with self.db.read() as session:
            return snapshot_out(self._find_snapshot(session, storage.get_library(session, name), snapshot_id), name)

    def _find_snapshot(self, session: Session, row: LibraryRow, snapshot_id: str) -> SnapshotRow:
        snap = session.get(SnapshotRow, snapshot_id)
        if snap is None or snap.library_id != row.id:
            raise NotFound(f"snapshot {snapshot_id!r} not found in library {row.name!r}")
        return snap

    def delete_snapshot(self, name: str, snapshot_id: str, actor: Principal) -> None:
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            session.delete(self._find_snapshot(session, row, snapshot_id))
            storage.record_event(session, name, "snapshot_deleted", actor.key_id, snapshot=snapshot_id)

    def restore_snapshot(self, name: str, snapshot_id: str, actor: Principal) -> LibraryOut:
        """Replace the library's assets, source statistics and settings by the snapshot's, in one
        transaction under the library's lock; the version moves forward. The state it replaces is
        kept as a before_restore snapshot (under the retention), so a restore can be undone."""
        with self.db.write() as session:
            row = storage.get_library(session, name, lock=True)
            snap = self._find_snapshot(session, row, snapshot_id)
            # read it all first: the before_restore snapshot's retention may drop this very one
            saved, contributors, settings = LibraryFile.decode(snap.data), dict(snap.contributors), dict(snap.settings)
            taken = {"snapshot": snap.id, "snapshot_version": snap.version}
            submissions, size = snap.submissions, snap.size
            self._snapshot(session, row, actor, "before_restore")
            storage.delete_assets(session, [r.id for r in storage.asset_rows(session, row.id)])
            session.flush()
            now = utcnow()
            for asset in saved.to_library().assets:
                contributor, mixed = contributors.get(asset.id, [None, False])
                _insert_asset(session, row, asset, True, contributor, mixed=bool(mixed), now=now)
            for setting in ("k_max", "lam", "tau", "merge_rule", "admission"):
                setattr(row, setting, settings.get(setting))
            source = saved.source_stats
            row.source_stats = None if source is None else source.astype("<f4").tobytes()
            row.source_layers = None if source is None else source.shape[0]
            row.submissions = submissions
            version = row.touch()
            storage.record_event(session, name, "restored", actor.key_id, version=version, **taken)
            session.flush()
            return library_out(row, size)

    # ---- events ------------------------------------------------------------------

    def events(self, name: str, cursor: str | None, limit: int, where: EventFilter | None = None) -> EventPage:
        after = storage.decode_cursor(cursor, int)
        with self.db.read() as session:
            query = select(EventRow).where(EventRow.library == name)
            if where is not None:
                query = where.apply(query)
            descending = where is not None and where.newest_first
            rows, next_cursor = storage.keyset_page(session, query, EventRow.id, after, limit, descending)
            if (
                not rows
                and after is None
                and session.scalars(select(LibraryRow.id).where(LibraryRow.name == name)).first() is None
            ):
                raise NotFound(f"library {name!r} has no events and does not exist")
        return EventPage(items=[insight.event_out(r) for r in rows], next_cursor=next_cursor)

    # ---- keys --------------------------------------------------------------------
    # A key only ever manages keys within its own role and scope (auth.Principal.covers).

    def create_key(self, body: KeyCreate) -> KeyCreated:
        with self.db.write() as session:
            row, secret = create_key(session, body.role, body.libraries)
            return KeyCreated(**key_out(row).model_dump(), key=secret)

    def list_keys(self, actor: Principal) -> list[KeyOut]:
        """The keys this caller may manage, oldest first."""
        with self.db.read() as session:
            rows = session.scalars(select(ApiKeyRow).order_by(ApiKeyRow.created_at))
            return [key_out(r) for r in rows if actor.covers(r.role, r.libraries)]  # type: ignore[arg-type]

    def revoke_key(self, key_id: str, actor: Principal) -> None:
        with self.db.write() as session:
            row = session.get(ApiKeyRow, key_id)
            if row is None or not actor.covers(row.role, row.libraries):  # type: ignore[arg-type]
                raise NotFound(f"key {key_id!r} not found")  # a key outside the caller's scope is not revealed
            session.delete(row)

    # ---- health ------------------------------------------------------------------

    def ping(self) -> None:
        """One round trip to the database; raises (a 503 upstream) while it does not answer."""
        with self.db.read() as session:
            session.execute(text("select 1"))

    def library_sizes(self) -> dict[str, int]:
        """Assets per library, by name (the /metrics gauge)."""
        with self.db.read() as session:
            rows = session.execute(
                select(LibraryRow.name, func.count(AssetRow.id))
                .outerjoin(AssetRow, AssetRow.library_id == LibraryRow.id)
                .group_by(LibraryRow.name)
            )
            return {name: n for name, n in rows}


def key_out(row: ApiKeyRow) -> KeyOut:
    return KeyOut(id=row.id, role=row.role, libraries=row.libraries, created_at=row.created_at)

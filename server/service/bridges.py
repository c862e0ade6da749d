"""Bridges and their freshness: every rule about which library version a bridge is answered on.

A bridge is answered on a core.Library held in this process, valid for one version of its library:

- **The cache.** Libraries by id, each valid for the version it holds (least recently used evicted).
- **Confirmation.** A bridge asks the database for the library's (id, version), one light query,
  unless that version was confirmed less than BRIDGE_FRESHNESS_SECONDS ago; within the window it
  needs no query at all, so the route answers without leaving the event loop.
- **Invalidation at commit.** A commit of this process that changed or deleted a library (any
  LibraryRow it flushed) takes the library's confirmation away, so this process reads its own writes;
  other processes see them within the window. A check that was in flight across such a commit
  does not confirm what it read.
- **One check at a time.** However many bridges need a library's check at once (from the event
  loop or from threads), one of them makes it and loads the library if its version is not cached;
  the others wait for that one (`_flight`: one Future per library name under one lock).
  `ahead` starts the check before the window runs out, so under steady load no bridge waits.
- **Where the solve runs.** A small library's solve is cheaper on the event loop than a thread
  hand-off; a large one's would hold up every other request of the worker (INLINE_SOLVE_MAX_K).
- **Carrying writes forward.** This process's committed submissions are applied to its cached
  copy (core.Library.applied), so the next bridge after a submission needs no reload.
"""

from __future__ import annotations

import asyncio
import itertools
import threading
import time
from collections import OrderedDict
from collections.abc import Callable, Iterable
from concurrent.futures import Future
from typing import Any, TypeVar

import numpy as np
from sqlalchemy import event
from sqlalchemy.orm import Session
from starlette.concurrency import run_in_threadpool

from assetbridge.core import Asset, BridgeMethod, Library, WeightsShown
from assetbridge.schemas import BridgeBatchRequest, BridgeBatchResponse, BridgeRequest, BridgeResponse, Encoding

from .. import insight, storage
from ..errors import NotFound, Unprocessable
from ..models import LibraryRow
from .base import Context

INLINE_SOLVE_MAX_K = 128  # libraries up to this size are solved on the event loop (core.hull.FULL_SOLVE_MAX_K)
CACHED_LIBRARIES = 256
T = TypeVar("T")


def _solve(
    library: Library, stats: np.ndarray, method: BridgeMethod, encoding: Encoding, weights: WeightsShown
) -> BridgeResponse:
    try:
        answer = library.bridge(stats, method, weights)
    except ValueError as exc:  # a method this library's size does not offer (the paper's above 1,024)
        raise Unprocessable(str(exc), ("body", "method"), "bridge_method") from None
    return BridgeResponse.from_bridge(answer, encoding)


def answer(library: Library, body: BridgeRequest) -> BridgeResponse:
    """The bridge of one request on a library read at some version (the answer names it)."""
    body.check_spec(library.spec)
    return _solve(library, body.stats(), body.method, body.answer_encoding, body.weights)


def answer_batch(library: Library, body: BridgeBatchRequest) -> BridgeBatchResponse:
    """Every target of a batch on the one library version read."""
    body.check_spec(library.spec)
    answers = [_solve(library, t.stats(), body.method, body.answer_encoding, body.weights) for t in body.targets]
    return BridgeBatchResponse(answers=answers, library_version=library.version)


def _consumed(future: asyncio.Future[Any]) -> None:
    """A check nobody waits for any more (made ahead, or its caller went away): a failure (library
    deleted, database down) is left to the next bridge that needs the check, which reports it."""
    if not future.cancelled():
        future.exception()


class Bridges:
    """This process's libraries for bridging, their confirmations and their checks in flight."""

    def __init__(self, ctx: Context, capacity: int = CACHED_LIBRARIES) -> None:
        self.ctx = ctx
        self.freshness = ctx.settings.bridge_freshness
        self.capacity = capacity
        self.counts = insight.BridgeCounter(ctx.db)  # bridges per library and minute (the console's activity)
        self._lock = threading.Lock()  # guards everything below
        self._libraries: OrderedDict[int, Library] = OrderedDict()  # library id -> its latest version read
        self._confirmed: dict[str, tuple[int, float]] = {}  # name -> (library id, monotonic time)
        self._flights: dict[str, tuple[Future[Library], int]] = {}  # name -> (its check, when it started)
        self._forgotten: dict[str, int] = {}  # name -> when a commit last changed it (a tick of _clock)
        self._clock = itertools.count(1)
        self._tasks: set[asyncio.Future[None]] = set()  # checks run ahead: strong references
        event.listen(ctx.db.writer, "after_flush", _note_changed_libraries)
        event.listen(ctx.db.writer, "after_commit", self._after_commit)

    # ---- answering -------------------------------------------------------------------

    def bridge(self, name: str, body: BridgeRequest) -> BridgeResponse:
        """One bridge on the library's current version (always checked: one query)."""
        result = answer(self.library(name), body)
        self.counts.count(name)
        return result

    async def bridge_async(self, name: str, body: BridgeRequest, cached_only: bool = False) -> BridgeResponse | None:
        """The bridge route's one call. cached_only: answer only from a version confirmed within
        the freshness window (None otherwise), so the answer needs no database."""
        library = self.fresh(name) if cached_only else await self.library_async(name)
        if library is None:
            return None
        self.ahead(name)
        result = await _off_loop_if(library.size > INLINE_SOLVE_MAX_K, answer, library, body)
        self.counts.count(name)
        return result

    async def bridges_async(self, name: str, body: BridgeBatchRequest) -> BridgeBatchResponse:
        """Up to MAX_BATCH targets on one library version."""
        library = await self.library_async(name)
        work = library.size * len(body.targets)
        result = await _off_loop_if(work > INLINE_SOLVE_MAX_K, answer_batch, library, body)
        self.counts.count(name, len(result.answers))
        return result

    # ---- which version -----------------------------------------------------------------

    def fresh(self, name: str) -> Library | None:
        """The cached library if its version was confirmed within the freshness window: no query."""
        if self.freshness <= 0:
            return None
        with self._lock:
            confirmed = self._confirmed.get(name)
            if confirmed is None or time.monotonic() - confirmed[1] >= self.freshness:
                return None
            return self._libraries.get(confirmed[0])

    def due_for_check(self, name: str) -> bool:
        """True when the library's confirmation is past half its freshness window: a check made
        now keeps it fresh for the bridges that follow."""
        if self.freshness <= 0:
            return False
        with self._lock:
            confirmed = self._confirmed.get(name)
        return confirmed is None or time.monotonic() - confirmed[1] >= self.freshness / 2

    def library(self, name: str) -> Library:
        """The library at its current version: one query for (id, version), and a read of the whole
        library only when that version is not cached. Shared with any check already in flight."""
        flight, started, mine = self._flight(name)
        if mine:
            self._fly(name, flight, started)
        return flight.result()

    async def library_async(self, name: str) -> Library:
        """`library` for the event loop: fresh, or the check made off the loop (a hung database
        must not stall the worker)."""
        library = self.fresh(name)
        if library is not None:
            return library
        flight, started, mine = self._flight(name)
        if mine:
            self._launch(name, flight, started)
        waiting = asyncio.wrap_future(flight)
        waiting.add_done_callback(_consumed)
        return await asyncio.shield(waiting)  # a request that goes away does not cancel the others' check

    def ahead(self, name: str) -> None:
        """Start a check in the background when the confirmation is due and none is in flight."""
        if self.freshness <= 0:
            return
        with self._lock:  # one acquisition on the hot path: no check in flight, and the confirmation due
            if name in self._flights:
                return
            confirmed = self._confirmed.get(name)
            due = confirmed is None or time.monotonic() - confirmed[1] >= self.freshness / 2
        if due:
            flight, started, mine = self._flight(name)
            if mine:
                self._launch(name, flight, started)

    def _flight(self, name: str) -> tuple[Future[Library], int, bool]:
        """The check in flight for this name, or a new one for the caller to make (mine=True)."""
        with self._lock:
            found = self._flights.get(name)
            if found is not None:
                return found[0], found[1], False
            flight: Future[Library] = Future()
            flight.set_running_or_notify_cancel()  # running: no waiter can cancel it for the others
            started = next(self._clock)
            self._flights[name] = (flight, started)
        return flight, started, True

    def _launch(self, name: str, flight: Future[Library], started: int) -> None:
        task = asyncio.ensure_future(run_in_threadpool(self._fly, name, flight, started))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    def _fly(self, name: str, flight: Future[Library], started: int) -> None:
        try:
            flight.set_result(self._check(name, started))
        except Exception as exc:  # noqa: BLE001 - every waiter gets it
            flight.set_exception(exc)
        finally:
            with self._lock:
                if self._flights.get(name, (None,))[0] is flight:
                    del self._flights[name]

    def _check(self, name: str, started: int) -> Library:
        found = storage.library_version(self.ctx.db.read_engine, name)
        if found is None:
            raise NotFound(f"library {name!r} not found")
        library_id, library = found[0], self.cached(*found)
        if library is None:
            with self.ctx.db.read() as session:
                row = storage.get_library(session, name)
                library, library_id = storage.load_library(session, row), row.id
            library.hull()  # prepared before the waiters are let in
            self._put(library_id, library)
        with self._lock:  # confirmed only if no commit of this process changed it since the check began
            if self._forgotten.get(name, 0) < started:
                self._confirmed[name] = (library_id, time.monotonic())
                if len(self._confirmed) > 4 * self.capacity:
                    self._confirmed.clear()
        return library

    # ---- the cache ---------------------------------------------------------------------

    def cached(self, library_id: int, version: int) -> Library | None:
        with self._lock:
            library = self._libraries.get(library_id)
            if library is None or library.version != version:
                return None
            self._libraries.move_to_end(library_id)
            return library

    def _put(self, library_id: int, library: Library) -> None:
        with self._lock:
            self._libraries[library_id] = library
            self._libraries.move_to_end(library_id)
            while len(self._libraries) > self.capacity:
                self._libraries.popitem(last=False)

    def carry(self, library_id: int, before: int, after: int, changes: list[tuple[int | None, Asset]]) -> None:
        """This process's committed submissions, applied to its cached library (a copy, see
        core.Library.applied), so the next bridge needs no reload: a K = 4,096 library is 72 MB."""
        cached = self.cached(library_id, before)
        if cached is not None and changes and before + len(changes) == after:
            self._put(library_id, cached.applied(changes))

    def forget(self, names: Iterable[str]) -> None:
        """These libraries changed: no confirmation stands, and no check in flight confirms."""
        with self._lock:
            now = next(self._clock)
            for name in names:
                self._confirmed.pop(name, None)
                self._flights.pop(name, None)  # later bridges start a check of their own
                self._forgotten[name] = now
            if len(self._forgotten) > 4 * self.capacity:  # only those newer than every check in flight matter
                oldest = min((started for _, started in self._flights.values()), default=now)
                self._forgotten = {n: t for n, t in self._forgotten.items() if t >= oldest}

    def _after_commit(self, session: Session) -> None:
        names = session.info.pop(CHANGED, None)
        if names:
            self.forget(names)


CHANGED = "assetbridge.changed_libraries"


def _note_changed_libraries(session: Session, _context: object) -> None:
    """After each flush of a write: the libraries it created, changed or deleted, for the commit."""
    names = {o.name for o in (*session.new, *session.dirty, *session.deleted) if isinstance(o, LibraryRow)}
    if names:
        session.info.setdefault(CHANGED, set()).update(names)


async def _off_loop_if(away: bool, solve: Callable[..., T], *args: Any) -> T:
    """solve(*args) here, or in a worker thread when it is long enough to hold up the event loop."""
    return await run_in_threadpool(solve, *args) if away else solve(*args)

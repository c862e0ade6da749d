"""Group commit: concurrent writes to one key applied together, in one transaction.

A request queues its item under a key (a library's name) on the event loop and awaits it. The
first item to find no batch running for its key starts one drain for that key: it takes up to
`max_batch` queued items in order, hands them to `apply(key, tickets)` in a worker thread (which
commits them in one transaction and settles every ticket), answers them, and goes on while more
have queued meanwhile. So at most one batch per key runs at a time, a burst of N writers costs a
few commits instead of N, no request is answered before the commit that holds its write, and the
waiting costs no thread: only the batch itself leaves the event loop.
"""

from __future__ import annotations

import asyncio
from collections import deque
from collections.abc import Callable
from typing import Any

from starlette.concurrency import run_in_threadpool


class Ticket:
    """One queued item and, once its batch has committed, its result or its error. apply (in a
    worker thread) settles it; the drain then answers its waiter on the event loop."""

    __slots__ = ("payload", "_result", "_error", "_settled", "_waiter")

    def __init__(self, payload: Any, waiter: asyncio.Future[Any] | None = None) -> None:
        self.payload = payload
        self._result: Any = None
        self._error: BaseException | None = None
        self._settled = False
        self._waiter = waiter

    @property
    def settled(self) -> bool:
        return self._settled

    def resolve(self, result: Any) -> None:
        self._result, self._error, self._settled = result, None, True

    def fail(self, error: BaseException) -> None:
        self._result, self._error, self._settled = None, error, True

    def outcome(self) -> Any:
        if self._error is not None:
            raise self._error
        return self._result

    def _answer(self) -> None:
        waiter = self._waiter
        if waiter is None or waiter.done():  # the caller went away: its write stands, nobody to tell
            return
        if not self._settled:  # its batch was cancelled (the server is stopping): it may or may not have landed
            waiter.set_exception(RuntimeError("group commit: the server stopped while this item was being applied"))
        elif self._error is not None:
            waiter.set_exception(self._error)
        else:
            waiter.set_result(self._result)


class GroupCommit:
    """Per (event loop, key): the items waiting and at most one drain applying them."""

    def __init__(self, apply: Callable[[str, list[Ticket]], None], max_batch: int = 64) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {max_batch}")
        self.apply = apply
        self.max_batch = max_batch
        self._queues: dict[tuple[int, str], deque[Ticket]] = {}  # present exactly while its drain runs
        self._drains: set[asyncio.Task[None]] = set()  # strong references: the loop keeps only weak ones
        self.batches = 0  # how many batches were applied, and how many items (tests, benchmarks)
        self.items = 0

    async def submit(self, key: str, payload: Any) -> Any:
        """Queue payload under key and wait for the commit that holds it; its result, or raise its error."""
        loop = asyncio.get_running_loop()
        ticket = Ticket(payload, loop.create_future())
        slot = (id(loop), key)
        queue = self._queues.get(slot)
        if queue is None:
            queue = self._queues[slot] = deque()
            drain = loop.create_task(self._drain(slot, queue))
            self._drains.add(drain)
            drain.add_done_callback(self._drains.discard)
        queue.append(ticket)
        assert ticket._waiter is not None
        return await ticket._waiter

    async def _drain(self, slot: tuple[int, str], queue: deque[Ticket]) -> None:
        try:
            while queue:
                batch = [queue.popleft() for _ in range(min(len(queue), self.max_batch))]
                try:
                    await run_in_threadpool(self._apply, slot[1], batch)
                finally:
                    self.batches += 1
                    self.items += len(batch)
                    for ticket in batch:
                        ticket._answer()
        finally:
            del self._queues[slot]  # no await since the loop's last check: nothing queued in between
            for ticket in queue:  # only if the drain itself was cancelled (the loop is closing)
                ticket._answer()

    def _apply(self, key: str, batch: list[Ticket]) -> None:
        try:
            self.apply(key, batch)
        except BaseException as exc:  # apply broke before settling all: the rest get its error
            for ticket in batch:
                if not ticket.settled:
                    ticket.fail(exc)
        for ticket in batch:
            if not ticket.settled:
                ticket.fail(RuntimeError("group commit: apply returned without settling this item"))

"""Group commit: concurrent writes to one key applied together, in one transaction.

A caller queues its item under a key (a library's name) and waits. The first caller to find
no batch running for that key leads: it takes up to `max_batch` queued items (its own first)
and hands them to `apply(key, tickets)`, which commits them in one transaction and then
resolves or fails every ticket. If more items queued meanwhile, the leader passes the lead to
the oldest of them and returns its own answer. So at most one thread writes a key at a time,
a burst of N writers costs a few commits instead of N, and no caller is answered before the
commit that holds its write.
"""

from __future__ import annotations

import threading
from collections import deque
from collections.abc import Callable
from typing import Any


class Ticket:
    """One queued item and, once its batch has committed, its result or its error."""

    __slots__ = ("payload", "_result", "_error", "_settled", "_wake")

    def __init__(self, payload: Any) -> None:
        self.payload = payload
        self._result: Any = None
        self._error: BaseException | None = None
        self._settled = False
        self._wake = threading.Event()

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


class GroupCommit:
    """Per key, a queue of waiting items and at most one batch being applied."""

    def __init__(self, apply: Callable[[str, list[Ticket]], None], max_batch: int = 64) -> None:
        if max_batch < 1:
            raise ValueError(f"max_batch must be at least 1, got {max_batch}")
        self.apply = apply
        self.max_batch = max_batch
        self._lock = threading.Lock()
        self._queues: dict[str, deque[Ticket]] = {}  # a key has a queue exactly while a batch of it runs
        self.batches = 0  # how many batches were applied (for tests and the metrics)
        self.items = 0

    def submit(self, key: str, payload: Any) -> Any:
        """Queue payload under key, wait for the commit that holds it; its result, or raise its error."""
        ticket = Ticket(payload)
        with self._lock:
            queue = self._queues.get(key)
            leading = queue is None
            if queue is None:
                queue = self._queues[key] = deque()
            queue.append(ticket)
        if not leading:
            ticket._wake.wait()
            if ticket.settled:
                return ticket.outcome()
            # else the previous leader handed this thread the lead; its ticket heads the queue
        self._lead(key, queue)
        return ticket.outcome()

    def _lead(self, key: str, queue: deque[Ticket]) -> None:
        with self._lock:
            batch = [queue.popleft() for _ in range(min(len(queue), self.max_batch))]
        try:
            self.apply(key, batch)
        except BaseException as exc:  # apply broke before settling all: the rest get its error
            for ticket in batch:
                if not ticket.settled:
                    ticket.fail(exc)
        finally:
            for ticket in batch:
                if not ticket.settled:
                    ticket.fail(RuntimeError("group commit: apply returned without settling this item"))
            with self._lock:
                self.batches += 1
                self.items += len(batch)
                successor = queue[0] if queue else None
                if successor is None:
                    del self._queues[key]
            for ticket in batch:
                ticket._wake.set()
            if successor is not None:
                successor._wake.set()  # not settled: it wakes as the next leader

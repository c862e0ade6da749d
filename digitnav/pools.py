"""Process pools for the benchmarks' long runs, which stop their workers when the run is stopped,
and the runner both benchmarks' tasks go through (TaskRunner: a pool, a resumable cache).

A spawned worker outlives its parent killed by SIGTERM (`kill`, a scheduler's stop) until its
current task ends, which for a benchmark task can be an hour. `worker_pool` turns SIGTERM into
SystemExit while the pool is open, so the pool's own exit terminates the workers.
"""

from __future__ import annotations

import json
import multiprocessing as mp
import signal
import sys
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from functools import partial
from multiprocessing.pool import Pool
from pathlib import Path
from typing import Any

Task = tuple[str, tuple[Any, ...]]  # a function of a benchmark's module, by name, and its arguments
Row = dict[str, Any]  # a task's result: JSON


@contextmanager
def worker_pool(workers: int) -> Iterator[Pool]:
    """A spawn-context Pool of `workers` processes; SIGTERM ends them with the parent."""
    main = threading.current_thread() is threading.main_thread()
    previous = signal.signal(signal.SIGTERM, lambda *_: sys.exit(143)) if main else None
    try:
        with mp.get_context("spawn").Pool(workers) as pool:
            yield pool
    finally:
        if main:  # None: a handler not set from Python; the default stands in for it
            signal.signal(signal.SIGTERM, signal.SIG_DFL if previous is None else previous)


def _keyed(call: Callable[[Task], Row], task: Task) -> tuple[Task, Row]:
    """(task, its result): a pool's results arrive as they finish, each naming its task."""
    return task, call(task)


def forget_cached(cache: Path, keys: set[str]) -> None:
    """Drop the results of the given task keys from a TaskRunner cache (a --rerun must run them even where
    an earlier invocation of the same settings left them there)."""
    if cache.exists() and keys:
        kept = [line for line in cache.read_text().splitlines() if json.loads(line).get("key") not in keys]
        cache.write_text("".join(line + "\n" for line in kept))


class TaskRunner:
    """A benchmark's tasks, run in a pool of spawned workers (in this process for one worker or one
    task), each result kept in a JSONL cache as it finishes, so an interrupted run resumes from
    there: a task whose key the cache holds is not run again. `key` must name everything a result
    depends on (the task's arguments, the run's configuration, the protocol's families).

    tally receives how many tasks came from the cache and how many ran now; progress is called
    with each task that ran. Both benchmarks (digitnav/bench.py, babyai/bench.py) run through this.
    """

    def __init__(
        self,
        call: Callable[[Task], Row],
        key: Callable[[Task], str],
        workers: int,
        cache: Path | None = None,
        progress: Callable[[Task], object] | None = None,
        tally: dict[str, int] | None = None,
    ) -> None:
        self.call, self.key, self.workers, self.cache, self.progress = call, key, workers, cache, progress
        self.tally = tally if tally is not None else {}
        self.tally.update(cached=0, ran=0)
        self.done: dict[str, Row] = {}
        if cache is not None and cache.exists():
            for line in cache.read_text().splitlines():
                entry = json.loads(line)
                if isinstance(entry, dict) and "key" in entry and "result" in entry:  # older formats: run again
                    self.done[entry["key"]] = entry["result"]

    def run(self, tasks: list[Task]) -> list[Row]:
        """Each task's result, in the order of tasks."""
        todo = list({self.key(t): t for t in tasks if self.key(t) not in self.done}.values())  # each once
        self.tally["cached"] += sum(self.key(t) in self.done for t in tasks)
        self.tally["ran"] += len(todo)
        if self.workers > 1 and len(todo) > 1:
            # spawn, not fork (a forked child inherits locks held by threads it does not have, such
            # as torch's pools', and can hang on its first torch call); SIGTERM ends the workers too
            with worker_pool(self.workers) as pool:
                self._keep(pool.imap_unordered(partial(_keyed, self.call), todo))
        else:
            self._keep(_keyed(self.call, t) for t in todo)
        return [self.done[self.key(t)] for t in tasks]

    def _keep(self, results: Iterable[tuple[Task, Row]]) -> None:
        for task, result in results:
            key = self.key(task)
            self.done[key] = result
            if self.cache is not None:
                with self.cache.open("a") as f:
                    f.write(json.dumps({"key": key, "result": result}) + "\n")
            if self.progress is not None:
                self.progress(task)

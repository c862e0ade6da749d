"""Process pools for the benchmarks' long runs, which stop their workers when the run is stopped.

A spawned worker outlives its parent killed by SIGTERM (`kill`, a scheduler's stop) until its
current task ends, which for a benchmark task can be an hour. `worker_pool` turns SIGTERM into
SystemExit while the pool is open, so the pool's own exit terminates the workers.
"""

from __future__ import annotations

import multiprocessing as mp
import signal
import sys
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from multiprocessing.pool import Pool
from typing import Any

Task = tuple[str, tuple[Any, ...]]  # a function of a benchmark's module, by name, and its arguments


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

"""digitnav.pools.worker_pool: a benchmark run stopped by SIGTERM takes its workers with it."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

SCRIPT = """
import sys, time
from assetbridge.digitnav.pools import worker_pool
with worker_pool(2) as pool:
    pool.map(time.sleep, [0, 0])  # both workers are up
    pending = [pool.apply_async(time.sleep, (120,)) for _ in range(2)]  # a long task each
    print(" ".join(str(p.pid) for p in pool._pool), flush=True)
    pending[0].get()
"""


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(") ")[1][0] != "Z"
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_sigterm_to_the_parent_ends_the_workers_mid_task():
    parent = subprocess.Popen([sys.executable, "-c", SCRIPT], stdout=subprocess.PIPE, text=True)
    workers: list[int] = []
    try:
        workers = [int(p) for p in parent.stdout.readline().split()]
        assert len(workers) == 2 and all(_alive(p) for p in workers)
        time.sleep(0.5)  # the long tasks are running
        parent.send_signal(signal.SIGTERM)
        assert parent.wait(timeout=30) == 143
        deadline = time.monotonic() + 15
        while any(_alive(p) for p in workers) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_alive(p) for p in workers), "a worker outlived its stopped parent"
    finally:
        parent.kill()
        for pid in workers:
            if _alive(pid):
                os.kill(pid, signal.SIGKILL)

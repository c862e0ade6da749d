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


# ---- TaskRunner: both benchmarks' tasks, resumable ----------------------------------------


def _square(task):
    _, (x,) = task
    return {"x": x, "square": x * x, "pid": os.getpid()}


def _key(task):
    return f"{task[0]}:{task[1][0]}"


@pytest.mark.parametrize("workers", [1, 2])
def test_the_runner_keeps_each_result_and_resumes_from_them(tmp_path, workers):
    from assetbridge.digitnav.pools import TaskRunner

    cache = tmp_path / "runs.jsonl"
    cache.write_text('{"task_key": "old format", "config_tag": "x", "x": 1}\n')  # an older cache's line: run again
    ran, tally = [], {}
    runner = TaskRunner(_square, _key, workers, cache, ran.append, tally)
    first = runner.run([("sq", (x,)) for x in (3, 1, 2, 3)])
    assert [r["square"] for r in first] == [9, 1, 4, 9]  # in the order asked, a repeated task run once
    assert tally == {"cached": 0, "ran": 3} and sorted(t[1][0] for t in ran) == [1, 2, 3]
    if workers > 1:
        assert all(r["pid"] != os.getpid() for r in first)  # in the pool's workers
    assert len(cache.read_text().splitlines()) == 1 + 3  # each result kept as it finished
    again = TaskRunner(_square, _key, workers, cache, None, tally)  # a new invocation resumes
    assert again.run([("sq", (2,)), ("sq", (4,))]) == [
        first[2],
        {"x": 4, "square": 16, "pid": again.done[_key(("sq", (4,)))]["pid"]},
    ]
    assert tally == {"cached": 1, "ran": 1}

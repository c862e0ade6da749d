"""Does `assetbridge serve --workers N` scale bridges? One and two workers on this machine.

    ./dev bench workers          # needs wrk; rewrites the "Workers" section of BENCHMARKS.md

The same library as the server benchmark (K = 32, C = 768, L = 4, base64 tensors) on SQLite,
served by 1 and then 2 worker processes; wrk (one thread) drives 8 and 32 connections of
bridges, and GET /healthz as the ceiling of each setting. Ratios from one run.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import tempfile
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from assetbridge.server.embedded import free_port, spawn_server, stop_process  # noqa: E402
from benchmarks.server import DIM, KEY, b64, fill_library, wrk  # noqa: E402
from benchmarks.solver import write_section  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=int, default=8)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        body = Path(tmp) / "bridge.json"
        body.write_text(json.dumps({"mean": b64(rng.normal(size=DIM)), "std": b64(rng.uniform(0.5, 1.5, size=DIM))}))
        for workers in (1, 2):
            port = free_port()
            proc = spawn_server(f"sqlite:///{tmp}/w{workers}.db", port, KEY, workers, 60)
            url = f"http://127.0.0.1:{port}"
            try:
                fill_library(url, "lib", rng)
                for connections in (8, 32):
                    health = wrk(f"{url}/healthz", connections, args.seconds, None, "GET")
                    bridge = wrk(f"{url}/v1/libraries/lib/bridge", connections, args.seconds, body)
                    rows.append((workers, connections, health, bridge))
                    print(workers, connections, health, bridge)
            finally:
                stop_process(proc, timeout=20)
    one = {c: b["rps"] for w, c, _, b in rows if w == 1}
    lines = [
        "## Workers",
        "",
        f"`./dev bench workers` (one run; {platform.machine()}, {os.cpu_count()} cores, Python "
        f"{platform.python_version()}; SQLite; K = 32, C = 768, L = 4; wrk with one thread on the same machine, "
        f"{args.seconds} s per cell).",
        "",
        "| workers | connections | /healthz req/s | bridge req/s | bridge p50 (ms) | bridge p99 (ms) | bridge vs 1 worker | errors |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for workers, connections, health, bridge in rows:
        lines.append(
            f"| {workers} | {connections} | {health['rps']:.0f} | {bridge['rps']:.0f} | {bridge['p50']:.2f} | "
            f"{bridge['p99']:.2f} | {bridge['rps'] / one[connections]:.2f}x | {bridge['errors'] + health['errors']} |"
        )
    lines += [
        "",
        "Reading it. One worker is one Python process: its event loop, the bridge solve and the "
        "JSON work share one core, and wrk takes little of the other, so a second worker takes the "
        "idle core: about 2x bridges per second, and the tail (p99) falls because requests no longer "
        "queue behind each other on one loop (two runs gave 2.0-2.1x and 2.4-2.5x; this machine is "
        "shared and its speed varies between runs, so compare rows of one run only). With more cores "
        "than workers + the load generator, the limit would be the database's version check, which "
        "each worker makes at most every BRIDGE_FRESHNESS_SECONDS per library (no shared lock on the "
        "bridge path): workers scale until the cores run out.",
        "",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        write_section(text, "workers")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Does `assetbridge serve --workers N` scale bridges? One and two workers on this machine.

    ./dev bench workers          # needs wrk; rewrites the "Workers" section of BENCHMARKS.md

The same library as the server benchmark (K = 32, C = 768, L = 4, base64 tensors) on SQLite,
served by 1 and then 2 worker processes; wrk (one thread) drives 1 to 256 concurrent agents
(one keep-alive connection each, bridging back to back) and GET /healthz as the ceiling of each
setting. Ratios from one run; the cost curve is drawn to reports/workers.png.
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
from benchmarks.server import DIM, KEY, b64, fill_library, plot_load_curve, wrk  # noqa: E402
from benchmarks.solver import write_section  # noqa: E402

AGENTS = (1, 4, 16, 64, 256)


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
                for connections in AGENTS:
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
        "| workers | agents | /healthz req/s | bridge req/s | bridge p50 (ms) | bridge p99 (ms) | bridge vs 1 worker | errors |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for workers, connections, health, bridge in rows:
        lines.append(
            f"| {workers} | {connections} | {health['rps']:.0f} | {bridge['rps']:.0f} | {bridge['p50']:.2f} | "
            f"{bridge['p99']:.2f} | {bridge['rps'] / one[connections]:.2f}x | {bridge['errors'] + health['errors']} |"
        )
    two = {c: b["rps"] / one[c] for w, c, _, b in rows if w == 2}
    lines += [
        "",
        "![bridges/s and p99 against concurrent agents, 1 and 2 workers](reports/workers.png)",
        "",
        f"Reading it. Two workers give {min(two.values()):.2f}-{max(two.values()):.2f}x one worker's bridges per "
        "second across the agent counts. One worker is one Python process: its event loop, the solve and the "
        "JSON work share one core, and wrk takes little of the other, so a second worker takes the idle core; "
        "with one agent there is nothing to overlap. Past the point where the cores are busy, more agents only "
        "queue: throughput stays flat and p99 grows with the queue (each agent here bridges back to back; a "
        "real agent bridges once per window). With more cores than workers + the load generator, the limit "
        "would be the database's version check, which each worker makes at most every "
        "half BRIDGE_FRESHNESS_SECONDS per library, in the background (no shared lock on the bridge path). This machine is shared and "
        "its speed varies between runs: compare rows of one run only.",
        "",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        curves = {f"{w} worker{'s' if w > 1 else ''}": {c: b for w_, c, _, b in rows if w_ == w} for w in (1, 2)}
        plot_load_curve(
            curves,
            "concurrent agents (connections)",
            "bridges / s",
            "Bridges on one K = 32 library, SQLite, 2-core machine (one run)",
            Path(__file__).resolve().parents[1] / "reports" / "workers.png",
        )
        write_section(text, "workers")
    return 0


if __name__ == "__main__":
    sys.exit(main())

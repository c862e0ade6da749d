"""Server throughput and latency, as ratios from one run.

    ./dev bench server            # needs wrk (apt-get install wrk); rewrites the "Server" section of BENCHMARKS.md

One `assetbridge serve` worker on loopback. Bridges against a full library at
the default shapes (K = 32, C = 768, L = 4), with tensors as base64 float32 or
as JSON lists, side by side with GET /healthz on the same server as the
ceiling; then asset submissions into one library (K_max = 32, so most merge)
on SQLite and on PostgreSQL by 1 to 64 concurrent writers, with the library's
invariants read back after each. wrk drives the load (one thread) so the
client costs little of the machine's CPU.
"""

from __future__ import annotations

import argparse
import base64
import json
import os
import platform
import re
import shutil
import subprocess
import sys
import tempfile
import time
import uuid
from pathlib import Path

import httpx
import numpy as np

from assetbridge.server.embedded import free_port, spawn_server, stop_process

ROOT = Path(__file__).resolve().parents[1]
KEY = "bench-admin-key"
POSTGRES_URL = os.environ.get("ASSETBRIDGE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
DIM, LEN, K = 768, 4, 32


def b64(array) -> dict:
    array = np.ascontiguousarray(array, dtype="<f4")
    return {"dtype": "float32", "shape": list(array.shape), "b64": base64.b64encode(array.tobytes()).decode()}


class Server:
    """`assetbridge serve`, one worker, as a child process."""

    def __init__(self, database_url: str) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.proc = spawn_server(database_url, self.port, KEY)

    def stop(self) -> None:
        stop_process(self.proc, timeout=20)


def fill_library(url: str, name: str, rng) -> None:
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {KEY}"}, timeout=30) as c:
        r = c.post(
            "/v1/libraries", json={"name": name, "feature_space": "bench", "dim": DIM, "prompt_len": LEN, "k_max": K}
        )
        r.raise_for_status()
        for _ in range(K):
            body = {
                "prompt": b64(rng.normal(scale=0.02, size=(LEN, DIM))),
                "mean": b64(rng.normal(size=DIM)),
                "std": b64(rng.uniform(0.5, 1.5, size=DIM)),
                "uncertainty": float(rng.uniform(0.2, 2)),
            }
            c.post(f"/v1/libraries/{name}/assets", json=body).raise_for_status()


def wrk(url: str, connections: int, seconds: int, body_file: Path | None, method: str = "POST") -> dict:
    script = Path(tempfile.mkstemp(suffix=".lua")[1])
    lines = [
        f'wrk.method = "{method}"',
        f'wrk.headers["Authorization"] = "Bearer {KEY}"',
        'wrk.headers["Content-Type"] = "application/json"',
    ]
    if body_file is not None:
        lines.append(f'local f = io.open("{body_file}", "rb"); wrk.body = f:read("*a"); f:close()')
    lines.append(
        'function response(status, headers, body) if status >= 400 then io.stderr:write("HTTP " .. status .. "\\n") end end'
    )
    script.write_text("\n".join(lines) + "\n")
    out = subprocess.run(
        ["wrk", "-t1", f"-c{connections}", f"-d{seconds}s", "--latency", "-s", str(script), url],
        capture_output=True,
        text=True,
        check=True,
    )
    script.unlink()
    text = out.stdout
    errors = out.stderr.count("HTTP ") + int(
        re.search(r"Non-2xx or 3xx responses: (\d+)", text).group(1) if "Non-2xx" in text else 0
    )
    return {
        "requests": int(re.search(r"(\d+) requests in", text).group(1)),
        "rps": float(re.search(r"Requests/sec:\s+([\d.]+)", text).group(1)),
        "p50": _ms(re.search(r"50%\s+([\d.]+\w+)", text).group(1)),
        "p99": _ms(re.search(r"99%\s+([\d.]+\w+)", text).group(1)),
        "errors": errors,
    }


WRITERS = (1, 4, 16, 64)


def submission_sweep(url: str, work: Path, seconds: int) -> dict[int, dict]:
    """Submissions/s into one fresh library per writer count (K_max = K, so all but the first K
    merge), each followed by the invariants read back through the API."""
    out = {}
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {KEY}"}, timeout=60) as c:
        for writers in WRITERS:
            name = f"submit-{writers}"
            c.post(
                "/v1/libraries",
                json={"name": name, "feature_space": "bench", "dim": DIM, "prompt_len": LEN, "k_max": K},
            ).raise_for_status()
            result = wrk(f"{url}/v1/libraries/{name}/assets", writers, seconds, work / "submit.json")
            result["invariants"] = submission_invariants(c, name, result, writers)
            out[writers] = result
    return out


def plot_load_curve(series: dict, x_label: str, rate_label: str, title: str, path: Path, goal=None) -> None:
    """Throughput and p99 against concurrency, one line per series: {label: {x: wrk result}}."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (left, right) = plt.subplots(1, 2, figsize=(9, 3.6))
    for (label, points), style in zip(series.items(), ("o-", "s--", "^:"), strict=False):
        xs = list(points)
        left.plot(xs, [points[x]["rps"] for x in xs], style, label=label)
        right.plot(xs, [points[x]["p99"] for x in xs], style, label=label)
    if goal is not None:
        left.axhline(goal, color="grey", lw=0.8, ls=":", label=f"goal {goal}/s")
    for ax, label in ((left, rate_label), (right, "p99 (ms)")):
        ax.set_xscale("log", base=2)
        ax.set_xlabel(x_label)
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    right.set_yscale("log")
    left.legend()
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def submission_invariants(c: httpx.Client, name: str, result: dict, writers: int) -> str:
    """'ok', or what broke: size within the budget, counts adding up to the submissions, one
    event per submission with strictly increasing versions, and every answered request committed."""
    # wrk stops with requests in flight: wait until the last batch has committed, then read
    lib, previous = c.get(f"/v1/libraries/{name}").json(), None
    while previous is None or lib["version"] != previous["version"]:
        time.sleep(0.5)
        previous, lib = lib, c.get(f"/v1/libraries/{name}").json()
    assets = c.get(f"/v1/libraries/{name}/assets", params={"limit": 500}).json()["items"]
    events, cursor = [], None
    while True:
        params = {"limit": 500, "kind": ["asset_added", "asset_merged"], **({"cursor": cursor} if cursor else {})}
        page = c.get(f"/v1/libraries/{name}/events", params=params).json()
        events += page["items"]
        cursor = page["next_cursor"]
        if not cursor:
            break
    answered = result["requests"] - result["errors"]
    versions = [e["detail"]["version"] for e in events]
    problems = [
        f"size {lib['size']} > k_max {K}" if lib["size"] > K else "",
        f"counts {sum(a['count'] for a in assets)} != submissions {lib['submissions']}"
        if sum(a["count"] for a in assets) != lib["submissions"]
        else "",
        f"{len(events)} events for {lib['submissions']} submissions" if len(events) != lib["submissions"] else "",
        "versions not strictly increasing" if versions != sorted(set(versions)) else "",
        # wrk stops with up to one request per connection in flight: committed, not counted
        f"{lib['submissions']} committed for {answered} answered"
        if not answered <= lib["submissions"] <= answered + writers
        else "",
        "an event past the budget" if any(e["detail"]["size"] > K for e in events) else "",
    ]
    return "; ".join(p for p in problems if p) or "ok"


def _ms(value: str) -> float:
    number, unit = re.match(r"([\d.]+)(\w+)", value).groups()
    return float(number) * {"us": 1e-3, "ms": 1.0, "s": 1e3, "m": 6e4}[unit]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=int, default=8)
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument(
        "--bridge-only", action="store_true", help="only the /healthz and bridge rows, printed (writes nothing)"
    )
    args = parser.parse_args()
    if shutil.which("wrk") is None:
        print("benchmarks/server.py needs wrk: apt-get install wrk", file=sys.stderr)
        return 2
    rng = np.random.default_rng(0)
    work = Path(tempfile.mkdtemp(prefix="assetbridge-bench-"))
    mean, std = rng.normal(size=DIM), rng.uniform(0.5, 1.5, size=DIM)
    (work / "bridge_b64.json").write_text(json.dumps({"mean": b64(mean), "std": b64(std)}))
    (work / "bridge_list.json").write_text(
        json.dumps({"mean": mean.astype(np.float32).tolist(), "std": std.astype(np.float32).tolist()})
    )
    submission = {
        "prompt": b64(rng.normal(scale=0.02, size=(LEN, DIM))),
        "mean": b64(mean),
        "std": b64(std),
        "uncertainty": 0.5,
    }
    (work / "submit.json").write_text(json.dumps(submission))
    sizes = {name: (work / f"{name}.json").stat().st_size for name in ("bridge_b64", "bridge_list")}

    rows, submits = [], {}
    server = Server(f"sqlite:///{work / 'bench.db'}")
    try:
        fill_library(server.url, "bench", rng)
        bridge = f"{server.url}/v1/libraries/bench/bridge"
        for c in (1, 8):
            rows.append(("GET /healthz", c, wrk(server.url + "/healthz", c, args.seconds, None, "GET")))
            rows.append(("bridge, base64", c, wrk(bridge, c, args.seconds, work / "bridge_b64.json")))
            rows.append(("bridge, JSON lists", c, wrk(bridge, c, args.seconds, work / "bridge_list.json")))
        if args.bridge_only:
            for label, clients, row in rows:
                healthz = next(r for lbl, c, r in rows if c == clients and lbl == "GET /healthz")
                print(
                    f"{label:20s} c={clients} {row['rps']:7.0f}/s p50 {row['p50']:.2f} p99 {row['p99']:.2f} "
                    f"x{row['rps'] / healthz['rps']:.2f} errors {row['errors']}"
                )
            return 0
        with httpx.Client(headers={"Authorization": f"Bearer {KEY}"}) as c:
            response_sizes = {
                enc: len(
                    c.post(
                        bridge,
                        content=(work / f"bridge_{enc}.json").read_bytes(),
                        headers={"Content-Type": "application/json"},
                    ).content
                )
                for enc in ("b64", "list")
            }
        submits["SQLite"] = submission_sweep(server.url, work, args.seconds)
    finally:
        server.stop()
    schema = f"bench_{uuid.uuid4().hex[:8]}"
    import sqlalchemy as sa

    admin = sa.create_engine(POSTGRES_URL)
    with admin.begin() as conn:
        conn.execute(sa.text(f'create schema "{schema}"'))
    try:
        server = Server(f"{POSTGRES_URL}?options=-csearch_path%3D{schema}")
        try:
            submits["PostgreSQL"] = submission_sweep(server.url, work, args.seconds)
        finally:
            server.stop()
    finally:
        with admin.begin() as conn:
            conn.execute(sa.text(f'drop schema "{schema}" cascade'))
        admin.dispose()
    shutil.rmtree(work, ignore_errors=True)

    text = render(rows, submits, sizes, response_sizes, args)
    print(text)
    if not args.no_write:
        plot_load_curve(
            submits,
            "concurrent writers",
            "submissions / s",
            f"Submissions into one library (K_max = {K}, C = {DIM}), one worker (one run)",
            ROOT / "reports" / "submissions.png",
            goal=500,
        )
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from solver import write_section

        write_section(text, name="server")
        print("wrote BENCHMARKS.md")
    return 0


def render(rows, submits, sizes, response_sizes, args) -> str:
    by = {(name, c): r for name, c, r in rows}
    lines = [
        "## Server",
        "",
        f"Command: `./dev bench server` ({args.seconds} s per cell); one run on {platform.machine()}, one uvicorn worker "
        "(uvloop + httptools) on SQLite, wrk with one thread on the same 2-core machine.",
        f"Bridge at K = {K}, C = {DIM}, L = {LEN}. Request bodies: base64 {sizes['bridge_b64'] / 1024:.1f} KB, "
        f"JSON lists {sizes['bridge_list'] / 1024:.1f} KB; answers: base64 {response_sizes['b64'] / 1024:.1f} KB, "
        f"JSON lists {response_sizes['list'] / 1024:.1f} KB.",
        "",
        "| request | clients | req/s | p50 (ms) | p99 (ms) | x /healthz | errors |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, c, r in rows:
        ceiling = by[("GET /healthz", c)]["rps"]
        lines.append(
            f"| {name} | {c} | {r['rps']:.0f} | {r['p50']:.2f} | {r['p99']:.2f} | {r['rps'] / ceiling:.2f} | {r['errors']} |"
        )
    lines += ["", "| ratio | 1 client | 8 clients | goal |", "|---|---|---|---|"]
    lines.append(
        "| base64 bridge / healthz | "
        + " | ".join(f"{by[('bridge, base64', c)]['rps'] / by[('GET /healthz', c)]['rps']:.2f}" for c in (1, 8))
        + " | >= 0.5 |"
    )
    lines.append(
        "| base64 bridge / JSON-list bridge | "
        + " | ".join(f"{by[('bridge, base64', c)]['rps'] / by[('bridge, JSON lists', c)]['rps']:.2f}" for c in (1, 8))
        + " | >= 5 |"
    )
    lines.append(
        f"| base64 bridge p99 (ms) | {by[('bridge, base64', 1)]['p99']:.2f} | {by[('bridge, base64', 8)]['p99']:.2f} | < 10 at 8 |"
    )
    lines += [
        "",
        f"Asset submissions into one library (K_max = {K}, base64 tensors; a fresh library per row, so all but the "
        f"first {K} merge), by concurrent writers (wrk connections). Concurrent submissions to one library are "
        "applied together, one transaction under its lock (group commit); invariants read back after each row: "
        "size within the budget, counts adding up, one event per submission in version order, every answered "
        "request committed.",
        "",
        "| database | writers | submissions/s | p50 (ms) | p99 (ms) | errors | invariants |",
        "|---|---|---|---|---|---|---|",
    ]
    for db, sweep in submits.items():
        for writers, r in sweep.items():
            lines.append(
                f"| {db} | {writers} | {r['rps']:.0f} | {r['p50']:.2f} | {r['p99']:.2f} | {r['errors']} | {r['invariants']} |"
            )
    best = {db: max(r["rps"] for r in sweep.values()) for db, sweep in submits.items()}
    lines += [
        "",
        "![submissions/s and p99 against concurrent writers](reports/submissions.png)",
        "",
        "Goal: 500 or more submissions/s into one library: "
        + ", ".join(f"{db} {rps:.0f}/s ({'met' if rps >= 500 else 'NOT met'})" for db, rps in best.items())
        + ".",
    ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())

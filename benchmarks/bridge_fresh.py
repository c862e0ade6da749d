"""The first bridge after a submission, through the server, against a bridge on an unchanged library.

    ./dev bench bridge_fresh          # writes the "First bridge after a submission" section of BENCHMARKS.md

One `assetbridge serve` worker on SQLite holds a library of K = 4,096 assets at C = 768 (imported
in one request), at its budget, so every submission merges. One client, as an agent asks:
`"weights": "support"`, base64 tensors. Each round times a bridge on the unchanged library, then
submits one asset (timed apart), then times the first bridge after it, for a target of the same kind
(outside the hull, or near one asset: they differ twofold in cost). Every target is new (none
near one bridged before, so no remembered answer starts either solve). The worker applies its own
committed submissions to the library it holds (core.Library.applied) instead of loading the
library again; the first bridge after a submission pays the version check that the commit made
necessary. The same is timed in process, on core.Library, for the same kind of library.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from assetbridge.core import Library, LibrarySpec  # noqa: E402
from assetbridge.schemas.library_file import LibraryFile  # noqa: E402
from assetbridge.server.embedded import free_port, spawn_server, stop_process  # noqa: E402
from benchmarks.bridge_scale import environments, targets  # noqa: E402
from benchmarks.head_of_line import KEY, b64  # noqa: E402
from benchmarks.solver import write_section  # noqa: E402

C, L = 768, 4


def built(k: int, rng: np.random.Generator) -> tuple[Library, np.ndarray]:
    library = Library(LibrarySpec(dim=C, prompt_len=L, k_max=k, feature_space="fresh@1"))
    stats = environments(k, rng)
    for row in stats:
        library.submit(rng.normal(scale=0.02, size=(L, C)).astype(np.float32), row, float(rng.uniform(0.2, 2)))
    return library, stats


def new_targets(stats: np.ndarray, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    """bridge_scale's targets (half outside the hull, half near one asset) with stds a server accepts (>= 0)."""
    out = targets(stats, rng, n)
    for t in out:
        t[C:] = np.abs(t[C:])
    return out


def paired(after: list[float], before: list[float]) -> float:
    """The median, over rounds, of the first bridge after the submission over the bridge before it."""
    return statistics.median(a / b for a, b in zip(after, before, strict=True))


def p50(seconds: list[float]) -> float:
    return 1e3 * statistics.median(seconds)


def in_process(library: Library, stats: np.ndarray, rounds: int, rng: np.random.Generator) -> dict:
    cached, after = [], []
    library.bridge(new_targets(stats, rng, 1)[0])  # the hull, built once
    with threadpool_limits(1):
        for i in range(rounds):
            before, following = new_targets(stats, rng, 4)[i % 2 :: 2]  # two of a kind: far, or near one asset
            start = time.perf_counter()
            library.bridge(before, weights="support")
            cached.append(time.perf_counter() - start)
            row = environments(1, rng)[0]
            library.submit(rng.normal(scale=0.02, size=(L, C)).astype(np.float32), row, float(rng.uniform(0.2, 2)))
            start = time.perf_counter()
            library.bridge(following, weights="support")
            after.append(time.perf_counter() - start)
    return {"cached_ms": p50(cached), "after_ms": p50(after), "ratio": paired(after, cached)}


def through_server(url: str, stats: np.ndarray, rounds: int, rng: np.random.Generator) -> dict:
    cached, after, submits = [], [], []
    with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {KEY}"}, timeout=120) as client:

        def bridge(target: np.ndarray) -> float:
            body = {"mean": b64(target[:C]), "std": b64(target[C:]), "weights": "support"}
            start = time.perf_counter()
            answer = client.post("/v1/libraries/big/bridge", json=body)
            if answer.status_code != 200:
                raise SystemExit(f"bridge: {answer.status_code} {answer.text[:300]}")
            return time.perf_counter() - start

        bridge(new_targets(stats, rng, 1)[0])  # the worker loads the library and builds its hull once
        for i in range(rounds):
            before, following = new_targets(stats, rng, 4)[i % 2 :: 2]  # two of a kind: far, or near one asset
            cached.append(bridge(before))
            row = environments(1, rng)[0]
            body = {
                "prompt": b64(rng.normal(scale=0.02, size=(L, C))),
                "mean": b64(row[:C]),
                "std": b64(row[C:]),
                "uncertainty": float(rng.uniform(0.2, 2)),
            }
            start = time.perf_counter()
            client.post("/v1/libraries/big/assets", json=body).raise_for_status()
            submits.append(time.perf_counter() - start)
            after.append(bridge(following))
        size = client.get("/v1/libraries/big").json()["size"]
    return {
        "cached_ms": p50(cached),
        "after_ms": p50(after),
        "ratio": paired(after, cached),
        "submit_ms": p50(submits),
        "size": size,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=4096)
    parser.add_argument("--rounds", type=int, default=40)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    library, stats = built(args.k, rng)
    content = LibraryFile.from_library(library, {"library": "big"}).encode()
    core = in_process(library, stats, args.rounds, rng)
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        proc = spawn_server(f"sqlite:///{tmp}/fresh.db", port, KEY, 1, 60)
        url = f"http://127.0.0.1:{port}"
        try:
            with httpx.Client(base_url=url, headers={"Authorization": f"Bearer {KEY}"}, timeout=120) as admin:
                spec = {"name": "big", "feature_space": "fresh@1", "dim": C, "prompt_len": L, "k_max": args.k}
                admin.post("/v1/libraries", json=spec).raise_for_status()
                admin.post(
                    "/v1/libraries/big/import", content=content, headers={"Content-Type": "application/octet-stream"}
                ).raise_for_status()
            server = through_server(url, stats, args.rounds, rng)
        finally:
            stop_process(proc)
    lines = [
        "## First bridge after a submission",
        "",
        f"Command: `./dev bench bridge_fresh` ({args.rounds} rounds, K = {args.k}, C = {C}, L = {L}, p50s); one run on "
        f"{platform.machine()} / {platform.python_version()}. In process: core.Library, one BLAS thread. Server: one "
        "uvicorn worker on SQLite and one client on the same 2-core machine, base64 tensors, "
        '`"weights": "support"`; the library at its budget (every submission merges; '
        f"{server['size']} assets after the run). Every target is new to the library; a round's two are of one "
        "kind (outside the hull, or near one asset, in turn); `after / unchanged` is the median of the rounds' ratios.",
        "",
        "| where | bridge, unchanged library (ms) | first bridge after a submission (ms) | after / unchanged |",
        "|---|---|---|---|",
    ]
    for label, row in (("in process (core.Library)", core), ("through the server", server)):
        lines.append(f"| {label} | {row['cached_ms']:.2f} | {row['after_ms']:.2f} | {row['ratio']:.2f} |")
    lines += ["", f"A submission itself took {server['submit_ms']:.2f} ms through the server (p50)."]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        write_section(text, "bridge_fresh")
        print("wrote BENCHMARKS.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

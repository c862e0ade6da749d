"""Does one large library stall the other requests of its worker?

    ./dev bench head_of_line          # writes the "Head-of-line blocking" section of BENCHMARKS.md

One `assetbridge serve` worker on SQLite holds a library of K = 4,096 assets at C = 768
(imported in one request) and a small one (K = 32). Two clients bridge the large library
back to back for the whole run; meanwhile a probe client times GET /healthz and bridges on
the small library, one request at a time. The same probe runs first with the large library
idle, as the baseline; the ratios are from one run. Before that, the fill rate: a library with
k_max = 4,096 filled from empty through the API, against submissions into a small one.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from assetbridge.core import Library, LibrarySpec  # noqa: E402
from assetbridge.schemas.library_file import LibraryFile  # noqa: E402
from assetbridge.server.embedded import free_port, spawn_server, stop_process  # noqa: E402
from benchmarks.bridge_scale import environments  # noqa: E402
from benchmarks.solver import write_section  # noqa: E402

KEY = "bench-admin-key"
C, L = 768, 4


def b64(array) -> dict:
    import base64

    array = np.ascontiguousarray(array, dtype="<f4")
    return {"dtype": "float32", "shape": list(array.shape), "b64": base64.b64encode(array.tobytes()).decode()}


def library_file(k: int, rng) -> bytes:
    library = Library(LibrarySpec(dim=C, prompt_len=L, k_max=k, feature_space="hol@1"))
    stats = environments(k, rng)
    for row in stats:
        library.submit(rng.normal(size=(L, C)).astype(np.float32), row, float(rng.uniform(0.2, 2)))
    return LibraryFile.from_library(library, {"library": "bench"}).encode()


def probe(client: httpx.Client, seconds: float, query: dict) -> dict:
    health, small = [], []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        start = time.perf_counter()
        client.get("/healthz").raise_for_status()
        health.append(time.perf_counter() - start)
        start = time.perf_counter()
        client.post("/v1/libraries/small/bridge", json=query).raise_for_status()
        small.append(time.perf_counter() - start)
    return {
        "healthz_p50_ms": 1e3 * statistics.median(health),
        "healthz_p99_ms": 1e3 * float(np.quantile(health, 0.99)),
        "small_p50_ms": 1e3 * statistics.median(small),
        "small_p99_ms": 1e3 * float(np.quantile(small, 0.99)),
        "probes": len(health),
    }


def fill(url: str, name: str, k_max: int, submissions: int, writers: int, rng) -> dict:
    """`submissions` assets from `writers` concurrent clients into a new library of this k_max."""
    headers = {"Authorization": f"Bearer {KEY}"}
    httpx.post(
        f"{url}/v1/libraries",
        headers=headers,
        json={"name": name, "feature_space": "hol@1", "dim": C, "prompt_len": L, "k_max": k_max},
    ).raise_for_status()
    bodies = [
        {
            "prompt": b64(rng.normal(scale=0.02, size=(L, C))),
            "mean": b64(row[:C]),
            "std": b64(row[C:]),
            "uncertainty": float(rng.uniform(0.2, 2)),
        }
        for row in environments(min(submissions, 512), rng)
    ]

    def writer(i: int) -> None:
        with httpx.Client(base_url=url, headers=headers, timeout=120) as c:
            for j in range(i, submissions, writers):
                c.post(f"/v1/libraries/{name}/assets", json=bodies[j % len(bodies)]).raise_for_status()

    start = time.perf_counter()
    threads = [threading.Thread(target=writer, args=(i,)) for i in range(writers)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    seconds = time.perf_counter() - start
    size = httpx.get(f"{url}/v1/libraries/{name}", headers=headers).json()["size"]
    return {"rate": submissions / seconds, "size": size, "seconds": seconds}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=10)
    parser.add_argument("--k", type=int, default=4096)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    headers = {"Authorization": f"Bearer {KEY}"}
    with tempfile.TemporaryDirectory() as tmp:
        port = free_port()
        proc = spawn_server(f"sqlite:///{tmp}/hol.db", port, KEY, 1, 60)
        url = f"http://127.0.0.1:{port}"
        try:
            fills = {
                "small": fill(url, "fill-small", 32, 512, 4, rng),  # full after 32: the rest merge
                "large": fill(url, "fill-large", args.k, args.k, 4, rng),  # empty to k_max
            }
            with httpx.Client(base_url=url, headers=headers, timeout=120) as admin:
                for name, k in (("big", args.k), ("small", 32)):
                    spec = {"name": name, "feature_space": "hol@1", "dim": C, "prompt_len": L, "k_max": k}
                    admin.post("/v1/libraries", json=spec).raise_for_status()
                    content = library_file(k, rng)
                    admin.post(
                        f"/v1/libraries/{name}/import",
                        content=content,
                        headers={"Content-Type": "application/octet-stream"},
                    ).raise_for_status()
                target = environments(1, rng)[0]
                query = {"mean": b64(target[:C]), "std": b64(target[C:])}
                admin.post("/v1/libraries/big/bridge", json=query).raise_for_status()  # load and build once
                baseline = probe(admin, args.seconds, query)
                stop = threading.Event()
                big_times: list[float] = []

                def hammer() -> None:
                    with httpx.Client(base_url=url, headers=headers, timeout=120) as c:
                        while not stop.is_set():
                            start = time.perf_counter()
                            c.post("/v1/libraries/big/bridge", json=query).raise_for_status()
                            big_times.append(time.perf_counter() - start)

                threads = [threading.Thread(target=hammer) for _ in range(2)]
                for t in threads:
                    t.start()
                time.sleep(1.0)
                loaded = probe(admin, args.seconds, query)
                stop.set()
                for t in threads:
                    t.join()
        finally:
            stop_process(proc)
    big = {"p50_ms": 1e3 * statistics.median(big_times), "count": len(big_times)}
    lines = [
        "## Head-of-line blocking",
        "",
        f"Command: `./dev bench head_of_line` ({args.seconds:.0f} s per phase, K = {args.k}); one run on "
        f"{platform.machine()} / {platform.python_version()}, one uvicorn worker on SQLite, the clients on the same "
        f"2-core machine. Two clients bridge a K = {args.k}, C = 768 library back to back ({big['count']} bridges, "
        f"p50 {big['p50_ms']:.1f} ms through HTTP) while a probe times /healthz and a bridge on a K = 32 library.",
        "",
        "| probe | idle p50 (ms) | idle p99 (ms) | loaded p50 (ms) | loaded p99 (ms) | p99 loaded / idle |",
        "|---|---|---|---|---|---|",
    ]
    for label, key in (("GET /healthz", "healthz"), ("bridge, K = 32", "small")):
        a, b = baseline, loaded
        lines.append(
            f"| {label} | {a[key + '_p50_ms']:.2f} | {a[key + '_p99_ms']:.2f} | {b[key + '_p50_ms']:.2f} | "
            f"{b[key + '_p99_ms']:.2f} | {b[key + '_p99_ms'] / a[key + '_p99_ms']:.1f} |"
        )
    small, large = fills["small"], fills["large"]
    lines += [
        "",
        f"Filling through the API (4 concurrent clients, one submission per request): a library with k_max = {args.k} "
        f"from empty to {large['size']} assets at {large['rate']:.0f} submissions/s ({large['seconds']:.1f} s); "
        f"512 submissions into one with k_max = 32 (full after 32, then merges) at {small['rate']:.0f}/s: "
        f"**{large['rate'] / small['rate']:.2f}x** the small library's rate.",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        write_section(text, "head_of_line")
        print("wrote BENCHMARKS.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The console and the fleet CLI at fleet scale: page render times with a 4,096-asset library,
`library copy` of that library between two servers, and a screenshot of every page.

    ./dev bench console            # writes the "Console and fleet CLI" section of BENCHMARKS.md
                                   # and docs/console/*.png

One `assetbridge serve` worker on SQLite holds "fleet-4096" (K = 4,096 assets, C = 768, L = 4,
imported in one request) and "camera-5" (48 assets from six robots in four environments, made by
real submissions and bridges, for the screenshots). Headless Chromium (Debian's) opens each page
of fleet-4096 five times; a page's time is the console's own measure, from the start of its
render to the last DOM change (every API call included), and the driver's wall time from
navigation to that point. The copy goes from that server to a second one on PostgreSQL with the
CLI as a user runs it (a new process each time: Python's start included).
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
from assetbridge.core import Library, LibrarySpec  # noqa: E402
from assetbridge.schemas.library_file import LibraryFile  # noqa: E402
from assetbridge.server.embedded import free_port, spawn_server, stop_process  # noqa: E402
from benchmarks.bridge_scale import environments  # noqa: E402
from benchmarks.solver import write_section  # noqa: E402
from tests.support import browser  # noqa: E402

KEY = "bench-admin-key"
C, L = 768, 4
SHOTS = ROOT / "docs" / "console"
POSTGRES = os.environ.get("ASSETBRIDGE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")


def big_library_file(k: int, rng) -> bytes:
    library = Library(LibrarySpec(dim=C, prompt_len=L, k_max=k, feature_space="duet-r2r@bench"))
    for i, row in enumerate(environments(k, rng)):
        prompt = rng.normal(size=(L, C)).astype(np.float32)
        library.submit(prompt, row, float(rng.uniform(0.2, 2)), agent_id=f"robot-{i % 64:02d}")
    return LibraryFile.from_library(library, {"library": "fleet-4096"}).encode()


def seed_camera(admin: httpx.Client, rng) -> None:
    """Four environments (clusters of statistics) met by six robots; a few merges and bridges."""
    dim = 32
    admin.post(
        "/v1/libraries",
        json={"name": "camera-5", "feature_space": "duet-r2r@demo", "dim": dim, "prompt_len": 4, "k_max": 40},
    ).raise_for_status()
    centres = rng.normal(scale=1.5, size=(4, dim))
    source = {"mean": [0.0] * dim, "std": [1.0] * dim}
    admin.put("/v1/libraries/camera-5/source-stats", json={"layers": [source]}).raise_for_status()
    robots = [f"robot-{n}" for n in ("ayla", "brik", "cato", "dune", "echo", "fenn")]
    for i in range(48):
        env = i % 4
        mean = centres[env] + 0.35 * rng.normal(size=dim)
        std = np.abs(1.0 + 0.2 * env + 0.05 * rng.normal(size=dim))
        body = {
            "prompt": rng.normal(size=(4, dim)).tolist(),
            "mean": mean.tolist(),
            "std": std.tolist(),
            "uncertainty": float(0.3 + 0.4 * env + rng.uniform(0, 0.3)),
            "agent_id": robots[i % 6],
        }
        admin.post("/v1/libraries/camera-5/assets", json=body).raise_for_status()
    for i in range(40):
        target = centres[i % 4] + 0.3 * rng.normal(size=dim)
        admin.post(
            "/v1/libraries/camera-5/bridge", json={"mean": target.tolist(), "std": [1.1] * dim}
        ).raise_for_status()


def first_asset(url: str, library: str) -> str:
    page = httpx.get(
        f"{url}/v1/libraries/{library}/assets", params={"limit": 1}, headers={"Authorization": f"Bearer {KEY}"}
    )
    return page.json()["items"][0]["id"]


def time_pages(driver, url: str, repeats: int) -> dict[str, dict[str, float]]:
    first = first_asset(url, "fleet-4096")
    views = {
        "libraries": "#/libraries",
        "overview": "#/library/fleet-4096",
        "assets": "#/library/fleet-4096/assets",
        "asset map": "#/library/fleet-4096/map",
        "asset map + detail": f"#/library/fleet-4096/map?asset={first}",
        "bridge explorer": f"#/library/fleet-4096/bridge?asset={first}",
        "activity": "#/library/fleet-4096/activity",
        "export / import / merge": "#/library/fleet-4096/transfer",
        "snapshots": "#/library/fleet-4096/snapshots",
    }
    out = {}
    for name, view in views.items():
        inside, wall = [], []
        for _ in range(repeats):
            browser.visit(driver, url + "/console/#/libraries")  # from elsewhere, so each visit draws anew
            start = time.perf_counter()
            browser.visit(driver, url + "/console/" + view, timeout=60)
            wall.append(1e3 * (time.perf_counter() - start))
            inside.append(float(driver.execute_script("return document.body.dataset.rendered")))
        out[name] = {"p50": statistics.median(inside), "max": max(inside), "wall_p50": statistics.median(wall)}
        print(f"  {name:<24} {out[name]['p50']:7.0f} ms (max {out[name]['max']:.0f}; wall {out[name]['wall_p50']:.0f})")
    return out


def screenshots(driver, url: str) -> list[str]:
    SHOTS.mkdir(parents=True, exist_ok=True)
    first = first_asset(url, "camera-5")
    pages = {
        "libraries": "#/libraries",
        "overview": "#/library/camera-5",
        "assets": "#/library/camera-5/assets?sort=count&dir=desc",
        "map": f"#/library/camera-5/map?asset={first}",
        "bridge": f"#/library/camera-5/bridge?asset={first}",
        "activity": "#/library/camera-5/activity?interval=minute",
        "transfer": "#/library/camera-5/transfer",
        "snapshots": "#/library/camera-5/snapshots",
        "keys": "#/keys",
    }
    written = []
    for name, view in pages.items():
        browser.visit(driver, url + "/console/" + view, timeout=60)
        path = SHOTS / f"{name}.png"
        driver.save_screenshot(str(path))
        written.append(path.name)
    return written


def time_copy(url_a: str, url_b: str, tmp: str, repeats: int) -> list[float]:
    env = {**os.environ, "ASSETBRIDGE_CONFIG": f"{tmp}/remotes.json", "A_KEY": KEY, "B_KEY": KEY}
    cli = [sys.executable, "-m", "assetbridge.server.cli"]
    for name, url in (("a", url_a), ("b", url_b)):
        subprocess.run([*cli, "remote", "add", name, url, "--key-env", f"{name.upper()}_KEY"], env=env, check=True)
    times = []
    for i in range(repeats):
        start = time.perf_counter()
        subprocess.run(
            [*cli, "library", "copy", "a:fleet-4096", f"b:copy-{os.getpid()}-{i}", "--create"],
            env=env,
            check=True,
            capture_output=True,
        )
        times.append(time.perf_counter() - start)
    return times


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--k", type=int, default=4096)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    rng = np.random.default_rng(0)
    headers = {"Authorization": f"Bearer {KEY}"}
    with tempfile.TemporaryDirectory() as tmp:
        schema = f"bench_{os.getpid()}"
        import sqlalchemy

        engine = sqlalchemy.create_engine(POSTGRES)
        with engine.begin() as conn:
            conn.execute(sqlalchemy.text(f'create schema "{schema}"'))
        port_a, port_b = free_port(), free_port()
        a = spawn_server(f"sqlite:///{tmp}/console.db", port_a, KEY, 1, 60)
        b = spawn_server(f"{POSTGRES}?options=-csearch_path%3D{schema}", port_b, KEY, 1, 60)
        url_a, url_b = f"http://127.0.0.1:{port_a}", f"http://127.0.0.1:{port_b}"
        driver = None
        try:
            with httpx.Client(base_url=url_a, headers=headers, timeout=300) as admin:
                spec = {
                    "name": "fleet-4096",
                    "feature_space": "duet-r2r@bench",
                    "dim": C,
                    "prompt_len": L,
                    "k_max": args.k,
                }
                admin.post("/v1/libraries", json=spec).raise_for_status()
                data = big_library_file(args.k, rng)
                admin.post(
                    "/v1/libraries/fleet-4096/import",
                    content=data,
                    headers={"Content-Type": "application/octet-stream"},
                ).raise_for_status()
                seed_camera(admin, rng)
            print(f"library file: {len(data) / 2**20:.1f} MiB for {args.k} assets")
            driver = browser.chromium(1360, 900)
            browser.sign_in(driver, url_a, KEY)
            shots = screenshots(driver, url_a)
            print(f"screenshots: {', '.join(shots)} in {SHOTS.relative_to(ROOT)}")
            pages = time_pages(driver, url_a, args.repeats)
            copies = time_copy(url_a, url_b, tmp, 3)
            print(f"library copy of {args.k} assets: {', '.join(f'{t:.2f}' for t in copies)} s")
        finally:
            if driver is not None:
                driver.quit()
            stop_process(a)
            stop_process(b)
            with engine.begin() as conn:
                conn.execute(sqlalchemy.text(f'drop schema if exists "{schema}" cascade'))
    lines = [
        "## Console and fleet CLI",
        "",
        "`./dev bench console` (one run; "
        f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}, headless Chromium). "
        f"One server worker on SQLite with a library of K = {args.k} assets (C = {C}, L = {L}, "
        f"{len(data) / 2**20:.0f} MiB as a file). A page's time is the console's own, from the start of its "
        "render to its last DOM change, every API call included; wall is the driver's, navigation included. "
        f"Median and worst of {args.repeats} visits. Goal: every page under 300 ms.",
        "",
        "| page | render p50 (ms) | worst (ms) | wall p50 (ms) | under 300 ms |",
        "|---|---|---|---|---|",
    ]
    for name, t in pages.items():
        lines.append(
            f"| {name} | {t['p50']:.0f} | {t['max']:.0f} | {t['wall_p50']:.0f} | {'yes' if t['max'] < 300 else 'NO'} |"
        )
    lines += [
        "",
        f"`assetbridge library copy a:fleet-4096 b:NEW --create` from that server to one on PostgreSQL, a new process "
        f"each time (Python's start included): {', '.join(f'{t:.2f}' for t in copies)} s "
        f"(median {statistics.median(copies):.2f} s; goal: under 5 s).",
        "",
        "Reading it. The worst visit of a page is its first after the library changed: the map then "
        "projects the 4,096 x 1,536 statistics anew (subspace iteration, about 0.2 s, then kept per "
        "version), and the bridge explorer's first bridge loads the whole library (72 MB of prompts) "
        "into the worker's bridge cache, the cold load BENCHMARKS.md's bridge tables measure. The assets "
        "page reads all 4,096 assets' metadata in one request and sorts them in the page: about 100-200 ms "
        "of it is the server building 4,096 response models (pydantic, about 40 us each). The copy's "
        "time is export (about 0.5 s), 72 MB over loopback twice, and PostgreSQL writing 4,096 rows "
        "of 12 KB and their events (about 2-3 s, one bulk INSERT each); this machine is shared, so runs "
        "vary by a second.",
        "",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        write_section(text, "console")
    return 0


if __name__ == "__main__":
    sys.exit(main())

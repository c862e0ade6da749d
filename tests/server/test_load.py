"""Load: simulated agents bridging and submitting against two server processes over one PostgreSQL.

One library starts two assets short of its budget, so most submissions merge. During the
run a checker reads the library every second through both servers: size <= k_max, the
listed assets agree with the submissions the page was read at (one snapshot), versions
never go back. Every bridge answer is checked (weights finite,
on the simplex). Afterwards: zero errors, every acknowledged submission counted, every
commit in the audit trail within budget, commit versions unique. Latency (p50/p99 per
second) and each server's RSS are sampled for RELIABILITY.md; nothing here asserts a time.

Reduced in the default suite (8 agents, 10 s); ASSETBRIDGE_RELIABILITY=full runs 32 agents
for 60 s (ASSETBRIDGE_LOAD_AGENTS / ASSETBRIDGE_LOAD_SECONDS override either).
"""

from __future__ import annotations

import asyncio
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pytest

from assetbridge.client import AssetBridgeClient, AsyncAssetBridgeClient
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.scale import scaled
from tests.support.stores import make_database_url

AGENTS = scaled(8, 32, env="ASSETBRIDGE_LOAD_AGENTS")
SECONDS = scaled(10.0, 60.0, env="ASSETBRIDGE_LOAD_SECONDS")
THINK_S = 0.02  # an agent's pause between requests
SUBMIT_SHARE = 0.1  # the rest are bridges
K_MAX, DIM, LEN = 32, 64, 4
WINDOW_S = max(2.0, SECONDS / 6)  # "start" and "end" figures: the first and last window after warm-up
RSS_GROWTH_LIMIT = 1.5  # end RSS / start RSS above this fails: a leak, not noise


@dataclass
class Run:
    started: float = field(default_factory=time.monotonic)
    requests: list[tuple[float, str, float]] = field(default_factory=list)  # (t, kind, seconds)
    errors: list[str] = field(default_factory=list)
    violations: list[str] = field(default_factory=list)
    acknowledged: list[int] = field(default_factory=list)  # library_version of each acknowledged submission
    rss: list[tuple[float, list[int]]] = field(default_factory=list)  # (t, kB per server)
    checks: int = 0

    def now(self) -> float:
        return time.monotonic() - self.started


def agent_stats(rng: np.random.Generator, center: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mean = center + 0.1 * rng.normal(size=DIM)
    return mean, rng.uniform(0.5, 1.5, size=DIM)


async def agent(i: int, url: str, key: str, run: Run, end: float) -> None:
    rng = np.random.default_rng(i)
    center = rng.normal(size=DIM)  # each robot's own environment
    async with AsyncAssetBridgeClient(url, api_key=key, retries=0, timeout=30) as client:
        while run.now() < end:
            mean, std = agent_stats(rng, center)
            kind = "submit" if rng.random() < SUBMIT_SHARE else "bridge"
            start = time.perf_counter()
            try:
                if kind == "submit":
                    prompt = rng.normal(size=(LEN, DIM))
                    answer = await client.submit_asset("fleet", prompt, mean, std, float(rng.uniform(0, 1)), f"r{i}")
                    run.acknowledged.append(answer.library_version)
                else:
                    answer = await client.bridge("fleet", mean, std)
                    weights = np.array(list(answer.weights.values()))
                    if not (np.isfinite(weights).all() and (weights >= -1e-9).all() and abs(weights.sum() - 1) < 1e-6):
                        run.violations.append(f"bridge weights off the simplex: {weights}")
            except Exception as exc:  # every failure is an error of the run
                run.errors.append(f"{kind}: {exc.__class__.__name__}: {exc}"[:300])
            run.requests.append((run.now(), kind, time.perf_counter() - start))
            await asyncio.sleep(THINK_S)


async def checker(urls: list[str], run: Run, end: float) -> None:
    clients = [AsyncAssetBridgeClient(u, api_key=ADMIN_KEY, retries=0, timeout=30) for u in urls]
    last_version = 0
    try:
        while run.now() < end:
            client = clients[run.checks % len(clients)]
            try:
                page = await client.list_assets("fleet", limit=500)
                lib = await client.get_library("fleet")  # read after the page: never an older version
            except Exception as exc:
                run.errors.append(f"check: {exc.__class__.__name__}: {exc}"[:300])
            else:
                run.checks += 1
                items = page.items  # one page holds the whole library (K_MAX < 500), read in one snapshot
                if not (lib.size <= K_MAX and len(items) <= K_MAX):
                    run.violations.append(f"over budget: size {lib.size}, listed {len(items)}")
                if sum(a.count for a in items) != page.library_submissions:
                    run.violations.append(f"counts {sum(a.count for a in items)} != {page.library_submissions}")
                if not lib.version >= page.library_version >= last_version:
                    run.violations.append(f"versions out of order: {last_version}, {page.library_version}, "
                                          f"{lib.version}")  # fmt: skip
                last_version = lib.version
            await asyncio.sleep(1.0)
    finally:
        for c in clients:
            await c.aclose()


async def rss_sampler(pids: list[int], run: Run, end: float) -> None:
    while run.now() < end:
        run.rss.append((run.now(), [rss_kb(pid) for pid in pids]))
        await asyncio.sleep(1.0)


def rss_kb(pid: int) -> int:
    with open(f"/proc/{pid}/status") as f:
        return next(int(line.split()[1]) for line in f if line.startswith("VmRSS:"))


async def drive(urls: list[str], keys: list[str], pids: list[int]) -> Run:
    run = Run()
    end = SECONDS
    await asyncio.gather(
        *(agent(i, urls[i % len(urls)], keys[i], run, end) for i in range(AGENTS)),
        checker(urls, run, end),
        rss_sampler(pids, run, end),
    )
    return run


def percentile_ms(values: list[float], q: float) -> float | None:
    return round(float(np.percentile(values, q)) * 1000, 2) if values else None


def window(run: Run, kind: str, lo: float, hi: float) -> list[float]:
    return [s for t, k, s in run.requests if k == kind and lo <= t < hi]


def per_second(run: Run) -> list[dict]:
    series = []
    for second in range(math.ceil(SECONDS)):
        row: dict = {"t": second}
        for kind in ("bridge", "submit"):
            took = window(run, kind, second, second + 1)
            row[kind] = {"n": len(took), "p50_ms": percentile_ms(took, 50), "p99_ms": percentile_ms(took, 99)}
        series.append(row)
    return series


def audit_trail(client: AssetBridgeClient) -> list[dict]:
    events, cursor = [], None
    while True:
        page = client.events("fleet", cursor=cursor, limit=500)
        events += [e.model_dump() for e in page.items]
        cursor = page.next_cursor
        if not cursor:
            return events


@pytest.mark.slow
def test_agents_under_load_see_no_errors_and_the_invariants_hold(request, tmp_path, figures):
    url = make_database_url("postgresql", tmp_path, request)
    servers = [ServerProcess(url), ServerProcess(url)]
    starters = [threading.Thread(target=s.start) for s in servers]
    for t in starters:
        t.start()
    for t in starters:
        t.join()
    try:
        with AssetBridgeClient(servers[0].url, api_key=ADMIN_KEY) as admin:
            admin.create_library("fleet", "load@1", dim=DIM, prompt_len=LEN, k_max=K_MAX)
            rng = np.random.default_rng(10_000)
            for _ in range(K_MAX - 2):  # two short of the budget
                admin.submit_asset("fleet", rng.normal(size=(LEN, DIM)), *agent_stats(rng, rng.normal(size=DIM)), 0.5)
            prefilled = admin.get_library("fleet").submissions
            # a key per robot, as a fleet runs (one key shared by 32 agents at full counts went over the
            # per-key submission limit, 600 a minute, and the run counted the 429s as errors)
            keys = [admin.create_key("agent", ["fleet"]).key for _ in range(AGENTS)]
            run = asyncio.run(drive([s.url for s in servers], keys, [s.proc.pid for s in servers]))
            lib = admin.get_library("fleet").model_dump()
            assets = [a.model_dump() for a in admin.list_assets("fleet", limit=500).items]
            events = audit_trail(admin)
    finally:
        for s in servers:
            s.stop()

    commits = [e for e in events if e["kind"] in ("asset_added", "asset_merged")]
    bridges = [s for _, k, s in run.requests if k == "bridge"]
    submits = [s for _, k, s in run.requests if k == "submit"]
    start_lo = WINDOW_S / 2  # skip the first half-window: connections and caches warming up
    rss_start = next(kb for t, kb in run.rss if t >= start_lo)
    rss_end = run.rss[-1][1]
    figures(
        "load",
        agents=AGENTS,
        seconds=SECONDS,
        servers=len(servers),
        think_ms=THINK_S * 1000,
        submit_share=SUBMIT_SHARE,
        library={"k_max": K_MAX, "dim": DIM, "prompt_len": LEN, "prefilled": prefilled},
        requests={"bridge": len(bridges), "submit": len(submits)},
        throughput_rps=round(len(run.requests) / SECONDS, 1),
        errors=len(run.errors),
        violations=len(run.violations),
        checks=run.checks,
        latency_ms={
            "bridge": {
                "p50": percentile_ms(bridges, 50),
                "p99": percentile_ms(bridges, 99),
                "p99_start": percentile_ms(window(run, "bridge", start_lo, start_lo + WINDOW_S), 99),
                "p99_end": percentile_ms(window(run, "bridge", SECONDS - WINDOW_S, SECONDS), 99),
            },
            "submit": {
                "p50": percentile_ms(submits, 50),
                "p99": percentile_ms(submits, 99),
                "p99_start": percentile_ms(window(run, "submit", start_lo, start_lo + WINDOW_S), 99),
                "p99_end": percentile_ms(window(run, "submit", SECONDS - WINDOW_S, SECONDS), 99),
            },
        },
        rss_mb={"start": [round(kb / 1024, 1) for kb in rss_start], "end": [round(kb / 1024, 1) for kb in rss_end]},
        series={"per_second": per_second(run), "rss_kb": run.rss},
    )
    assert run.errors == [], run.errors[:5]
    assert run.violations == [], run.violations[:5]
    assert run.checks >= SECONDS / 4
    assert len(submits) > 0 and len(bridges) > 0
    assert lib["submissions"] == prefilled + len(run.acknowledged)  # every ack counted, nothing else
    assert sum(a["count"] for a in assets) == lib["submissions"] and lib["size"] == len(assets) <= K_MAX
    assert all(e["detail"]["size"] <= K_MAX for e in commits)  # after every commit
    assert len(set(run.acknowledged)) == len(run.acknowledged)  # one commit, one version, across both servers
    for start_kb, end_kb in zip(rss_start, rss_end, strict=True):
        assert end_kb <= RSS_GROWTH_LIMIT * start_kb, f"RSS grew from {start_kb} kB to {end_kb} kB"

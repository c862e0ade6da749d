"""Where a K = 4,096 bridge's time goes, and two facts that decide what could make it faster.

    ./dev bench bridge_anatomy        # prints; BENCHMARKS.md ("Reading the bridge-cost table") cites it

The libraries and targets of bridge_scale (C = 768, 3 libraries x 20 targets, half outside the
hull, half near one asset), one BLAS thread:
- the split of the working-set solve (core.hull) by cProfile's cumulative times (the profiler adds
  its own cost to the milliseconds; the shares are what to read): the checks
  (Screen.gaps and .refine), the first ranking pass (Screen.estimates), adding and dropping members
  (_WorkingSet.add / .keep: gathers and Gram blocks), the sub-solves (bridge_weights); checks per bridge;
- how much a far target's support shares with the supports of the far targets before it (what a
  cache of recent supports could give);
- gap-safe screening: at each round's sub-solution w, with residual z = A w - b and f = J(w), the
  Frank-Wolfe gap G = nu - min_j g_j bounds ||z - z*||^2, and asset j is zero at the optimum when
  (c_j - b) . z - d_j sqrt(G) > f (d_j = ||c_j - b||); how many assets that removes, per round;
- shrinking (the same loop, in exact float64): after a check of every row, the next checks read only the
  rows with the lowest gaps at it while those hold violators; checks of every row, checks of the pool,
  and rows read per bridge (in units of K), against the plain loop;
- a sketched first set: the same problem solved on a random projection of the statistics to d dimensions;
  how much of the true support its support holds;
- the far and near ratios to the GEMV floor over several library seeds, each library and its targets drawn
  as bridge_scale draws them and timed in its loop (a GEMV, then a bridge, in turn).
"""

from __future__ import annotations

import argparse
import cProfile
import pstats
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from assetbridge.core import hull as hull_module  # noqa: E402
from assetbridge.core.bridge import bridge_weights  # noqa: E402
from benchmarks.bridge_scale import environments, filled_library, targets  # noqa: E402

K = 4096
PARTS = {  # (file suffix, function) -> part
    ("screen.py", "gaps"): "checks",
    ("screen.py", "refine"): "checks",
    ("screen.py", "estimates"): "first ranking",
    ("hull.py", "add"): "members",
    ("hull.py", "keep"): "members",
    ("bridge.py", "bridge_weights"): "sub-solves",
}


def libraries(count: int, n_targets: int) -> list[tuple[np.ndarray, np.ndarray, list[np.ndarray]]]:
    out = []
    for seed in range(count):
        rng = np.random.default_rng(seed)
        stats = environments(K, rng)
        out.append((stats, rng.uniform(0.2, 2.0, size=K), targets(stats, rng, n_targets)))
    return out


def split(hulls: list[hull_module.Hull], goals: list[list[np.ndarray]], lam: float, far: bool) -> dict[str, float]:
    """Each part's share of the solve time, and checks per bridge, for the far (or near) targets."""
    profile = cProfile.Profile()
    solves = 0
    for hull, mine in zip(hulls, goals, strict=True):
        for t in mine[0 if far else 1 :: 2]:
            profile.runcall(hull.solve, t, lam)
            solves += 1
    stats = pstats.Stats(profile).stats  # type: ignore[attr-defined]
    shares: dict[str, float] = {}
    total = checks = 0.0
    for (path, _, name), (_, calls, _, cumulative, _) in stats.items():
        if path.endswith("hull.py") and name == "solve":
            total += cumulative
        part = next((p for (suffix, fn), p in PARTS.items() if path.endswith(suffix) and name == fn), None)
        if part is not None:
            shares[part] = shares.get(part, 0.0) + cumulative
        if path.endswith("screen.py") and name == "gaps":
            checks += calls
    out = {part: seconds / total for part, seconds in shares.items()}
    out["ms per bridge"] = 1e3 * total / solves
    out["checks per bridge"] = checks / solves
    return out


def support_overlap(hull: hull_module.Hull, goals: list[np.ndarray], lam: float) -> list[float]:
    """For each far target after the first: the share of its support in the union of the earlier far supports."""
    seen: set[int] = set()
    shares = []
    for t in goals[0::2]:
        support = set(np.flatnonzero(hull.solve(t, lam).weights > 0).tolist())
        if seen:
            shares.append(len(support & seen) / len(support))
        seen |= support
    return shares


def safe_screening(stats: np.ndarray, u: np.ndarray, target: np.ndarray, lam: float) -> list[tuple[float, int]]:
    """A working-set loop in exact float64 (first set: the 64 nearest, then the 32 most violating per
    round, as core.hull); per round (the Frank-Wolfe gap, assets the sphere test removes)."""
    rows = stats.astype(np.float64)
    centred = rows - rows.mean(axis=0)
    b = target - rows.mean(axis=0)
    norms = np.einsum("ij,ij->i", centred, centred)
    distance = np.sqrt(np.maximum(norms - 2 * centred @ b + b @ b, 0.0))
    chosen = np.sort(np.argpartition(norms - 2 * centred @ b, 64)[:64])
    rounds = []
    for _ in range(20):
        sub = centred[chosen]
        w, _ = bridge_weights(sub @ sub.T, sub @ b, u[chosen], lam)
        z = w @ sub - b
        f = float(z @ z + lam * np.sum(u[chosen] * w * w))
        gradient = 2 * centred @ z
        gradient[chosen] += 2 * lam * u[chosen] * w
        nu = 2 * f + 2 * float(b @ z)  # the support's common gradient at a face minimiser
        gap = max(nu - float(gradient.min()), 0.0)
        removed = int(np.sum((centred - b) @ z - distance * np.sqrt(gap) > f))
        rounds.append((gap, removed))
        violating = np.setdiff1d(np.flatnonzero(gradient < nu - 1e-10 * abs(nu)), chosen)
        if not len(violating):
            return rounds
        entering = violating[np.argsort(gradient[violating])[:32]]
        chosen = np.union1d(chosen[w > 0], entering)
    return rounds


def _loop(
    centred: np.ndarray, u: np.ndarray, b: np.ndarray, first: np.ndarray, lam: float, pool_size: int = 0
) -> tuple[np.ndarray, int, int, float]:
    """The working-set loop in exact float64 (32 entering a round), shrinking to pool_size rows after each
    check of every row when pool_size > 0: (the support, checks of every row, checks of the pool, rows
    read / K)."""
    chosen, whole, pooled, read, pool = np.sort(first), 0, 0, 0, None
    while True:
        sub = centred[chosen]
        w, _ = bridge_weights(sub @ sub.T, sub @ b, u[chosen], lam)
        gradient = 2 * centred @ (w @ sub - b)
        gradient[chosen] += 2 * lam * u[chosen] * w
        level = float(np.mean(gradient[chosen][w > 0]))
        gap, tol = gradient - level, 1e-10 * abs(level)
        violating = np.array([], dtype=np.int64)
        if pool is not None:
            pooled, read = pooled + 1, read + len(pool)
            violating = np.setdiff1d(pool[gap[pool] < -tol], chosen)
            pool = pool if len(violating) else None
        if pool is None:
            whole, read = whole + 1, read + len(centred)
            violating = np.setdiff1d(np.flatnonzero(gap < -tol), chosen)
            pool = np.argsort(gap)[:pool_size] if pool_size else None
            if not len(violating):
                return chosen[w > 0], whole, pooled, read / len(centred)
        chosen = np.union1d(chosen[w > 0], violating[np.argsort(gap[violating])[:32]])


def shrinking(stats: np.ndarray, u: np.ndarray, goals: list[np.ndarray], lam: float, pool_size: int) -> np.ndarray:
    """Mean (checks of every row, checks of the pool, rows read / K) over the targets."""
    rows = stats.astype(np.float64)
    centred = rows - rows.mean(axis=0)
    norms = np.einsum("ij,ij->i", centred, centred)
    out = []
    for t in goals:
        b = t - rows.mean(axis=0)
        first = np.argpartition(norms - 2 * centred @ b, 64)[:64]
        out.append(_loop(centred, u, b, first, lam, pool_size)[1:])
    return np.mean(out, axis=0)


def sketched_overlap(stats: np.ndarray, u: np.ndarray, goals: list[np.ndarray], lam: float, d: int) -> float:
    """The mean share of each target's support that the support of the same problem on a Gaussian sketch of
    the statistics to d dimensions holds."""
    rows = stats.astype(np.float64)
    centred = rows - rows.mean(axis=0)
    projection = np.random.default_rng(1).normal(size=(centred.shape[1], d)) / np.sqrt(d)
    sketch = centred @ projection
    shares = []
    for t in goals:
        b = t - rows.mean(axis=0)
        bs = b @ projection
        near = np.argpartition(np.einsum("ij,ij->i", centred, centred) - 2 * centred @ b, 64)[:64]
        true = _loop(centred, u, b, near, lam)[0]
        near_s = np.argpartition(np.einsum("ij,ij->i", sketch, sketch) - 2 * sketch @ bs, 64)[:64]
        shares.append(len(np.intersect1d(true, _loop(sketch, u, bs, near_s, lam)[0])) / len(true))
    return float(np.mean(shares))


def ratios_over_seeds(seeds: int, n_targets: int, lam: float) -> list[tuple[float, float]]:
    """For each library seed: (far, near) cached-bridge p50 over the GEMV floor's p50, at K."""
    out = []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        library, stats, _, _, _ = filled_library(K, lam, rng)
        goals = targets(stats[:K], rng, n_targets)
        library.bridge(goals[0])
        matrix = np.ascontiguousarray(library.stats_matrix(), dtype=np.float32)
        ones = np.ones(matrix.shape[1], dtype=np.float32)
        floor: list[float] = []
        kinds: tuple[list[float], list[float]] = ([], [])
        for i, t in enumerate(goals):
            start = time.perf_counter()
            matrix @ ones
            floor.append(time.perf_counter() - start)
            start = time.perf_counter()
            library.bridge(t)
            kinds[i % 2].append(time.perf_counter() - start)  # targets() alternates: far, near
        gemv = statistics.median(floor)
        out.append((statistics.median(kinds[0]) / gemv, statistics.median(kinds[1]) / gemv))
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--libraries", type=int, default=3)
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--lam", type=float, default=0.4)
    parser.add_argument("--seeds", type=int, default=6, help="library seeds for the ratios to the GEMV floor")
    args = parser.parse_args()
    libs = libraries(args.libraries, args.targets)
    with threadpool_limits(1):
        hulls = [hull_module.Hull.of(stats, u) for stats, u, _ in libs]
        for hull, (_, _, goals) in zip(hulls, libs, strict=True):
            hull.solve(goals[0], args.lam)  # the codes and compiled loops, made once
        goals = [g for _, _, g in libs]
        print("| targets | ms per bridge | checks per bridge | checks | first ranking | members | sub-solves |")
        print("|---|---|---|---|---|---|---|")
        for far in (True, False):
            s = split(hulls, goals, args.lam, far)
            parts = " | ".join(
                f"{100 * s.get(p, 0.0):.0f}%" for p in ("checks", "first ranking", "members", "sub-solves")
            )
            print(f"| {'far' if far else 'near'} | {s['ms per bridge']:.2f} | {s['checks per bridge']:.1f} | {parts} |")
        for hull, (_, _, goals_of) in zip(hulls, libs, strict=True):
            shares = support_overlap(hull, goals_of, args.lam)
            print("far support shared with the earlier far supports:", " ".join(f"{100 * x:.0f}%" for x in shares))
        stats, u, goals_of = libs[0]
        for t in goals_of[:4]:
            rounds = safe_screening(stats, u, t, args.lam)
            print("gap-safe screening, per round (gap: assets removed):", ", ".join(f"{g:.2g}: {n}" for g, n in rounds))
        for pool_size in (0, 256, 1024):
            for label, start in (("far", 0), ("near", 1)):
                whole, pooled, read = shrinking(stats, u, goals_of[start::2], args.lam, pool_size)
                print(
                    f"shrinking to {pool_size} rows, {label} targets: {whole:.1f} checks of every row, "
                    f"{pooled:.1f} of the pool, {read:.2f} K rows read"
                )
        for d in (64, 256):
            share = sketched_overlap(stats, u, goals_of[0::2], args.lam, d)
            print(f"sketch to {d} dimensions: {100 * share:.0f}% of a far target's support in the sketch's")
        seeded = ratios_over_seeds(args.seeds, args.targets, args.lam)
        print(
            f"far / near x GEMV over library seeds 0-{args.seeds - 1}:",
            ", ".join(f"{f:.2f} / {n:.2f}" for f, n in seeded),
            f"(median far {float(np.median([f for f, _ in seeded])):.2f}, near {float(np.median([n for _, n in seeded])):.2f})",
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())

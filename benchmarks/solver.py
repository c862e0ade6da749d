"""Bridge solver timings: exact vs paper vs quadprog vs cvxpy, as ratios from one run.

    ./dev bench solver            # writes the "Bridge solver" section of BENCHMARKS.md

Problems are libraries of realistic statistics: environments near one source,
shifted along shared directions, targets outside the hull so that weights clip
(the case where exact and paper differ). Each method solves the same problems;
times are medians over repeats of the full solve from raw statistics (Gram
matrix included), and the cached path (Gram precomputed, as the server and
Library run it) is timed separately.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the tests package: its reference solvers
from assetbridge.core import Library, LibrarySpec, solve_bridge  # noqa: E402
from tests.support.reference_qp import objective, quadprog_weights  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def make_problem(k: int, c: int, rng: np.random.Generator):
    base_mean, base_std = rng.normal(size=c), rng.uniform(0.5, 1.5, size=c)
    directions = rng.normal(size=(8, c))
    mixes = rng.dirichlet(np.full(8, 0.3), size=k)
    means = base_mean + 0.3 * mixes @ directions + 0.1 * rng.normal(size=(k, c))
    stds = base_std * rng.uniform(0.8, 1.2, size=(k, c))
    target = np.r_[
        base_mean + 0.3 * rng.dirichlet(np.ones(8)) @ directions + 0.15 * rng.normal(size=c),
        base_std * rng.uniform(0.8, 1.2, size=c),
    ]
    return np.hstack([means, stds]), target, rng.uniform(0.2, 2.0, size=k)


def cvxpy_weights(stats, target, u, lam):
    import cvxpy as cp

    w = cp.Variable(stats.shape[0])
    cost = cp.sum_squares(stats.T @ w - target) + lam * cp.sum(cp.multiply(u, cp.square(w)))
    cp.Problem(cp.Minimize(cost), [cp.sum(w) == 1, w >= 0]).solve()
    return np.maximum(np.asarray(w.value), 0) / np.maximum(np.asarray(w.value), 0).sum()


def time_call(fn, repeats: int) -> float:
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)


def bench_shape(k: int, c: int, problems: int, repeats: int, lam: float, rng) -> dict:
    cases = [make_problem(k, c, rng) for _ in range(problems)]
    methods = {
        "exact": lambda s, t, u: solve_bridge(s, t, u, lam, "exact").weights,
        "paper": lambda s, t, u: solve_bridge(s, t, u, lam, "paper").weights,
        "quadprog": lambda s, t, u: quadprog_weights(s, t, u, lam),
        "cvxpy": lambda s, t, u: cvxpy_weights(s, t, u, lam),
    }
    times = {name: [] for name in methods}
    gaps = {name: [] for name in methods}
    clipped = []
    for stats, target, u in cases:
        j = {}
        for name, fn in methods.items():
            reps = max(3, repeats // 20) if name == "cvxpy" else repeats
            times[name].append(time_call(lambda fn=fn, s=stats, t=target, w=u: fn(s, t, w), reps))
            j[name] = objective(stats, target, u, lam, fn(stats, target, u))
        best = min(j.values())
        for name in methods:
            gaps[name].append(j[name] / best - 1)
        closed = solve_bridge(stats, target, u, lam, "paper").weights
        clipped.append(int((closed == 0).sum()))
    # cached path: what a bridge request costs once the library's matrices are cached
    library = Library(LibrarySpec(dim=c, prompt_len=4, k_max=k, lam=lam))
    stats, target, u = cases[0]
    for i in range(k):
        library.submit(rng.normal(size=(4, c)), stats[i], u[i])
    cached = {m: time_call(lambda m=m: library.bridge(target, m), repeats) for m in ("exact", "paper")}
    return {
        "times": {name: statistics.median(v) for name, v in times.items()},
        "gaps": {name: max(v) for name, v in gaps.items()},
        "mean_gap_paper": statistics.mean(gaps["paper"]),
        "clipped": statistics.mean(clipped),
        "cached": cached,
    }


def render(results: dict, args) -> str:
    lines = [
        "## Bridge solver",
        "",
        f"Command: `./dev bench solver` (problems={args.problems}, repeats={args.repeats}, lambda={args.lam}, seed={args.seed}); "
        f"one run on {platform.machine()} / {platform.python_version()}, numpy {np.__version__}.",
        "Median time of one full solve from raw statistics (Gram matrix included), as a ratio to `paper`; "
        "`J gap` is the worst relative excess of J over the best method on the same problems.",
        "",
        "| K | C | method | time (us) | x paper | worst J gap |",
        "|---|---|---|---|---|---|",
    ]
    for (k, c), r in results.items():
        paper = r["times"]["paper"]
        for name in ("exact", "paper", "quadprog", "cvxpy"):
            t = r["times"][name]
            lines.append(f"| {k} | {c} | {name} | {1e6 * t:.0f} | {t / paper:.2f} | {r['gaps'][name]:.2e} |")
    lines += [
        "",
        "Cached path (Library.bridge: Gram and prompts cached per library version; one A^T b, a K x K solve, one K x L*C product):",
        "",
    ]
    lines += ["| K | C | exact (us) | paper (us) | exact / paper |", "|---|---|---|---|---|"]
    for (k, c), r in results.items():
        e, p = r["cached"]["exact"], r["cached"]["paper"]
        lines.append(f"| {k} | {c} | {1e6 * e:.0f} | {1e6 * p:.0f} | {e / p:.2f} |")
    lines += [""]
    for (k, _c), r in results.items():
        lines.append(
            f"- K={k}: the paper's clip zeroes {r['clipped']:.1f} of {k} weights on average and its J is "
            f"{100 * r['mean_gap_paper']:.2f}% above the exact minimum (worst {100 * r['gaps']['paper']:.2f}%)."
        )
    return "\n".join(lines) + "\n"


def write_section(text: str, name: str = "solver", path: Path = ROOT / "BENCHMARKS.md") -> None:
    """Replace one benchmark's section of BENCHMARKS.md, keeping the others."""
    start, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    block = f"{start}\n{text}{end}"
    old = (
        path.read_text()
        if path.exists()
        else "# Benchmarks\n\nNumbers from one run each; the command that made them is given with every table.\n"
    )
    if start in old:
        head, rest = old.split(start, 1)
        new = head + block + rest.split(end, 1)[1]
    else:
        new = old.rstrip("\n") + "\n\n" + block + "\n"
    path.write_text(new)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--problems", type=int, default=10)
    parser.add_argument("--repeats", type=int, default=200)
    parser.add_argument("--lam", type=float, default=0.4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    results = {}
    for k, c in ((32, 768), (256, 768)):
        print(f"K={k}, C={c} ...", flush=True)
        results[(k, c)] = bench_shape(k, c, args.problems, args.repeats, args.lam, rng)
    text = render(results, args)
    print(text)
    if not args.no_write:
        write_section(text)
        print("wrote BENCHMARKS.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

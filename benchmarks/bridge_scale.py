"""Bridge cost against library size: the working-set exact solve, the full solve, the paper's clip.

    ./dev bench bridge_scale          # writes the "Bridge cost vs library size" section of BENCHMARKS.md
                                      # and reports/bridge_scale.png

Libraries of K assets at C = 768 (DUET's width), float32 statistics as a library stores
them: environments near one source, shifted along shared directions. For each K, 20
targets (half outside the hull, half near one asset), one BLAS thread:
- cached: core.Library.bridge with its hull current (what a server process answers);
- after a submission: a merge into the library, then the bridge (the hull is updated, not rebuilt);
- full exact: the active set over the whole Gram matrix (core.bridge.bridge_weights), and the
  paper's clipped closed form over all K, where they run in reasonable time (K <= 1,024);
- J of the working-set answer against the full solve's, and memory against the float32 footprint;
- an agent's next bridge: its target moved by MOVED of its distance from the library's mean, in a
  random direction (the median move of an aligning agent's consecutive DigitNav-C windows was 2.8%
  of its distance from the source), answered from the remembered support of its previous answer;
- the library's centre: a bridge to the mean of its statistics, which mixes nearly every asset (the
  penalty spreads the weight), the working set's worst case; once, up to CENTRE_MAX_K;
- the floor: one float32 GEMV of the library's (K, 2C) statistics (a bridge must read them at least once),
  timed before each cached bridge, and each bridge as a multiple of it ("GEMV-equivalents").
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from assetbridge.core import Library, LibrarySpec  # noqa: E402
from assetbridge.core.bridge import bridge_weights, evaluate_bridge  # noqa: E402
from assetbridge.schemas import BridgeResponse  # noqa: E402
from benchmarks.solver import write_section  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
C, L = 768, 4
SIZES = (32, 128, 256, 512, 1024, 2048, 4096, 8192, 16384)
FULL_MAX_K = 1024
MOVED = 0.03
CENTRE_MAX_K = 4096  # the centre's bridge is O(K^3) (every asset in the support): 6 s at 4,096 here


def environments(k: int, rng: np.random.Generator) -> np.ndarray:
    base_mean, base_std = rng.normal(size=C), rng.uniform(0.5, 1.5, size=C)
    directions = rng.normal(size=(8, C))
    means = base_mean + 0.3 * rng.dirichlet(np.full(8, 0.3), size=k) @ directions + 0.1 * rng.normal(size=(k, C))
    stds = base_std * rng.uniform(0.8, 1.2, size=(k, C))
    return np.hstack([means, stds]).astype(np.float32)


def targets(stats: np.ndarray, rng: np.random.Generator, n: int) -> list[np.ndarray]:
    out = []
    for i in range(n):
        if i % 2:  # near one environment of the library
            out.append(stats[rng.integers(len(stats))].astype(np.float64) + 0.02 * rng.normal(size=2 * C))
        else:  # a new environment, outside the hull
            out.append(stats.mean(axis=0).astype(np.float64) + 0.15 * rng.normal(size=2 * C))
    return out


def centre_target(stats: np.ndarray) -> np.ndarray:
    return stats.astype(np.float64).mean(axis=0)


def full_solve(stats: np.ndarray, target: np.ndarray, u: np.ndarray, lam: float, method: str):
    exact = stats.astype(np.float64)
    centered = exact - exact.mean(axis=0)
    weights, _ = bridge_weights(centered @ centered.T, centered @ (target - exact.mean(axis=0)), u, lam, method)  # type: ignore[arg-type]
    return evaluate_bridge(exact, target, u, lam, weights)


def timed(fn) -> tuple[float, object]:
    start = time.perf_counter()
    out = fn()
    return time.perf_counter() - start, out


def filled_library(
    k: int, lam: float, rng: np.random.Generator
) -> tuple[Library, np.ndarray, np.ndarray, np.ndarray, float]:
    """A library of k assets at its budget, and 16 more drawn the same way for merges: (library, stats,
    uncertainties and prompts of all k + 16, the seconds its k submissions took)."""
    stats = environments(k + 16, rng)
    u = rng.uniform(0.2, 2.0, size=k + 16)
    library = Library(LibrarySpec(dim=C, prompt_len=L, k_max=k, lam=lam))
    prompts = rng.normal(size=(k + 16, L, C)).astype(np.float32)
    fill_start = time.perf_counter()
    for i in range(k):
        library.submit(prompts[i], stats[i], float(u[i]))
    return library, stats, u, prompts, time.perf_counter() - fill_start


def bench_size(k: int, n_targets: int, lam: float, rng: np.random.Generator) -> dict:
    library, stats, u, prompts, fill_s = filled_library(k, lam, rng)
    goals = targets(stats[:k], rng, n_targets)
    build_s, _ = timed(lambda: library.bridge(goals[0]))  # the hull, built once
    matrix = np.ascontiguousarray(library.stats_matrix(), dtype=np.float32)
    ones = np.ones(matrix.shape[1], dtype=np.float32)
    cached, floor = [], []
    for t in goals:  # the floor in turn with the bridges, so both meet the machine in the same state
        floor.append(timed(lambda: matrix @ ones)[0])
        cached.append(timed(lambda t=t: library.bridge(t))[0])
    centre = stats[:k].astype(np.float64).mean(axis=0)
    following = []
    for t in goals[:8]:
        library.bridge(t)  # the agent's previous bridge
        step = rng.normal(size=t.shape)
        moved = t + MOVED * np.linalg.norm(t - centre) * step / np.linalg.norm(step)
        following.append(timed(lambda m=moved: library.bridge(m))[0])
    centre_ms = None
    if k <= CENTRE_MAX_K:
        centre_s, centre = timed(lambda: library.bridge(centre_target(stats[:k])))
        centre_ms, centre_support = 1e3 * centre_s, sum(1 for w in centre.weights.values() if w > 0)
    after, beside = [], []  # new targets (a remembered answer would start the solve), far and near in turn
    for i in range(n_targets):  # each after a merge (the library is at its budget), beside one of its kind without
        unchanged, changed = targets(stats[:k], rng, 4)[i % 2 :: 2]
        beside.append(timed(lambda t=unchanged: library.bridge(t))[0])
        j = k + i % 16
        library.submit(prompts[j], stats[j], float(u[j]))
        after.append(timed(lambda t=changed: library.bridge(t))[0])
    row = {
        "k": k,
        "fill_per_submission_ms": 1e3 * fill_s / k,
        "build_ms": 1e3 * build_s,
        "cached_p50_ms": 1e3 * statistics.median(cached),
        "far_p50_ms": 1e3 * statistics.median(cached[0::2]),  # targets() alternates: outside the hull, near one
        "near_p50_ms": 1e3 * statistics.median(cached[1::2]),
        "cached_p99_ms": 1e3 * float(np.quantile(cached, 0.99)),
        "after_submit_p50_ms": 1e3 * statistics.median(after),
        "after_submit_ratio": statistics.median(a / b for a, b in zip(after, beside, strict=True)),
        "next_p50_ms": 1e3 * statistics.median(following),
        **({} if centre_ms is None else {"centre_ms": centre_ms, "centre_support": centre_support}),
        "gemv_ms": 1e3 * statistics.median(floor),
    }
    for shown in ("all", "support"):  # the answer on the wire (base64 tensors): its size and encoding time
        answers = [BridgeResponse.from_bridge(library.bridge(t, weights=shown), "b64") for t in goals[:8]]
        encode = [timed(lambda a=a: a.model_dump_json())[0] for a in answers]
        row[f"answer_{shown}_kb"] = statistics.median(len(a.model_dump_json()) for a in answers) / 1e3
        row[f"encode_{shown}_ms"] = 1e3 * statistics.median(encode)
    hull = library.hull()
    footprint = k * (L * C + 2 * C + 2) * 4
    assets = sum(a.prompt.nbytes + a.stats.nbytes + 16 for a in library.assets)
    row["memory_x_float32"] = (assets + hull.nbytes() + library.stacked_nbytes()) / footprint
    if k <= FULL_MAX_K:
        current = library.stats_matrix()
        uu = np.array([a.uncertainty for a in library.assets])
        full, paper, gaps = [], [], []
        for t in goals[: max(4, n_targets // 4)]:
            seconds, answer = timed(lambda t=t: full_solve(current, t, uu, lam, "exact"))
            full.append(seconds)
            paper.append(timed(lambda t=t: full_solve(current, t, uu, lam, "paper"))[0])
            mine = library.bridge(t).objective
            gaps.append(abs(mine - answer.objective) / answer.objective)  # type: ignore[attr-defined]
        middle = centre_target(current)  # and the centre's (the largest support)
        answer = full_solve(current, middle, uu, lam, "exact")
        gaps.append(abs(library.bridge(middle).objective - answer.objective) / answer.objective)  # type: ignore[attr-defined]
        row.update(full_p50_ms=1e3 * statistics.median(full), paper_p50_ms=1e3 * statistics.median(paper))
        row["worst_relative_J_gap"] = max(gaps)
    return row


def render(rows: list[dict], args) -> str:
    lines = [
        "## Bridge cost vs library size",
        "",
        f"Command: `./dev bench bridge_scale` (targets={args.targets}, lambda={args.lam}, seed={args.seed}, one BLAS "
        f"thread); one run on {platform.machine()} / {platform.python_version()}, numpy {np.__version__}. C = 768, L = 4, "
        "float32 statistics. `cached`: core.Library.bridge with its hull current; `after submit`: a merge, then the "
        "bridge, and the median of its time over that of a bridge of the same kind of target (outside the hull, or "
        "near one asset) made just before on the unchanged library; `GEMV`: one float32 product of the (K, 2C) "
        "statistics with a vector, the floor a bridge cannot go "
        "below, timed before each cached bridge (its p50); `x GEMV`: the cached p50 of the targets outside the hull / near one asset over "
        "it (the two kinds take 5 and 3 checks: the p50 of all falls between them); `next`: an agent's next bridge, its target "
        f"moved by {MOVED:.0%} of its distance from the library's mean (started from its previous answer's "
        "support); `centre`: one bridge to the mean of the library's statistics, which mixes nearly every asset "
        "(its support in brackets), the working set's worst case; `full exact` and `paper`: one solve over all K "
        "(run up to K = 1,024); `J gap`: the working-set answer (the centre's included) against the full solve; "
        "`memory`: assets, hull and stacked prompts over the float32 footprint K (L C + 2C + 2) x 4 bytes; "
        "`answer`: the JSON of a BridgeResponse (base64 tensors) listing every asset's weight / the support's "
        '(`"weights": "support"`), in KB, and its encoding time (pydantic).',
        "",
        "| K | cached p50 (ms) | cached p99 (ms) | after submit p50 (ms) | after submit / cached | GEMV (ms) "
        "| x GEMV far / near | next p50 (ms) | next x GEMV | centre (ms) [support] | full exact p50 (ms) | paper p50 (ms) "
        "| J gap | memory x float32 | fill (ms / submission) | answer all / support (KB) | encode all / support (ms) |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        full = f"{r['full_p50_ms']:.1f}" if "full_p50_ms" in r else "not run"
        paper = f"{r['paper_p50_ms']:.1f}" if "paper_p50_ms" in r else "refused"
        gap = f"{r['worst_relative_J_gap']:.1e}" if "worst_relative_J_gap" in r else "-"
        centre = f"{r['centre_ms']:.0f} [{r['centre_support']}]" if "centre_ms" in r else "not run"
        lines.append(
            f"| {r['k']} | {r['cached_p50_ms']:.2f} | {r['cached_p99_ms']:.2f} | {r['after_submit_p50_ms']:.2f} | "
            f"{r['after_submit_ratio']:.2f} | {r['gemv_ms']:.3f} | "
            f"{r['far_p50_ms'] / r['gemv_ms']:.1f} / {r['near_p50_ms'] / r['gemv_ms']:.1f} | {r['next_p50_ms']:.2f} | "
            f"{r['next_p50_ms'] / r['gemv_ms']:.1f} | "
            f"{centre} | {full} | "
            f"{paper} | {gap} | {r['memory_x_float32']:.2f} | {r['fill_per_submission_ms']:.2f} | "
            f"{r['answer_all_kb']:.1f} / {r['answer_support_kb']:.1f} | {r['encode_all_ms']:.3f} / {r['encode_support_ms']:.3f} |"
        )
    lines += ["", "![bridge p50 and p99 against K, and a cached library's memory](reports/bridge_scale.png)", ""]
    return "\n".join(lines) + "\n"


def plot(rows: list[dict], path: Path) -> None:
    """Left: bridge p50 (and the cached path's p99) against K; right: the memory a cached library holds."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax, mem) = plt.subplots(1, 2, figsize=(10, 4), gridspec_kw={"width_ratios": [3, 2]})
    ks = [r["k"] for r in rows]
    ax.plot(ks, [r["cached_p50_ms"] for r in rows], "o-", label="exact, cached (working set above K = 128)")
    ax.plot(
        ks, [r["cached_p99_ms"] for r in rows], "o", color="C0", alpha=0.4, ls=(0, (1, 2)), label="exact, cached, p99"
    )
    ax.plot(ks, [r["after_submit_p50_ms"] for r in rows], "s--", label="exact, first bridge after a submission")
    ax.plot(ks, [r["next_p50_ms"] for r in rows], "d-.", label=f"exact, an agent's next bridge (moved {MOVED:.0%})")
    central = [r for r in rows if "centre_ms" in r]
    ax.plot(
        [r["k"] for r in central],
        [r["centre_ms"] for r in central],
        "x-",
        color="C7",
        label="exact, the library's centre",
    )
    ax.plot(ks, [r["gemv_ms"] for r in rows], "k:", label="floor: one float32 GEMV of the statistics")
    full = [r for r in rows if "full_p50_ms" in r]
    ax.plot([r["k"] for r in full], [r["full_p50_ms"] for r in full], "^-", label="exact, whole library at once")
    ax.plot([r["k"] for r in full], [r["paper_p50_ms"] for r in full], "v:", label="paper's clip, whole library")
    footprint = [r["k"] * (L * C + 2 * C + 2) * 4 / 2**20 for r in rows]
    mem.plot(ks, [r["memory_x_float32"] * f for r, f in zip(rows, footprint, strict=True)], "o-", label="held (MiB)")
    mem.plot(ks, footprint, "k:", label="float32 footprint (MiB)")
    mem.plot(ks, [2 * f for f in footprint], color="0.6", ls="--", lw=0.8, label="2x the footprint (the goal)")
    for axes, xlabel, ylabel in (
        (ax, "assets in the library (K), C = 768", "bridge p50 (ms), one BLAS thread"),
        (mem, "assets in the library (K)", "memory of a cached library (MiB)"),
    ):
        axes.set_xscale("log", base=2)
        axes.set_yscale("log")
        axes.set_xlabel(xlabel)
        axes.set_ylabel(ylabel)
        axes.grid(True, which="both", alpha=0.3)
        axes.legend(fontsize=7)
    fig.tight_layout()
    path.parent.mkdir(exist_ok=True)
    fig.savefig(path, dpi=120)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--targets", type=int, default=20)
    parser.add_argument("--lam", type=float, default=0.4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--sizes", type=int, nargs="*", default=list(SIZES))
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    rng = np.random.default_rng(args.seed)
    rows = []
    with threadpool_limits(1):
        for k in args.sizes:
            print(f"K={k} ...", flush=True)
            rows.append(bench_size(k, args.targets, args.lam, rng))
            print(rows[-1], flush=True)
    text = render(rows, args)
    print(text)
    if not args.no_write:
        write_section(text, "bridge_scale")
        plot(rows, ROOT / "reports" / "bridge_scale.png")
        print("wrote BENCHMARKS.md and reports/bridge_scale.png")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Fresh-seed check of BabyAI-C's unsupervised result: our default against the frozen policy and Tent on new streams.

The main run (reports/babyai.md) is seed 0. This walks the same methods on the streams of other seeds
(new domains of the same families, new layouts) and writes reports/babyai_seed_check.md, so that a
difference the main run shows can be told from the spread between streams. Nothing is chosen here.

    .venv/bin/python benchmarks/babyai_seed_check.py --seeds 1 2
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

from assetbridge.digitnav.pools import worker_pool

# Our default with the entropy test (2026-12-18 to 2026-12-25), from this script's earlier reports
ENTROPY_TEST = {
    "GoToLocal": "+37.9 [+31.7, +44.6] on val and +19.4 [+14.4, +24.6] on test",
    "GoToObjMazeS4R2": "+18.8 [+10.4, +27.1] on val and +13.9 [+5.6, +22.9] on test",
}


def walk(task) -> tuple[str, str, int, list[dict]]:
    method, split, seed, level = task
    from assetbridge.babyai import bench

    config = replace(bench.BenchConfig.for_level(level), seed=seed)
    if method == "library":  # a fresh agent bridging from the library our default built on other episodes
        return method, split, seed, bench.run_unsupervised_library(split, config)["rows"]
    return method, split, seed, bench.run_method(method, split, config)["rows"]


def parser_for(description: str, report: str) -> argparse.ArgumentParser:
    """The arguments of a fresh-seed check (this one and babyai_fleet_check): seeds, workers, level, out."""
    parser = argparse.ArgumentParser(description=description)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--level", default="GoToLocal")
    parser.add_argument("--out", type=Path, default=None, help=f"default reports/{report}[-<level>].md")
    return parser


def parse(parser: argparse.ArgumentParser, report: str, argv) -> argparse.Namespace:
    """The arguments, with the report's path made from the level when --out is not given."""
    args = parser.parse_args(argv)
    suffix = "" if args.level == "GoToLocal" else f"-{args.level.lower()}"
    args.out = args.out or Path(f"reports/{report}{suffix}.md")
    return args


def main(argv=None) -> int:
    parser = parser_for(__doc__.splitlines()[0], "babyai_seed_check")
    parser.add_argument(
        "--with-library",
        action="store_true",
        help="also the unsupervised library: a fresh agent bridging from what our default built on other episodes",
    )
    args = parse(parser, "babyai_seed_check", argv)
    from assetbridge.digitnav.stats import difference_text as diff

    start = time.perf_counter()
    methods = ("source", "ours", "tent", *(("library",) if args.with_library else ()))
    tasks = [(m, s, seed, args.level) for seed in args.seeds for s in ("val", "test") for m in methods]
    with worker_pool(args.workers) as pool:
        rows = {(m, s, seed): r for m, s, seed, r in pool.imap_unordered(walk, tasks)}
    minutes = (time.perf_counter() - start) / 60

    lines = [
        f"# Fresh-seed check of BabyAI-C's unsupervised result ({args.level})",
        "",
        f"Command: `python benchmarks/babyai_seed_check.py --seeds {' '.join(map(str, args.seeds))} --level {args.level} "
        f"--workers {args.workers}{' --with-library' if args.with_library else ''}` ({minutes:.1f} min, "
        f"{args.workers} workers). Our default against the frozen policy and Tent, paired episodes, 95% bootstrap over "
        "visits; each seed draws new domains of the same families and new layouts. Seed 0 is the main run "
        "(reports/babyai*.md). The pooled rows keep each seed's visits apart (resampled within the pool).",
        "",
        "Our default is the alignment mode with the prior test since 2026-12-25 (babyai.bench.ALIGNED). With the "
        f"entropy test (the default from 2026-12-18) it gave, on seeds 1 and 2 pooled, {ENTROPY_TEST[args.level]}. "
        "The default before that (entropy + KL optimisation of token maps) gave, on GoToLocal's seeds 1 and 2, +16.7 "
        "and -5.8 on val and +0.4 and -5.8 on test: a tie.",
        "",
        "| seed | split | frozen SR | ours SR | Tent SR | Δ SR (ours - frozen) | ours - Tent | episodes |"
        + (" unsupervised library - frozen |" if args.with_library else ""),
        "|---|---|---|---|---|---|---|---|" + ("---|" if args.with_library else ""),
    ]
    for seed in args.seeds:
        for split in ("val", "test"):
            src, ours, tent = (rows[(m, split, seed)] for m in methods[:3])
            sr = [100 * sum(r["success"] for r in x) / len(x) for x in (src, ours, tent)]
            extra = f" {diff(rows[('library', split, seed)], src)} |" if args.with_library else ""
            lines.append(
                f"| {seed} | {split} | {sr[0]:.1f} | {sr[1]:.1f} | {sr[2]:.1f} | {diff(ours, src)} | {diff(ours, tent)} "
                f"| {len(src)} |" + extra
            )
    for split in ("val", "test"):

        def pooled(m: str, split: str = split) -> list[dict]:
            return [{**r, "visit": f"{seed}/{r['visit']}"} for seed in args.seeds for r in rows[(m, split, seed)]]

        src, ours, tent = (pooled(m) for m in methods[:3])
        extra = f" {diff(pooled('library'), src)} |" if args.with_library else ""
        lines.append(
            f"| pooled {'+'.join(map(str, args.seeds))} | {split} | | | | {diff(ours, src)} | {diff(ours, tent)} "
            f"| {len(src)} |" + extra
        )
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Fresh-seed check of BabyAI-C's fleet result: a shared library on a live server against each robot alone.

The main run (reports/babyai*.md) walks the fleet once, on seed 0's test stream. This walks the same
comparison (`babyai.bench.run_fleet`: agents with our default take the stream's visits in turn, sharing
one library over HTTP, beside the same agents each with a library of its own, on the same episodes) on
the streams of other seeds and on both splits, and writes reports/babyai_fleet_check[-<level>].md, so
that the fleet's difference can be told from the spread between streams. Nothing is chosen here.

    .venv/bin/python benchmarks/babyai_fleet_check.py --seeds 1 2
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace

from babyai_seed_check import parse, parser_for

from assetbridge.digitnav.pools import worker_pool


def walk(task) -> tuple[str, int, dict]:
    split, seed, level, candidates = task
    from assetbridge.babyai import bench

    config = replace(bench.BenchConfig.for_level(level), seed=seed)
    agent_config = None if candidates is None else replace(bench.ALIGNED, candidates=tuple(candidates))
    return split, seed, bench.run_fleet(split, config, agent_config=agent_config)


def main(argv=None) -> int:
    parser = parser_for(__doc__.splitlines()[0], "babyai_fleet_check")
    parser.add_argument("--splits", nargs="+", default=["val", "test"], choices=["val", "test"])
    parser.add_argument(
        "--candidates",
        nargs="+",
        default=None,
        choices=["align", "bridge", "nearest"],
        help="the agents' candidates instead of our default's (the report's name gains them)",
    )
    args = parse(parser, "babyai_fleet_check", argv)
    if args.candidates is not None and args.out.name.startswith("babyai_fleet_check"):
        args.out = args.out.with_name(args.out.stem + "-" + "+".join(args.candidates) + ".md")
    from assetbridge.digitnav.stats import interval_text, paired_difference

    start = time.perf_counter()
    tasks = [(s, seed, args.level, args.candidates) for seed in args.seeds for s in args.splits]
    with worker_pool(args.workers) as pool:
        results = {(s, seed): r for s, seed, r in pool.imap_unordered(walk, tasks)}
    minutes = (time.perf_counter() - start) / 60

    def sr(rows: list[dict]) -> str:
        return f"{100 * sum(r['success'] for r in rows) / len(rows):.1f}"

    def diff(a: list[dict], b: list[dict]) -> str:
        return interval_text(paired_difference(a, b), signed=True)

    lines = [
        f"# Fresh-seed check of BabyAI-C's fleet result ({args.level})",
        "",
        f"Command: `python benchmarks/babyai_fleet_check.py --seeds {' '.join(map(str, args.seeds))} "
        f"--splits {' '.join(args.splits)} --level {args.level} --workers {args.workers}"
        + (f" --candidates {' '.join(args.candidates)}" if args.candidates else "")
        + f"` ({minutes:.1f} min). "
        "Each seed draws new domains of the same families and new layouts; 3 agents with our default take the "
        "stream's visits in turn, sharing one library on a real server on loopback, and the same agents each with "
        "a library of its own walk the same episodes. A late joiner starts from the fleet's library on later rounds "
        "of the same domains, beside a fresh agent and the frozen policy on the same episodes. Paired differences, "
        "95% bootstrap over visits. Seed 0's test stream is the main run (reports/babyai*.md).",
        "",
        "| seed | split | frozen SR (late rounds) | alone SR | fleet SR | fleet - alone | late joiner - fresh "
        "| fresh - frozen | library size | episodes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in args.seeds:
        for split in args.splits:
            r = results[(split, seed)]
            lines.append(
                f"| {seed} | {split} | {sr(r['late_source'])} | {sr(r['alone'])} | {sr(r['fleet'])} "
                f"| {diff(r['fleet'], r['alone'])} | {diff(r['late'], r['fresh'])} "
                f"| {diff(r['fresh'], r['late_source'])} | {r['library_size']} | {len(r['fleet'])} |"
            )
    pooled_fleet = [dict(x, visit=f"{k}/{x['visit']}") for k, r in results.items() for x in r["fleet"]]
    pooled_alone = [dict(x, visit=f"{k}/{x['visit']}") for k, r in results.items() for x in r["alone"]]
    lines += ["", f"Pooled over every stream above: fleet - alone {diff(pooled_fleet, pooled_alone)} SR."]
    args.out.write_text("\n".join(lines) + "\n")
    # every episode's row, for paired comparisons between variants (the same episodes in every variant)
    rows = {f"{split}/{seed}": r for (split, seed), r in results.items()}
    args.out.with_suffix(".json").write_text(json.dumps(rows, default=str))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Fresh-seed check of the fleet result: a shared library on a live server against each robot alone.

The main run (reports/babyai*.md) walks the fleet once, on seed 0's test stream. This walks the same
comparison (`babyai.bench.run_fleet`: agents with our default take the stream's visits in turn, sharing
one library over HTTP, beside the same agents each with a library of its own, on the same episodes) on
the streams of other seeds and on both splits, and writes reports/babyai_fleet_check[-<level>].md, so
that the fleet's difference can be told from the spread between streams. With `--bench digitnav` the same
for DigitNav-C v2 (`digitnav.bench.run_fleet`, its splits; reports/digitnav_fleet_check.md). `--candidates`
walks agents with other candidates than our default's (reports/*_fleet_check-<candidates>.md), on the same
episodes; each report's JSON holds every episode's row, so variants can be paired.

    .venv/bin/python benchmarks/babyai_fleet_check.py --seeds 1 2
    .venv/bin/python benchmarks/babyai_fleet_check.py --bench digitnav --splits val_seen val_unseen
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from babyai_seed_check import parse, parser_for

from assetbridge.client.agent import CANDIDATES
from assetbridge.digitnav.pools import worker_pool

SPLITS = {"babyai": ("val", "test"), "digitnav": ("val_seen", "val_unseen", "test_unseen")}


def walk(task) -> tuple[str, int, dict]:
    benchmark, split, seed, level, candidates, window = task
    from assetbridge.babyai import bench
    from assetbridge.digitnav.methods import OURS

    default = OURS if benchmark == "digitnav" else bench.ALIGNED  # each benchmark's own default
    agent_config = None
    if candidates is not None or window is not None:
        agent_config = replace(default, candidates=tuple(candidates or default.candidates))
        if window is not None:  # a shorter window decides as often, over fewer steps
            every = min(agent_config.decide_every, window)
            agent_config = replace(agent_config, align_window=window, decide_every=every)
    if benchmark == "digitnav":
        from assetbridge.digitnav import bench as digitnav

        return split, seed, digitnav.run_fleet(split, digitnav.BenchConfig(seed=seed), agent_config=agent_config)

    config = replace(bench.BenchConfig.for_level(level), seed=seed)
    return split, seed, bench.run_fleet(split, config, agent_config=agent_config)


KEPT = ("visit", "episode", "domain", "success", "spl", "steps", "library")  # what pairing and the tables read


def slim(value):
    """A role's rows with only the KEPT fields (DigitNav's per-step audit and timings left out); other
    entries as they are."""
    if isinstance(value, list):
        return [{k: x[k] for k in KEPT if k in x} if isinstance(x, dict) else x for x in value]
    return value


def pooled(results: dict, role: str) -> list[dict]:
    """One role's rows over every stream, visits kept apart per stream (pairing and resampling hold)."""
    return [dict(x, visit=f"{k}/{x['visit']}") for k, r in results.items() for x in r[role]]


def against(results: dict, other: dict, path: Path, diff) -> list[str]:
    """This run minus another variant's on the same episodes, per role, pooled over the streams."""
    ours = {f"{split}/{seed}": r for (split, seed), r in results.items()}
    missing = sorted(set(ours) - set(other))
    if missing:
        raise SystemExit(f"--against {path}: it lacks the streams {missing}")
    theirs = {k: other[k] for k in ours}
    out = [f"This variant minus `{path.name}`'s, paired on the same episodes, pooled over every stream above:", ""]
    out += ["| role | this - that (SR) | episodes |", "|---|---|---|"]
    for role in ("fleet", "alone", "late", "fresh"):
        out.append(f"| {role} | {diff(pooled(ours, role), pooled(theirs, role))} | {len(pooled(ours, role))} |")
    return out


def main(argv=None) -> int:
    parser = parser_for(__doc__.splitlines()[0], "babyai_fleet_check")
    parser.add_argument("--bench", default="babyai", choices=sorted(SPLITS))
    parser.add_argument("--splits", nargs="+", default=None, help="default: the benchmark's val and test splits")
    parser.add_argument(
        "--candidates",
        nargs="+",
        default=None,
        choices=CANDIDATES,
        help="the agents' candidates instead of our default's (the report's name gains them)",
    )
    parser.add_argument(
        "--align-window",
        type=int,
        default=None,
        help="the agents' alignment window in steps instead of our default's 32 (the report's name gains -w<N>)",
    )
    parser.add_argument(
        "--against",
        type=Path,
        default=None,
        help="another variant's JSON on the same seeds and splits: the report adds this run minus that one, paired",
    )
    args = parse(parser, "babyai_fleet_check", argv)
    if args.bench == "digitnav":
        args.level = "DigitNav-C v2"
        if args.out.name.startswith("babyai_fleet_check"):
            args.out = args.out.with_name("digitnav_fleet_check.md")
    args.splits = args.splits or list(SPLITS[args.bench])
    unknown = [s for s in args.splits if s not in SPLITS[args.bench]]
    if unknown:
        parser.error(f"--splits: {args.bench} has {SPLITS[args.bench]}, not {unknown}")
    variant = [
        *(["+".join(args.candidates)] if args.candidates else []),
        *([f"w{args.align_window}"] if args.align_window else []),
    ]
    if variant and args.out.name.startswith(("babyai_fleet_check", "digitnav_fleet_check")):
        args.out = args.out.with_name(args.out.stem + "-" + "-".join(variant) + ".md")
    from assetbridge.digitnav.stats import interval_text, paired_difference

    start = time.perf_counter()
    tasks = [
        (args.bench, s, seed, args.level, args.candidates, args.align_window)
        for seed in args.seeds
        for s in args.splits
    ]
    with worker_pool(args.workers) as pool:
        results = {(s, seed): r for s, seed, r in pool.imap_unordered(walk, tasks)}
    minutes = (time.perf_counter() - start) / 60

    def sr(rows: list[dict]) -> str:
        return f"{100 * sum(r['success'] for r in rows) / len(rows):.1f}"

    def used(rows: list[dict]) -> str:  # the share of steps acting with an asset the library gave
        return f"{100 * sum(r.get('library', 0) for r in rows) / max(1, sum(r['steps'] for r in rows)):.0f}"

    def diff(a: list[dict], b: list[dict]) -> str:
        return interval_text(paired_difference(a, b), signed=True)

    lines = [
        f"# Fresh-seed check of the fleet result ({args.level})",
        "",
        f"Command: `python benchmarks/babyai_fleet_check.py --bench {args.bench} --seeds {' '.join(map(str, args.seeds))} "
        f"--splits {' '.join(args.splits)}"
        + (f" --level {args.level}" if args.bench == "babyai" else "")
        + f" --workers {args.workers}"
        + (f" --candidates {' '.join(args.candidates)}" if args.candidates else "")
        + (f" --align-window {args.align_window}" if args.align_window else "")
        + (f" --against {args.against}" if args.against else "")
        + f"` ({minutes:.1f} min). "
        "Each seed draws new domains of the same families and new layouts; 3 agents with "
        + (f"the candidates {', '.join(args.candidates)}" if args.candidates else "our default")
        + (f" over a {args.align_window}-step window" if args.align_window else "")
        + " take the stream's visits in turn, sharing one library on a real server on loopback, and the same agents "
        "each with a library of its own walk the same episodes. A late joiner starts from the fleet's library on "
        + ("later rounds of the same domains" if args.bench == "babyai" else "visits of other houses")
        + ", beside a fresh agent and the frozen policy on the same episodes. Paired differences, 95% bootstrap "
        f"over visits. Seed 0's test stream is the main run (reports/{args.bench}*.md).",
        "",
        "| seed | split | frozen SR (late rounds) | alone SR | fleet SR | fleet - alone | late joiner - fresh "
        "| fresh - frozen | library size | steps on a library asset: fleet / alone / late (%) | episodes |",
        "|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in args.seeds:
        for split in args.splits:
            r = results[(split, seed)]
            lines.append(
                f"| {seed} | {split} | {sr(r['late_source'])} | {sr(r['alone'])} | {sr(r['fleet'])} "
                f"| {diff(r['fleet'], r['alone'])} | {diff(r['late'], r['fresh'])} "
                f"| {diff(r['fresh'], r['late_source'])} | {r['library_size']} "
                f"| {used(r['fleet'])} / {used(r['alone'])} / {used(r['late'])} | {len(r['fleet'])} |"
            )
    pooled_fleet, pooled_alone = pooled(results, "fleet"), pooled(results, "alone")
    lines += ["", f"Pooled over every stream above: fleet - alone {diff(pooled_fleet, pooled_alone)} SR."]
    if args.against is not None:
        lines += ["", *against(results, json.loads(args.against.read_text()), args.against, diff)]
    args.out.write_text("\n".join(lines) + "\n")
    # every episode's row, for paired comparisons between variants (the same episodes in every variant)
    rows = {f"{split}/{seed}": {k: slim(v) for k, v in r.items()} for (split, seed), r in results.items()}
    args.out.with_suffix(".json").write_text(json.dumps(rows, default=str))
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

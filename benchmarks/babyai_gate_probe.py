"""Gate probe for BabyAI-C: candidate family x severity -> source SR, oracle prompt / token-map SR, share of the gap.

Used to choose the benchmark's families (reports/babyai_gate_probe.md). Only the frozen
policy and the supervised oracles run, never a method, so the choice tunes no method.

    .venv/bin/python benchmarks/babyai_gate_probe.py val:blur:4 test:dark:5 ...
    .venv/bin/python benchmarks/babyai_gate_probe.py --scan val:blur:3 ...   # gate (a) only
    .venv/bin/python benchmarks/babyai_gate_probe.py --render
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from assetbridge.digitnav.harness import candidates, run_gate_probe
from assetbridge.digitnav.pools import worker_pool
from assetbridge.digitnav.stats import verdict


def _setup(task):
    level, split, family, severity, visits, episodes = task
    from assetbridge.babyai import bench, protocol

    protocol.LEVEL_DOMAINS[level] = {**protocol.split_domains(level), split: ((family, severity),)}
    return bench, replace(bench.BenchConfig.for_level(level), visits=visits, episodes_per_visit=episodes)


def scan(task) -> tuple[str, str, float]:
    """Gate (a) alone: the frozen policy's SR on one candidate (no fits, no oracle)."""
    bench, config = _setup(task)
    rows = bench.run_method("source", task[1], config)["rows"]
    return task[1], f"{task[2]}-{task[3]}", 100.0 * sum(r["success"] for r in rows) / len(rows)


def probe(task) -> dict:
    level, split, family, severity, visits, episodes = task
    bench, config = _setup(task)
    start = time.perf_counter()
    names = list(bench.domains(split, config))
    fits = [bench.fit_domain(split, n, config, kind) for n in names for kind in ("prompt", "token_map")]
    source = bench.run_method("source", split, config)["rows"]
    out = {
        "level": level,
        "split": split,
        "domain": f"{family}-{severity}",
        "episodes": len(source),
        "fit_episodes": config.fit_episodes,
    }
    out["source"] = 100.0 * sum(r["success"] for r in source) / len(source)
    for kind in ("prompt", "token_map"):
        rows = bench.run_oracle(split, fits, config, kind)["rows"]
        out[kind] = 100.0 * sum(r["success"] for r in rows) / len(rows)
    out["seconds"] = time.perf_counter() - start
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("candidates", nargs="*", help="split:family:severity")
    parser.add_argument("--level", default=None, help="the level (default: the benchmark's main level)")
    parser.add_argument("--visits", type=int, default=3)
    parser.add_argument("--episodes", type=int, default=15)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--clean", type=float, required=not {"--render", "--scan"} & set(sys.argv), help="clean SR, the top of the gap"
    )
    parser.add_argument("--out", type=Path, default=None, help="default reports/babyai_gate_probe[-level].jsonl")
    parser.add_argument("--render", action="store_true")
    parser.add_argument(
        "--scan", action="store_true", help="print only the frozen policy's SR per candidate (gate a), write nothing"
    )
    args = parser.parse_args(argv)
    from assetbridge.babyai.bench import report_name
    from assetbridge.babyai.env import LEVEL

    level = args.level or LEVEL
    args.out = args.out or Path("reports") / f"{report_name(level).replace('babyai', 'babyai_gate_probe')}.jsonl"
    if args.render:
        render(args.out, args.out.with_suffix(".md"))
        return 0
    tasks = [(level, *c, args.visits, args.episodes) for c in candidates(args.candidates)]
    if args.scan:
        with worker_pool(args.workers) as pool:
            for split, domain, sr in pool.imap(scan, tasks):
                print(f"{split:5s} {domain:16s} source {sr:5.1f} (a) {verdict(40 <= sr <= 65)}", flush=True)
        return 0
    run_gate_probe(
        probe,
        tasks,
        args.workers,
        args.out,
        args.clean,
        best=lambda r: max(r["prompt"], r["token_map"]),
        line=lambda r: (
            f"{r['split']:5s} {r['domain']:16s} source {r['source']:5.1f} prompt {r['prompt']:5.1f} "
            f"token map {r['token_map']:5.1f}"
        ),
    )
    return 0


def render(source: Path, out: Path) -> None:
    rows = [json.loads(line) for line in source.read_text().splitlines()]
    levels = sorted({r["level"] for r in rows})
    lines = [
        f"# BabyAI-C: which families pass the gate on {', '.join(levels)}",
        "",
        "Made by `benchmarks/babyai_gate_probe.py` (2 domains per candidate on the split it would join; 3 visits of 15 "
        "new layouts each: 90 episodes). (a) the frozen policy's SR is 40-65%; (b) the better oracle (a prompt or a token "
        f"map fitted on {'/'.join(sorted({str(r.get('fit_episodes', 60)) for r in rows}))} labelled expert episodes of other "
        "layouts of each domain) recovers at least half of the gap to clean. Severities are those of "
        "babyai/shifts.py (contrast and dark were given finer steps after the first rows; the rows of the other "
        "families hold for the current tables).",
        "",
        "| split | family-severity | source SR | oracle prompt SR | oracle token map SR | share of the gap | (a) | (b) |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['split']} | {r['domain']} | {r['source']:.1f} | {r['prompt']:.1f} | {r['token_map']:.1f} | "
            f"{r['share']:+.2f} | {verdict(r['gate_a'])} | {verdict(r['gate_b'])} |"
        )
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())

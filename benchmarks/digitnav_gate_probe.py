"""Gate probe for DigitNav-C v2: candidate family x severity -> source SR, oracle token-map SR, share of the gap.

Used to choose the benchmark's families (reports/digitnav_gate_probe.md). It computes only
the gate's two quantities (the frozen policy and the supervised oracle), never a method's
result, so choosing severities with it tunes no method. Each candidate is probed on the
split it would join, with that split's domain seeds, on fewer visits than the full run.

    .venv/bin/python benchmarks/digitnav_gate_probe.py val_seen:gamma:4 test_unseen:camera:5 ...
    .venv/bin/python benchmarks/digitnav_gate_probe.py --render   # reports/digitnav_gate_probe.md
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from assetbridge.digitnav.harness import candidates, run_gate_probe
from assetbridge.digitnav.stats import verdict


def probe(task: tuple[str, str, int, int]) -> dict:
    split, family, severity, visits = task
    from assetbridge.digitnav import bench, world

    world.SPLIT_DOMAINS[split] = ((family, severity),)
    world.CONTROL_DOMAINS.clear()
    config = bench.BenchConfig(stream=replace(world.StreamConfig(), domains_per_family=2, visits=visits, control=False))
    start = time.perf_counter()
    fits = [bench.fit_domain(split, i, config) for i in range(config.stream.domains_per_family)]
    oracle = bench.run_oracle(split, fits, config)
    source = bench.run_method("source", split, config)

    def sr(result):
        rows = result["rows"]
        return 100.0 * sum(r["success"] for r in rows) / len(rows)

    return {
        "split": split,
        "domain": f"{family}-{severity}",
        "source": sr(source),
        "oracle": sr(oracle),
        "episodes": len(source["rows"]),
        "seconds": time.perf_counter() - start,
    }


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("candidates", nargs="*", help="split:family:severity")
    parser.add_argument("--render", action="store_true", help="write the markdown table from --out")
    parser.add_argument("--visits", type=int, default=4)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--clean", type=float, default=100.0, help="clean SR, the top of the gap")
    parser.add_argument("--out", type=Path, default=Path("reports/digitnav_gate_probe.jsonl"))
    args = parser.parse_args(argv)
    if args.render:
        render(args.out, args.out.with_suffix(".md"))
        return 0
    tasks = [(*c, args.visits) for c in candidates(args.candidates)]
    run_gate_probe(
        probe,
        tasks,
        args.workers,
        args.out,
        args.clean,
        best=lambda r: r["oracle"],
        line=lambda r: f"{r['split']:12s} {r['domain']:16s} source {r['source']:5.1f} oracle {r['oracle']:5.1f}",
    )
    return 0


def render(source: Path, out: Path) -> None:
    rows = [json.loads(line) for line in source.read_text().splitlines()]
    lines = [
        "# DigitNav-C v2: which families pass the gate",
        "",
        "Made by `benchmarks/digitnav_gate_probe.py` (2 domains per candidate on the split it would join, 4 visits of 25 "
        "episodes: 200 episodes; clean SR 100). A candidate passes if (a) the frozen policy's SR is 40-65% and (b) the "
        "oracle token map (fitted on 60 labelled episodes of other houses of each domain) recovers at least half of the "
        "gap to clean. Only the frozen policy and the oracle are run: no method's result informs the choice.",
        "",
        "| split probed | family-severity | source SR | oracle SR | share of the gap | (a) | (b) |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['split']} | {r['domain']} | {r['source']:.1f} | {r['oracle']:.1f} | {r['share']:+.2f} | "
            f"{verdict(r['gate_a'])} | {verdict(r['gate_b'])} |"
        )
    lines += [
        "",
        "Reading: the policy's visual encoder ends in a LayerNorm, so global intensity changes (contrast, gamma, uneven "
        "light, brightness below saturation) barely hurt it; the pixel-level shifts that do hurt (blur, motion blur, and "
        "in the previous full run salt-and-pepper noise and dead pixels) destroy information that no asset restores "
        "(the oracle recovers at most 0.36 of the gap). The feature-level families (camera, crosstalk, sensor: fixed maps "
        "of the visual tokens, like another camera behind a frozen backbone) pass. A first `sensor` definition without "
        "reversed channels was too mild (source 99.5 / 88.0 at severities 3 / 5) and was replaced before these rows.",
        "",
        "Chosen: val_seen sensor-3, val_unseen crosstalk-5, test_unseen camera-5 (pixel_shift-3 stays the control).",
    ]
    out.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    sys.exit(main())

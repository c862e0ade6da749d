"""How far BabyAI-C's rows move with the rounding of the CPU's kernels: Tent's, ours' and the frozen policy's.

    .venv/bin/python benchmarks/babyai_tent_spread.py --level GoToObjMazeS4R2   # the main run's episodes
    .venv/bin/python benchmarks/babyai_tent_spread.py --novel 1                  # a stream of shifts in no family

Writes reports/babyai_tent_spread[-<level>][-novel<seed>].md (and .json).

Tent takes one gradient step per observation and never resets, so over a stream of a few thousand steps
a difference in the last bit of one product can change its later actions. The kernels that compute those
products are chosen per CPU: torch picks its vectorised kernels by the instruction set (ATEN_CPU_CAPABILITY
overrides it), and MKL and oneDNN pick their code paths the same way (MKL_CBWR, ONEDNN_MAX_CPU_ISA). Each
path is a valid float32 computation, and each is deterministic on one machine: the same process run twice
gives the same bits. So a row measured on one machine is one draw of a number that a machine with another
instruction set draws differently. This walks each method on the main run's episodes (seed 0, both splits),
or with --novel on the stream of benchmarks/babyai_novel_shifts.py (its stored severities), once per kernel
path, each in a fresh process, and reports how far each row moves; it checks each walk against the stored
report's rows (reports/babyai*.json), episode by episode. Nothing is chosen here.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
# each a different, equally valid float32 route through the same network on an x86-64 CPU
KERNEL_PATHS: dict[str, dict[str, str]] = {
    "native": {},
    "torch's scalar kernels (ATEN_CPU_CAPABILITY=default)": {"ATEN_CPU_CAPABILITY": "default"},
    "MKL's reproducible path (MKL_CBWR=COMPATIBLE)": {"MKL_CBWR": "COMPATIBLE"},
    "oneDNN limited to SSE4.1 (ONEDNN_MAX_CPU_ISA=SSE41)": {"ONEDNN_MAX_CPU_ISA": "SSE41"},
}


def novel_report(level: str, seed: int) -> Path:
    """The stored report of benchmarks/babyai_novel_shifts.py for a level and stream seed."""
    suffix = "" if level == "GoToLocal" else f"-{level.lower()}"
    return ROOT / "reports" / f"babyai_novel_shifts{suffix}{'' if seed == 0 else f'-seed{seed}'}.json"


def walk(method: str, split: str, level: str) -> list[dict[str, Any]]:
    """One method's rows on the main run's episodes of a split (babyai.bench.run_method, seed 0), or, for
    split "novel<S>", on the stream of shifts in no family of stream seed S at its stored severities."""
    from assetbridge.babyai import bench

    if not split.startswith("novel"):
        return bench.run_method(method, split, bench.BenchConfig.for_level(level))["rows"]
    sys.path.insert(0, str(ROOT))
    from benchmarks import babyai_novel_shifts as novel

    seed = int(split.removeprefix("novel"))
    calibration = json.loads(novel_report(level, seed).read_text())["calibration"]
    severities = {name: novel.pick({int(k): v for k, v in calibration[name].items()}) for name in novel.SHIFTS}
    return novel.walk((method, level, seed, None, novel.VISITS, severities))[1]


def in_fresh_process(method: str, split: str, level: str, path: str) -> list[dict[str, Any]]:
    env = {**os.environ, **KERNEL_PATHS[path]}
    out = subprocess.run(
        [sys.executable, __file__, "--walk", method, split, level],
        env=env,
        capture_output=True,
        text=True,
        check=True,
        cwd=ROOT,
    )
    return json.loads(out.stdout.strip().splitlines()[-1])


def stored(level: str, splits: list[str]) -> dict[tuple[str, str], list[dict[str, Any]]]:
    """The stored reports' rows, by (method, split)."""
    from assetbridge.babyai.bench import report_name

    out: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for split in splits:
        if split.startswith("novel"):
            rows = json.loads(novel_report(level, int(split.removeprefix("novel"))).read_text())["rows"]
            out.update({(method, split): r for method, r in rows.items()})
    payload = json.loads((ROOT / "reports" / f"{report_name(level)}.json").read_text())
    out.update({(r["method"], r["split"]): r["rows"] for r in payload["results"] if r.get("kind") == "main"})
    return out


def render(
    level: str,
    splits: list[str],
    rows: dict[tuple[str, str, str], list[dict[str, Any]]],
    minutes: float,
    argv: list[str],
) -> str:
    from assetbridge.digitnav.report import outcome, outcomes
    from assetbridge.digitnav.stats import interval_text, paired_difference

    main = stored(level, splits)
    methods = sorted({m for m, _, _ in rows}, key=lambda m: (m != "tent", m))
    lines = [
        f"# How far the rows move with the CPU's kernel paths ({level})",
        "",
        f"Command: `python benchmarks/babyai_tent_spread.py {' '.join(argv)}` ({minutes:.1f} min). Each method walks "
        "the main run's episodes (seed 0, splits val and test) or a stream of shifts in no family (`novel<seed>`, "
        "reports/babyai_novel_shifts*.md, 600 episodes), the frozen policy's rows from the native path every "
        "difference's baseline, once per kernel path, each in a fresh process; each path is a valid float32 computation of the same "
        "network, the kind of difference another CPU makes (benchmarks/babyai_tent_spread.py says why). Paired "
        "differences, 95% bootstrap over visits. `repeats the report`: whether the walk is the stored report's, "
        "episode by episode (only the native path can be expected to, on a CPU like the one that made it).",
        "",
        "| method | split | kernel path | SR | Δ vs frozen (native) | episodes that differ from native | repeats the report |",
        "|---|---|---|---|---|---|---|",
    ]
    spread: dict[tuple[str, str], list[float]] = {}
    for method in methods:
        for split in splits:
            base = rows.get(("source", split, "native"))
            native = rows.get((method, split, "native"))
            for path in KERNEL_PATHS:
                mine = rows.get((method, split, path))
                if mine is None or base is None or native is None:
                    continue
                diff = paired_difference(mine, base)
                spread.setdefault((method, split), []).append(diff[0])
                changed = sum(outcome(a) != outcome(b) for a, b in zip(mine, native, strict=True))
                repeats = "yes" if outcomes(mine) == outcomes(main.get((method, split), [])) else "no"
                sr = 100.0 * sum(r["success"] for r in mine) / len(mine)
                lines.append(
                    f"| {method} | {split} | {path} | {sr:.1f} | {interval_text(diff, True)} | {changed} of "
                    f"{len(mine)} | {repeats} |"
                )
    for split in [s for s in splits if s.startswith("novel")]:  # a stream: each shift's Δ under each path
        paths = [p for p in KERNEL_PATHS if ("source", split, p) in rows]
        shifts = list(dict.fromkeys(r["domain"] for r in rows[("source", split, "native")]))
        lines += [
            "",
            f"Each shift's Δ vs frozen (native) on {split}, one column per kernel path, in the order above:",
            "",
        ]
        lines += ["| method | shift | " + " | ".join(f"path {i + 1}" for i in range(len(paths))) + " |"]
        lines += ["|---|---|" + "---|" * len(paths)]
        base = rows[("source", split, "native")]
        for method in [m for m in methods if m != "source"]:
            for shift in shifts:
                cells = [
                    interval_text(
                        paired_difference(
                            [r for r in rows[(method, split, p)] if r["domain"] == shift],
                            [r for r in base if r["domain"] == shift],
                        ),
                        True,
                    )
                    for p in paths
                    if (method, split, p) in rows
                ]
                lines.append(f"| {method} | {shift} | " + " | ".join(cells) + " |")
    lines += ["", "The range of each row's Δ vs frozen over the kernel paths:", ""]
    for (method, split), values in spread.items():
        lines.append(f"- {method}, {split}: {min(values):+.1f} to {max(values):+.1f} ({len(values)} paths)")
    for split in splits:
        pairs = [
            paired_difference(rows[("ours", split, p)], rows[("tent", split, p)])[0]
            for p in KERNEL_PATHS
            if ("ours", split, p) in rows and ("tent", split, p) in rows
        ]
        if pairs:
            lines.append(f"- ours - Tent, {split}, each path's pair: {', '.join(f'{x:+.1f}' for x in pairs)}")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["--walk"]:  # a worker: one walk, its rows as one JSON line
        import torch

        torch.set_num_threads(1)
        method, split, level = argv[1:4]
        print(json.dumps(walk(method, split, level)))
        return 0
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--level", default="GoToObjMazeS4R2", help="the BabyAI-C level (default the maze)")
    parser.add_argument(
        "--methods", nargs="+", default=["source", "tent", "ours"], help="make_agent names; source is the baseline"
    )
    parser.add_argument("--novel", type=int, default=None, help="walk this stream seed of the shifts in no family")
    parser.add_argument("--workers", type=int, default=2, help="walks at once, each in its own process")
    parser.add_argument(
        "--render", type=Path, default=None, help="re-render a stored .json of this script's, walking nothing"
    )
    parser.add_argument("--out", type=Path, default=ROOT / "reports", help="where the .md and .json go")
    args = parser.parse_args(argv)
    splits = ["val", "test"] if args.novel is None else [f"novel{args.novel}"]
    if args.novel is not None and not novel_report(args.level, args.novel).exists():
        parser.error(f"--novel: no stored report {novel_report(args.level, args.novel).relative_to(ROOT)}")
    rows: dict[tuple[str, str, str], list[dict[str, Any]]] = {}
    if args.render is not None:  # a stored run: its rows, minutes and command
        payload = json.loads(args.render.read_text())
        rows = {tuple(key.split("|")): r for key, r in payload["rows"].items()}  # type: ignore[misc]
        minutes, argv = payload["minutes"], payload["argv"]
    else:
        start = time.perf_counter()
        jobs = [(m, s, p) for p in KERNEL_PATHS for m in args.methods for s in splits]
        with ThreadPoolExecutor(args.workers) as pool:
            futures = {job: pool.submit(in_fresh_process, job[0], job[1], args.level, job[2]) for job in jobs}
            for done, (job, future) in enumerate(futures.items(), 1):
                rows[job] = future.result()
                print(f"[{done}/{len(jobs)}] {job[0]} {job[1]} {job[2]}", file=sys.stderr, flush=True)
        minutes = (time.perf_counter() - start) / 60
    from assetbridge.babyai.bench import report_name

    text = render(args.level, splits, rows, minutes, argv)
    name = "babyai_tent_spread" + report_name(args.level).removeprefix("babyai")
    name += "" if args.novel is None else f"-novel{args.novel}"
    (args.out / f"{name}.md").write_text(text)
    keyed = {f"{m}|{s}|{p}": r for (m, s, p), r in rows.items()}
    (args.out / f"{name}.json").write_text(json.dumps({"minutes": minutes, "argv": argv, "rows": keyed}))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())

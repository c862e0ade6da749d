"""Do the novel-shift findings survive fresh stream seeds? The shifts in no family
(benchmarks/babyai_novel_shifts.py), one stored run per stream seed, taken together.

    .venv/bin/python benchmarks/babyai_novel_seeds.py [--level GoToLocal] --runs SEED=PATH.json[,PATH.json] ... [--out PATH.md]

Each run is one stream seed's `babyai_novel_shifts.py` JSON (its own calibration, severities and
episodes); several JSONs of one seed (runs of other methods on the same stream) are merged, and must
hold the same frozen-policy episodes. Per shift: each seed's paired SR difference of every method against the frozen policy, and
the difference pooled over the seeds (a visit of a seed is one resampling unit, as in each run). A
shift counts as made worse on the pooled episodes by the same bar as each run's (a paired difference
below -3 whose 95% interval lies below zero). Only methods every run walked are shown. Beside the
report, a JSON of each method's pooled difference and the shifts it made worse, which the level's
benchmark report quotes (babyai/report.py).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from babyai_novel_shifts import CHOOSE, LEVELS, SHIFTS, pick  # noqa: E402

from assetbridge.babyai.report import flagged_by_seed, made_worse, write_companion  # noqa: E402
from assetbridge.digitnav.stats import interval_text, paired_difference  # noqa: E402

Row = dict[str, Any]


def rekeyed(rows: list[Row], seed: int) -> list[Row]:
    """A run's episodes with its seed in the visit's key, so that seeds pool without colliding."""
    return [{**r, "visit": f"{seed}/{r['visit']}"} for r in rows]


def merged(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """One seed's runs as one: every method's rows, the first run's calibration. A ValueError if their
    frozen-policy episodes differ (then they are not runs of one stream) or two runs hold one method."""
    out = {"calibration": runs[0]["calibration"], "rows": dict(runs[0]["rows"])}
    for run in runs[1:]:
        if run["calibration"] != out["calibration"] or outcomes(run["rows"]["source"]) != outcomes(
            out["rows"]["source"]
        ):
            raise ValueError("these runs are not of one stream: the frozen policy's episodes differ")
        for method, rows in run["rows"].items():
            if method != "source":
                if method in out["rows"]:
                    raise ValueError(f"two runs hold {method!r}")
                out["rows"][method] = rows
    return out


def outcomes(rows: list[Row]) -> list[tuple[Any, ...]]:
    return sorted((r["visit"], r["episode"], r["success"]) for r in rows)


def render(
    level: str, runs: dict[int, dict[str, Any]], paths: dict[int, str], command: str
) -> tuple[str, dict[str, Any]]:
    """The report, and per method every run walked the pooled paired difference over every seed's episodes
    and the shifts made worse on them (the JSON a benchmark report quotes from this check)."""
    seeds = sorted(runs)
    methods = [m for m in runs[seeds[0]]["rows"] if m != "source" and all(m in runs[s]["rows"] for s in seeds)]
    rows = {m: {s: rekeyed(runs[s]["rows"][m], s) for s in seeds} for m in ["source", *methods]}

    def of(method: str, shifts: Any, among: list[int]) -> list[Row]:
        return [r for s in among for r in rows[method][s] if r["domain"] in shifts]

    def diff(method: str, shifts: Any, among: list[int]) -> tuple[float, float, float, int]:
        return paired_difference(of(method, shifts, among), of("source", shifts, among))

    lines = [
        f"# Shifts in no family over {len(seeds)} stream seeds ({level})",
        "",
        f"Command: `{command}`. The stored runs of `benchmarks/babyai_novel_shifts.py`, one per stream seed "
        "(each its own calibration of the severities, its own layouts and episodes): "
        + ", ".join(f"seed {s} `{paths[s]}`" for s in seeds)
        + ". Per shift, each seed's paired SR difference against the frozen policy and the difference pooled "
        "over the seeds' episodes; 95% bootstrap over visits (a visit of one seed is one unit). Made worse: a "
        "paired difference below -3 with its interval below zero, the bar each run applies.",
        "",
    ]
    summary: dict[str, Any] = {"seeds": seeds, "methods": {}}
    for m in methods:
        lines += [
            f"## {m}",
            "",
            "| shift | half | severities by seed | "
            + " | ".join(f"seed {s}" for s in seeds)
            + " | pooled | frozen SR, pooled | episodes | made worse, pooled |",
            "|---|---|---|" + "---|" * len(seeds) + "---|---|---|---|",
        ]
        harmed, shifts = [], {}
        for name in SHIFTS:
            half = "choose" if name in CHOOSE else "held out"
            severities = " / ".join(str(pick({k: runs[s]["calibration"][name][str(k)] for k in LEVELS})) for s in seeds)
            per_seed = " | ".join(interval_text(diff(m, {name}, [s]), True) for s in seeds)
            pooled = shifts[name] = diff(m, {name}, seeds)
            source = of("source", {name}, seeds)
            frozen = 100.0 * sum(r["success"] for r in source) / max(1, len(source))
            worse = made_worse(pooled)
            harmed += [name] if worse else []
            lines.append(
                f"| {name} | {half} | {severities} | {per_seed} | {interval_text(pooled, True)} | {frozen:.1f} "
                f"| {pooled[3]} | {'yes' if worse else 'no'} |"
            )
        for label, group in (("choose", CHOOSE), ("held out", set(SHIFTS) - set(CHOOSE)), ("all", SHIFTS)):
            per_seed = " | ".join(interval_text(diff(m, group, [s]), True) for s in seeds)
            pooled = diff(m, group, seeds)
            source = of("source", group, seeds)
            frozen = 100.0 * sum(r["success"] for r in source) / max(1, len(source))
            lines.append(
                f"| **pooled** | {label} | | {per_seed} | {interval_text(pooled, True)} | {frozen:.1f} | {pooled[3]} | |"
            )
        flagged = {s: [n for n in SHIFTS if made_worse(diff(m, {n}, [s]))] for s in seeds}
        lines += ["", flagged_by_seed(flagged, harmed), ""]
        summary["methods"][m] = {
            "pooled": list(diff(m, SHIFTS, seeds)),
            "made_worse": harmed,
            "shifts": {n: list(d) for n, d in shifts.items()},  # each shift's, pooled over the seeds
        }
    return "\n".join(lines), summary


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--level", default="GoToLocal")
    parser.add_argument("--runs", nargs="+", required=True, metavar="SEED=PATH", help="a stream seed and its JSON")
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    runs, paths = {}, {}
    for spec in args.runs:
        seed, sep, path = spec.partition("=")
        if not sep or not seed.isdigit():
            parser.error(f"--runs: {spec!r} is not SEED=PATH")
        if int(seed) in runs:
            parser.error(f"--runs: seed {seed} is given twice")
        try:
            runs[int(seed)] = merged([json.loads(Path(p).read_text()) for p in path.split(",")])
        except (OSError, ValueError) as exc:
            parser.error(f"--runs: {path}: {exc}")
        paths[int(seed)] = path
    given = sys.argv[1:] if argv is None else argv
    command = "python benchmarks/babyai_novel_seeds.py " + " ".join(given)
    suffix = "" if args.level == "GoToLocal" else f"-{args.level.lower()}"
    out = args.out or Path(f"reports/babyai_novel_seeds{suffix}.md")
    text, summary = render(args.level, runs, paths, command)
    intervals = {n: {m: v["shifts"][n] for m, v in summary["methods"].items()} for n in SHIFTS}
    title = f"{args.level}: shifts in no family, stream seeds {', '.join(map(str, sorted(runs)))} pooled"
    print(write_companion(out, text, summary, (intervals, title, "each shift pooled over the seeds")))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Does a refinement the acceptance test can trust add anything to our default? A val-only probe.

Our default's candidates are the closed-form alignment and bridges from its library. The "refine"
candidate (client.AgentConfig, docs/method.md "A refinement the test can trust") sharpens the
alignment by a few AdamW steps of entropy + KL to the alignment's own decisions on the window's
older steps, and is scored only if it beats the alignment on the newest steps, which it never saw.
This walks our default, the default with "refine", and Tent (the row the maze's goal compares with)
on the same episodes, and writes a paired table. Settings are chosen here on val only; test is run
only with --splits val test, after the choice.

    .venv/bin/python benchmarks/babyai_refine_probe.py --seeds 0 1 2 --level GoToLocal
    .venv/bin/python benchmarks/babyai_refine_probe.py --bench digitnav --seeds 0 1 2
    .venv/bin/python benchmarks/babyai_refine_probe.py --change accept_z=1   # another variant in its place

With --change FIELD=VALUE (repeatable) the variant beside our default is the default with those
AgentConfig fields changed, not the refinement; its column is named by the change.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import replace
from pathlib import Path

from assetbridge.digitnav.pools import worker_pool

VARIANTS = ("source", "ours", "refine", "tent")


def variants(default, steps: int, every: int, fit: int, changes: dict | None = None) -> tuple:
    """The alignment default without the refinement (our default before 2026-12-24) and with it, or,
    given changes, with those fields changed instead."""
    before = replace(default, candidates=tuple(c for c in default.candidates if c != "refine"))
    if changes:
        return before, replace(before, **changes)
    refined = replace(before, candidates=(*before.candidates, "refine"), refine_steps=steps, refine_every=every,
                      refine_fit=fit)  # fmt: skip
    return before, refined


def parse_changes(items: list[str]) -> dict:
    """FIELD=VALUE strings as AgentConfig changes, each value parsed as the field's default's type."""
    from dataclasses import fields

    from assetbridge.client import AgentConfig

    kinds = {f.name: f.type for f in fields(AgentConfig)}  # annotations as text (from __future__ import annotations)
    out: dict = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in kinds:
            raise SystemExit(f"--change: need FIELD=VALUE with an AgentConfig field, got {item!r}")
        kind = str(kinds[key])
        if value == "None" and "None" in kind:
            out[key] = None
        elif kind == "bool":
            if value not in ("True", "False"):
                raise SystemExit(f"--change: {key} takes True or False, got {value!r}")
            out[key] = value == "True"
        elif kind.startswith("int"):
            out[key] = int(value)
        elif kind.startswith("float"):
            out[key] = float(value)
        else:
            out[key] = value
    return out


def walk(task) -> tuple[str, str, int, list[dict], float]:
    bench_name, variant, split, seed, level, steps, every, fit, changes = task
    import torch

    torch.manual_seed(seed)
    start = time.perf_counter()
    name = "ours" if variant == "refine" else variant
    if bench_name == "babyai":
        from assetbridge.babyai import bench

        config = replace(bench.BenchConfig.for_level(level), seed=seed)
        before, refined = variants(bench.ALIGNED, steps, every, fit, changes)
        agent = bench.make_agent(name, config, None, {"ours": before, "refine": refined}.get(variant))
        rows = bench._walk(agent, split, config)
    else:
        from assetbridge.digitnav import bench as dbench
        from assetbridge.digitnav import methods

        config = replace(dbench.BenchConfig(), seed=seed)
        before, refined = variants(methods.OURS, steps, every, fit, changes)
        rows = dbench.run_method(name, split, config, {"ours": before, "refine": refined}.get(variant))["rows"]
    return variant, split, seed, rows, time.perf_counter() - start


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--bench", choices=("babyai", "digitnav"), default="babyai")
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--splits", nargs="+", default=["val"])
    parser.add_argument("--level", default="GoToLocal")
    parser.add_argument("--refine-steps", type=int, default=5)
    parser.add_argument("--refine-every", type=int, default=1, help="decisions between refinements' optimisations")
    parser.add_argument("--refine-fit", type=int, default=24, help="the steps a refinement is fitted on")
    parser.add_argument(
        "--change",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="the variant: our default with this AgentConfig field changed (not the refinement)",
    )
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    changes = parse_changes(args.change)
    from assetbridge.digitnav.stats import difference_text as diff

    name = args.level.lower() if args.bench == "babyai" else "digitnav"
    every = (
        "-" + "-".join(f"{k}{v:g}" if isinstance(v, float) else f"{k}{v}" for k, v in changes.items())
        if changes
        else f"-s{args.refine_steps}e{args.refine_every}f{args.refine_fit}"
    )
    every += "" if all(s.startswith("val") for s in args.splits) else "-test"  # after the choice, beside val's
    args.out = args.out or Path(f"reports/{'variant' if changes else 'refine'}_probe-{name}{every}.md")
    label = ", ".join(f"{k}={v}" for k, v in changes.items()) if changes else "refine"
    start = time.perf_counter()
    tasks = [
        (args.bench, v, s, seed, args.level, args.refine_steps, args.refine_every, args.refine_fit, changes)
        for seed in args.seeds
        for s in args.splits
        for v in VARIANTS
    ]
    rows: dict[tuple[str, str, int], list[dict]] = {}
    with worker_pool(args.workers) as pool:
        for done, (variant, split, seed, result, took) in enumerate(pool.imap_unordered(walk, tasks), 1):
            rows[(variant, split, seed)] = result
            print(f"[{done}/{len(tasks)}] {variant} {split} seed {seed}: {took:.0f} s", flush=True)
    minutes = (time.perf_counter() - start) / 60
    title = args.level if args.bench == "babyai" else "DigitNav-C v2"
    command = (
        f"python benchmarks/babyai_refine_probe.py --bench {args.bench} --seeds {' '.join(map(str, args.seeds))} "
        f"--splits {' '.join(args.splits)}" + (f" --level {args.level}" if args.bench == "babyai" else "")
        + (" " + " ".join(f"--change {c}" for c in args.change) if changes else
           f" --refine-steps {args.refine_steps} --refine-every {args.refine_every} --refine-fit {args.refine_fit}")
        + f" --workers {args.workers}"
    )  # fmt: skip
    what = (
        f"`{label}`: our default with {label}"
        if changes
        else f"`refine`: with the refinement candidate ({args.refine_steps} AdamW steps on {args.refine_fit} steps, "
        f"optimised at most every {args.refine_every} decisions)"
    )
    lines = [
        f"# {'A variant of' if changes else 'The refinement candidate against'} our default ({title})",
        "",
        f"Command: `{command}` ({minutes:.1f} min). Paired episodes, 95% bootstrap over visits. `ours`: the "
        f"alignment default without the refinement (our default before 2026-12-24); {what}. `x frozen`: the "
        "agent's ms per step over the frozen policy's, pooled over the seeds and splits (two workers ran side by side: read it as a rough ratio).",
        "",
        f"| seed | split | frozen SR | ours SR | {label} SR | Tent SR | {label} - ours | {label} - Tent | ours - Tent "
        "| episodes |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]

    def sr(x: list[dict]) -> float:
        return 100 * sum(r["success"] for r in x) / len(x)

    for seed in args.seeds:
        for split in args.splits:
            src, ours, ref, tent = (rows[(v, split, seed)] for v in VARIANTS)
            lines.append(
                f"| {seed} | {split} | {sr(src):.1f} | {sr(ours):.1f} | {sr(ref):.1f} | {sr(tent):.1f} "
                f"| {diff(ref, ours)} | {diff(ref, tent)} | {diff(ours, tent)} | {len(src)} |"
            )
    for split in args.splits:

        def pooled(v: str, split: str = split) -> list[dict]:
            return [{**r, "visit": f"{seed}/{r['visit']}"} for seed in args.seeds for r in rows[(v, split, seed)]]

        src, ours, ref, tent = (pooled(v) for v in VARIANTS)
        lines.append(
            f"| pooled | {split} | {sr(src):.1f} | {sr(ours):.1f} | {sr(ref):.1f} | {sr(tent):.1f} "
            f"| {diff(ref, ours)} | {diff(ref, tent)} | {diff(ours, tent)} | {len(src)} |"
        )

    def per_step(v: str) -> float:
        every_row = [r for key, x in rows.items() if key[0] == v for r in x]
        return sum(r["ms"] for r in every_row) / max(1, sum(r["steps"] for r in every_row))

    shown = {"refine": label}
    lines += [
        "",
        "Cost, x frozen: "
        + ", ".join(f"{shown.get(v, v)} {per_step(v) / per_step('source'):.2f}" for v in VARIANTS[1:]),
    ]
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())

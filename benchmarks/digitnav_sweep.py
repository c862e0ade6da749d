"""Our earlier unsupervised default (entropy+KL token maps, digitnav.methods.ENTROPY_KL) on the val splits
only: a few AgentConfig variants of it walk the val streams of DigitNav-C v2; writes reports/digitnav_sweep.md.

    python benchmarks/digitnav_sweep.py [--workers 2]

The test split is never walked here. The winner (best mean paired SR difference against
the frozen policy over both val splits) is what digitnav/methods.py's ENTROPY_KL should be; our
default is now the alignment (OURS), whose settings are BabyAI-C's.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path

from assetbridge.digitnav.pools import worker_pool

VARIANTS = {
    "ours (steps 10, lr 1e-2, kl 1)": {},
    "steps 20, lr 3e-2": {"steps": 20, "lr": 3e-2},
    "kl 0.3": {"kl_weight": 0.3},
    "kl 3": {"kl_weight": 3.0},
    "window 16": {"window": 16},
    "objective discrepancy": {"objective": "discrepancy"},
}
VAL = ("val_seen", "val_unseen")


def run(args):
    label, split = args
    import torch

    from assetbridge.digitnav import bench
    from assetbridge.digitnav.methods import ENTROPY_KL, method

    torch.set_num_threads(1)
    config = bench.BenchConfig()
    m = method("entropy-kl")
    m = replace(m, config=replace(ENTROPY_KL, **VARIANTS[label]))
    window = m.config.window
    agent = m.make(
        bench.source_statistics(window),
        library=_library(bench, window),
        seed=config.seed,
        neutral=bench.neutral_asset().prompt,
    )
    rows = bench.walk(agent, bench.stream(split, config))
    source = bench.walk(method("source").make(None), bench.stream(split, config))
    return label, split, rows, source


def _library(bench, window):
    from assetbridge.client import LocalLibrary
    from assetbridge.digitnav.methods import SPEC_MAP

    library = LocalLibrary(SPEC_MAP)
    library.set_source_stats(bench.source_statistics(window))
    n = bench.neutral_asset()
    library.submit(n.prompt, n.stats, n.uncertainty, agent_id="neutral")
    return library


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("reports/digitnav_sweep.md"))
    args = parser.parse_args()
    from assetbridge.digitnav.stats import paired_difference

    start = time.perf_counter()
    tasks = [(label, split) for label in VARIANTS for split in VAL]
    with worker_pool(args.workers) as pool:
        results = list(pool.map(run, tasks))
    lines = [
        "# Choosing our unsupervised default on val (DigitNav-C v2)",
        "",
        f"Command: `python benchmarks/digitnav_sweep.py` ({(time.perf_counter() - start) / 60:.1f} min, 2 cores). "
        "Paired SR difference against the frozen policy, 95% bootstrap over visits; headline families only.",
        "",
        "| variant | " + " | ".join(VAL) + " | mean | optimisations |",
        "|---|---|---|---|---|",
    ]
    scores = {}
    for label in VARIANTS:
        cells, means, optimised = [], [], 0
        for lab, _split, rows, source in results:
            if lab != label:
                continue
            rows = [r for r in rows if not r["control"]]
            d = paired_difference(rows, [r for r in source if not r["control"]])
            cells.append(f"{d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}]")
            means.append(d[0])
            optimised += sum(r["optimised"] for r in rows)
        scores[label] = sum(means) / len(means)
        lines.append(f"| {label} | " + " | ".join(cells) + f" | {scores[label]:+.1f} | {optimised} |")
    best = max(scores, key=scores.get)
    lines += ["", f"Best on val: **{best}**."]
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Does DigitNav-C v2's unsupervised result survive fresh stream seeds? Each seed draws new domains of the
same families, new houses and new episodes; the alignment default (client.UNSUPERVISED, the same settings as
BabyAI-C's) against the frozen policy, the earlier default (entropy+KL token maps) and Tent, paired.
The val splits decide; the test split is reported beside them. Writes reports/digitnav_unsup_seed_check.md.

    .venv/bin/python benchmarks/digitnav_unsup_seed_check.py [--seeds 1 2] [--splits val_seen val_unseen test_unseen]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from assetbridge.digitnav.pools import worker_pool

OUT = Path("reports/digitnav_unsup_seed_check.md")
# what each row is, and the method of digitnav.methods that runs it
ROWS = {
    "frozen policy": "source",
    "alignment (our default)": "ours",
    "earlier default (entropy+KL)": "entropy-kl",
    "Tent": "tent",
}


def _run(task: tuple[str, str, int]) -> dict[str, Any]:
    from assetbridge.digitnav import bench

    label, split, seed = task
    row = bench.run_method(ROWS[label], split, bench.BenchConfig(seed=seed))
    keep = ("visit", "episode", "domain", "success", "ms")  # what the tables need, not the traces
    rows = [{k: r[k] for k in keep} for r in row["rows"] if not r["control"]]
    return {"label": label, "split": split, "seed": seed, "rows": rows}


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--splits", nargs="+", default=["val_seen", "val_unseen", "test_unseen"])
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=OUT)
    args = parser.parse_args()
    import numpy as np

    from assetbridge.digitnav.stats import difference_text as diff

    start = time.perf_counter()
    tasks = [(label, split, seed) for seed in args.seeds for split in args.splits for label in ROWS]
    with worker_pool(args.workers) as pool:
        done = list(pool.imap_unordered(_run, tasks))
    got = {(r["label"], r["split"], r["seed"]): r["rows"] for r in done}
    raw = args.out.with_suffix(".json")
    raw.write_text(json.dumps(done))

    ours, earlier, frozen = "alignment (our default)", "earlier default (entropy+KL)", "frozen policy"
    lines = [
        "# Fresh-seed check of DigitNav-C v2's unsupervised result",
        "",
        f"Command: `.venv/bin/python benchmarks/digitnav_unsup_seed_check.py --seeds {' '.join(map(str, args.seeds))} "
        f"--splits {' '.join(args.splits)}` ({(time.perf_counter() - start) / 60:.1f} min, {args.workers} workers). "
        "Seed 0 is the main run (reports/digitnav.md). Each seed draws new domains of the same families, new houses "
        "and new episodes; every agent walks the same episodes (control domains left out); 95% bootstrap intervals "
        "over visits, paired.",
        "",
        "| seed | split | frozen SR | ours SR | ours - frozen | ours - earlier default | ours - Tent | "
        "earlier default - frozen | episodes |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for seed in args.seeds:
        for split in args.splits:
            rows = {label: got[(label, split, seed)] for label in ROWS}
            lines.append(
                f"| {seed} | {split} | {100 * np.mean([r['success'] for r in rows[frozen]]):.1f} | "
                f"{100 * np.mean([r['success'] for r in rows[ours]]):.1f} | {diff(rows[ours], rows[frozen])} | "
                f"{diff(rows[ours], rows[earlier])} | {diff(rows[ours], rows['Tent'])} | "
                f"{diff(rows[earlier], rows[frozen])} | {len(rows[ours])} |"
            )
    for group in (["val_seen", "val_unseen"], ["test_unseen"]):
        picked = [s for s in args.splits if s in group]
        if not picked:
            continue

        def pooled(label: str, picked: list[str] = picked) -> list[dict[str, Any]]:
            # visits are numbered per stream: keep each (seed, split)'s apart so pairing and resampling hold
            return [
                {**r, "visit": f"{seed}/{split}/{r['visit']}"}
                for seed in args.seeds
                for split in picked
                for r in got[(label, split, seed)]
            ]

        lines.append(
            f"| pooled | {' + '.join(picked)} | | | {diff(pooled(ours), pooled(frozen))} | "
            f"{diff(pooled(ours), pooled(earlier))} | {diff(pooled(ours), pooled('Tent'))} | "
            f"{diff(pooled(earlier), pooled(frozen))} | {len(pooled(ours))} |"
        )
    args.out.write_text("\n".join(lines) + "\n")
    print(args.out.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

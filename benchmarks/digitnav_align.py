"""Alignment on DigitNav-C v2: what the closed-form input alignment reaches of its shifts, and what it buys in SR.

    .venv/bin/python benchmarks/digitnav_align.py [--splits val_seen val_unseen test_unseen]

Writes reports/digitnav_align.md. Part one needs no episodes: DigitNav-C's gated shifts are maps of
each image's token (v -> v A + b, A a 64 x 64 matrix per domain), so the share of a shift that a
per-channel alignment can undo is measured directly on clean tokens. Part two walks each split's
stream (the benchmark's, control domains left out) with the frozen policy and four alignment
variants, paired. The variant for DigitNav-C would be chosen on the two val splits only.
"""

from __future__ import annotations

import argparse
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

OUT = Path("reports/digitnav_align.md")
VARIANTS = {
    "full, untested": {"accept": "off", "align_shrink": 1.0},
    "half, untested": {"accept": "off", "align_shrink": 0.5},
    "full, entropy test": {"align_shrink": 1.0},
    "half, entropy test, no restarts": {"align_shrink": 0.5},
    # the window restarted on a detected change of environment, as in our default (client.UNSUPERVISED)
    "half, entropy test, restarts (our default without its library)": {"align_shrink": 0.5, "change": 1.0},
}


def reach(source_rows: np.ndarray, split: str) -> list[str]:
    """Per domain of the split: how much of the token shift the alignment (moments matched exactly) removes."""
    from assetbridge.client.align import alignment_map
    from assetbridge.digitnav import bench
    from assetbridge.digitnav.policy import DIM

    out = []
    moments = np.r_[source_rows.mean(0), source_rows.std(0, ddof=1)]
    for visit in bench.stream(split, bench.BenchConfig(stream=replace(bench.BenchConfig().stream, visits=1))):
        mapped = visit.domain.token_map(DIM)
        if mapped is None:
            continue
        a, b = mapped
        shifted = source_rows @ a + b
        asset = alignment_map(np.r_[shifted.mean(0), shifted.std(0, ddof=1)], moments)
        aligned = shifted * (1 + asset[0]) + asset[1]
        before = np.linalg.norm(shifted - source_rows)
        after = np.linalg.norm(aligned - source_rows)
        diagonal = np.linalg.norm(np.diag(np.diag(a))) / np.linalg.norm(a)
        out.append(
            f"| {split} | {visit.domain.name} (seed {visit.domain.seed}) | {diagonal:.2f} | {1 - after / before:+.2f} |"
        )
    return out


def walk(split: str) -> list[str]:
    import torch

    from assetbridge.client import AgentConfig, IdeaAgent, LocalLibrary, SourceAgent
    from assetbridge.digitnav import bench
    from assetbridge.digitnav.assets import source_statistics_with_inputs
    from assetbridge.digitnav.methods import SPEC_INPUT
    from assetbridge.digitnav.stats import paired_difference
    from assetbridge.digitnav.train import load_policy

    torch.set_num_threads(1)
    source = source_statistics_with_inputs()
    config = bench.BenchConfig(stream=replace(bench.BenchConfig().stream, control=False))
    visits = bench.stream(split, config)
    base = bench.walk(SourceAgent(load_policy()), visits)
    lines = [f"| {split} | frozen policy | {100 * np.mean([r['success'] for r in base]):.1f} | - | {len(base)} |"]
    for name, changes in VARIANTS.items():
        cfg = replace(AgentConfig(candidates=("align",), share=False), **changes)
        rows = bench.walk(IdeaAgent(load_policy(asset="input_map"), LocalLibrary(SPEC_INPUT), source, cfg), visits)
        d = paired_difference(rows, base)
        lines.append(
            f"| {split} | {name} | {100 * np.mean([r['success'] for r in rows]):.1f} | "
            f"{d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}] | {len(rows)} |"
        )
        print(lines[-1], flush=True)
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--splits", nargs="*", default=["val_seen", "val_unseen", "test_unseen"])
    args = parser.parse_args()
    import torch

    from assetbridge.digitnav.assets import expert_observations
    from assetbridge.digitnav.images import split_pools
    from assetbridge.digitnav.train import load_policy
    from assetbridge.digitnav.world import training_episodes

    start = time.perf_counter()
    policy = load_policy(asset="input_map")
    rows: list[Any] = []
    with torch.no_grad():
        for e in training_episodes(split_pools(0), 64, seed=99):
            for o in expert_observations(e):
                out = policy(o, None).inputs
                assert out is not None
                rows.append(out.numpy())
    clean = np.concatenate(rows).astype(np.float64)
    lines = [
        "# DigitNav-C v2: what the closed-form alignment reaches",
        "",
        f"Made by `.venv/bin/python benchmarks/digitnav_align.py {' '.join(args.splits)}`.",
        "",
        "## Reach: the share of each shift a per-channel alignment can undo",
        "",
        "Clean image tokens (the policy's embed point, 64 training episodes) are put through each domain's map "
        "`v -> v A + b`, then aligned to the clean moments exactly (the alignment at full strength). "
        '"Removed" is 1 - ||aligned - clean|| / ||shifted - clean||: 1 undoes the shift, 0 leaves it, below 0 '
        'makes it worse. "Diagonal" is the share of A\'s norm on its diagonal: a per-channel map can only '
        "undo a diagonal, positive A.",
        "",
        "| split | domain | diagonal | removed |",
        "|---|---|---|---|",
    ]
    for split in args.splits:
        lines += reach(clean, split)
    lines += [
        "",
        "Why the alignment cannot reach these shifts (what the families are, digitnav/images.py): camera-5 mixes "
        "every channel into every other (A is 70% a random rotation with channel gains), crosstalk-5 adds a "
        "rank-8 mixing, and sensor-3, though diagonal, reverses the polarity of 30% of the channels. A per-channel "
        "moment match restores each channel's mean and spread; it cannot unmix channels, and it cannot see a sign. "
        "The labelled token maps reach further (a full per-channel map with a rank-1 term, fitted on labels at the "
        "first fusion layer; reports/digitnav.md).",
    ]
    lines += [
        "",
        "## SR: the benchmark's streams, paired with the frozen policy",
        "",
        "Each split's stream as the benchmark walks it (control domains left out), 95% intervals over visits.",
        "",
        "| split | agent | SR | Δ vs frozen | episodes |",
        "|---|---|---|---|---|",
    ]
    for split in args.splits:
        lines += walk(split)
    lines += ["", f"{(time.perf_counter() - start) / 60:.1f} min on this machine."]
    OUT.write_text("\n".join(lines) + "\n")
    print(OUT.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

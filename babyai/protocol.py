"""BabyAI-C's protocol: the domains of each split per level and the methods compared. Read by
the runner (bench), the gate probe and the report alike."""

from __future__ import annotations

# Families x severities per split and level, chosen by the gate alone (benchmarks/babyai_gate_probe.py,
# reports/babyai_gate_probe.md: only the frozen policy and the oracles ran): on val, the first
# probed severity of a val family passing both gates; on test, those of the first two test families.
# Val and test families are disjoint.
LEVEL_DOMAINS: dict[str, dict[str, tuple[tuple[str, int], ...]]] = {
    # GoToLocal (reports/babyai_gate_probe.md): no candidate passed both gates. Val: blur-4, the only
    # val candidate in (a)'s band (its oracle recovers 0.17 of the gap); contrast 1-5 fall below 22%,
    # noise stays above 65%. Test: dark-3 (b passes, (a) misses at 67.8) and pixelate-4 ((a) passes,
    # the oracle recovers 0.16); pixelate-2 and warp-2 missed both.
    "GoToLocal": {
        "val": (("blur", 4),),
        "test": (("dark", 3), ("pixelate", 4)),
    },
    # GoToObjMazeS4R2, the multi-room level: NOT gated yet (no shipped policy for it yet; train one with
    # python -m assetbridge.babyai.train --level GoToObjMazeS4R2, then probe); these are placeholders.
    "GoToObjMazeS4R2": {
        "val": (("blur", 4),),
        "test": (("dark", 4), ("pixelate", 4)),
    },
}
SPLITS = ("val", "test")

# Run settings (bench.BenchConfig fields) that differ by level. The multi-room level's episodes
# are about 3.6x longer than GoToLocal's (27 expert steps against 7.5), so it walks fewer episodes
# per visit and fits on fewer labelled episodes, and the paper's IDEA (50 AdamW steps on every
# uncovered step: 28 s per GoToLocal episode) is not run there (costly_visits 0); its result on
# GoToLocal stands for it.
LEVEL_RUN: dict[str, dict[str, int]] = {
    "GoToObjMazeS4R2": {"episodes_per_visit": 6, "fit_episodes": 40, "costly_visits": 0},
}


def split_domains(level: str) -> dict[str, tuple[tuple[str, int], ...]]:
    """The (family, severity) pairs of each split on `level`; a clear error for a level without a protocol."""
    if level not in LEVEL_DOMAINS:
        raise ValueError(f"no BabyAI-C protocol for level {level!r}; levels with one: {sorted(LEVEL_DOMAINS)}")
    return LEVEL_DOMAINS[level]


METHODS = {
    "source": "Source (no adaptation)",
    "tent": "Tent (LayerNorm, per step)",
    "idea-paper": "IDEA, paper settings (clip bridge)",
    "ours": "Ours: token-map assets, windowed, gated, neutral start, entropy+KL",
}

"""BabyAI-C's protocol: the domains of each split per level and the methods compared. Read by
the runner (bench), the gate probe and the report alike."""

from __future__ import annotations

# Families x severities per split and level, chosen by the gate alone (benchmarks/babyai_gate_probe.py,
# reports/babyai_gate_probe.md: only the frozen policy and the oracles ran): on val, the first
# probed severity of a val family passing both gates; on test, those of the first two test families.
# Val and test families are disjoint.
LEVEL_DOMAINS: dict[str, dict[str, tuple[tuple[str, int], ...]]] = {
    # GoToLocal (reports/babyai_gate_probe.md, reports/babyai_gate_scan.md). Only intensity shifts pass
    # (b): a token map (per-channel scale and shift plus a rank-one term) can undo a change of gain or
    # offset of the view, not a blur, a pixelation, a warp or a colour change. Val: contrast-2 (the
    # oracles recover 1.02 of the gap). Test: dark-4 (0.81) and brightness-2 (0.94). brightness was
    # scanned among the val families; with one test family passing, it moved to test (the gate uses
    # only the frozen policy and the oracles, and a brightness domain has no seeded parts).
    "GoToLocal": {
        "val": (("contrast", 2),),
        "test": (("dark", 4), ("brightness", 2)),
    },
    # GoToObjMazeS4R2, the multi-room level (policy 82.6% clean on 500 layouts; reports/
    # babyai_gate_scan-gotoobjmazes4r2.md, 90 episodes per candidate). Test dark-2 passes both gates
    # (57.8 -> oracle token map 75.6, 0.72 of the gap). Val haze-2 (a family added for this level: the
    # intensity families' first steps already leave this policy at 20-35%) passes both (50.0 -> 88.9);
    # haze-1 was too mild (77.8) and noise-3 failed (b) (36.7, 0.31).
    "GoToObjMazeS4R2": {
        "val": (("haze", 2),),
        "test": (("dark", 2),),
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
    "entropy-kl": "Our earlier default: token-map assets, windowed, gated, neutral start, entropy+KL",
    "align": "Alignment alone (closed form, half-way, no test)",
    "align+test": "Alignment + prior test (no library)",
    "ours": "Ours: alignment + bridges from its library, prior test, shares what passed",
}

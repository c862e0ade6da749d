"""BabyAI-C's protocol: the domains of each split and the methods compared. Read by the
runner (bench) and the report alike."""

from __future__ import annotations

# Families x severities per split, chosen by the gate alone (benchmarks/babyai_gate_probe.py,
# reports/babyai_gate_probe.md: only the frozen policy and the oracles ran): on val, the first
# probed severity of a val family passing both gates; on test, those of the first two test families.
# Disjoint families; contrast and noise (val) and warp-3 (test) failed a gate.
SPLIT_DOMAINS = {
    "val": (("blur", 4),),
    "test": (("dark", 4), ("pixelate", 4)),
}
SPLITS = tuple(SPLIT_DOMAINS)

METHODS = {
    "source": "Source (no adaptation)",
    "tent": "Tent (LayerNorm, per step)",
    "idea-paper": "IDEA, paper settings (clip bridge)",
    "ours": "Ours: token-map assets, windowed, gated, neutral start, entropy+KL",
}

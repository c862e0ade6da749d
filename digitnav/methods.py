"""The methods compared on DigitNav-C, all behind the client's step interface."""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from assetbridge.client import AgentConfig, IdeaAgent, LocalLibrary, SourceAgent, TentAgent
from assetbridge.core import LibrarySpec

from .train import load_policy

SPEC = LibrarySpec(dim=64, prompt_len=4, k_max=32, lam=0.4, tau=0.7, feature_space="digitnav@shipped")


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    config: AgentConfig | None = None  # None: not an IDEA variant

    def make(self, source: np.ndarray, library: LocalLibrary | None = None, seed: int = 0, tau: float | None = None):
        """A fresh agent (and, for IDEA variants, its library unless one is given)."""
        if self.name == "source":
            return SourceAgent(load_policy())
        if self.name == "tent":
            policy = load_policy()  # its own copy: Tent changes LayerNorm parameters
            return TentAgent(policy, [policy.net.layers], lr=1e-3)
        config = replace(self.config, seed=seed, tau=tau if tau is not None else self.config.tau)
        return IdeaAgent(
            load_policy(), library if library is not None else LocalLibrary(SPEC), source, config, name=self.name
        )


PAPER = AgentConfig()

METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("source", "Source (no adaptation)"),
        Method("tent", "Tent"),
        Method("nearest", "Nearest-asset retrieval", replace(PAPER, bridge_method="nearest")),
        Method("dpcore", "DPCore-style weights", replace(PAPER, bridge_method="dpcore")),
        Method("idea-decay", "IDEA, layer-decay weights", replace(PAPER, weighting="decay")),
        Method("idea-paper", "IDEA, paper's clip bridge", replace(PAPER, bridge_method="paper")),
        Method("idea", "IDEA (Fisher + exact bridge)", PAPER),
        # Beyond the paper, chosen on the val splits: keep the prompted decision close to the unprompted one.
        Method("idea-kl", "IDEA + decision-preserving KL (ours)", replace(PAPER, keep_decision=10.0)),
    )
}

MAIN_METHODS = ("source", "tent", "nearest", "dpcore", "idea-decay", "idea-paper", "idea", "idea-kl")

# Component ablation (paper Table 5 shape): bridge construction x layer weighting.
ABLATION: dict[str, Method] = {
    f"{bridge}/{weighting}": Method(
        f"{bridge}/{weighting}",
        f"{bridge} bridge, {weighting} weights",
        replace(PAPER, bridge_method=bridge, weighting=weighting),
    )
    for bridge in ("nearest", "paper", "exact")
    for weighting in ("uniform", "decay", "fisher")
}


def method(name: str) -> Method:
    if name in METHODS:
        return METHODS[name]
    if name in ABLATION:
        return ABLATION[name]
    raise KeyError(f"unknown method {name!r}; known: {sorted(METHODS) + sorted(ABLATION)}")

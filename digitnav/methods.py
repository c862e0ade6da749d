"""The methods compared on DigitNav-C v2, all behind the client's step interface."""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import torch

from assetbridge.client import (
    UNSUPERVISED,
    AgentConfig,
    AssetLibrary,
    IdeaAgent,
    LocalLibrary,
    Policy,
    SourceAgent,
    StepResult,
    StepTrace,
    TentAgent,
)
from assetbridge.core import LibrarySpec

from .train import load_policy

SPEC = LibrarySpec(dim=64, prompt_len=4, k_max=32, lam=0.4, tau=0.7, feature_space="digitnav-v2@shipped")
# Libraries of token-map assets (a map of the visual tokens before fusion, docs/method.md): the
# same (4, C) tensors on the wire; the feature space names the kind so libraries never mix.
SPEC_MAP = LibrarySpec(dim=64, prompt_len=4, k_max=32, lam=0.4, tau=0.7, feature_space="digitnav-v2@shipped/token-map")
# Libraries of alignments (input-map assets, docs/method.md "Alignment and the acceptance test").
SPEC_INPUT = LibrarySpec(
    dim=64, prompt_len=4, k_max=32, lam=0.4, tau=0.7, feature_space="digitnav-v2@shipped/input-map"
)
SPECS = {"prompt": SPEC, "token_map": SPEC_MAP, "input_map": SPEC_INPUT}
WINDOW = 8  # steps per window for the options beyond the paper (chosen on val, docs/method.md)
GATES = (0.5, 0.7, 1.0, None)  # candidate abstention thresholds, chosen on val
FIT_LR = {"prompt": 3e-2, "token_map": 1e-2}  # AdamW rates of labelled fits (set on val_unseen blur)
PAPER = AgentConfig()
# Our earlier unsupervised default (beyond the paper): windowed statistics, abstention, a neutral start,
# and the decision-aware objective; chosen on the val splits only. Its gate still serves the labelled sharing.
ENTROPY_KL = AgentConfig(
    window=WINDOW, gate=0.7, objective="entropy-kl", kl_weight=1.0, init="neutral", steps=10, lr=1e-2
)
# Our unsupervised default: the client's (client.UNSUPERVISED, chosen on BabyAI-C's val domains), the same
# settings on every benchmark: the closed-form alignment of the image tokens, bridges from a library of the
# alignments that passed, the entropy test. It replaced entropy+KL here on the val splits' evidence
# (reports/digitnav.md; fresh seeds in reports/digitnav_unsup_seed_check.md).
OURS = UNSUPERVISED
# Training-free sharing of labelled assets: bridge from the library with the entropy+KL default's gate,
# never optimise.
BRIDGE_ONLY = replace(ENTROPY_KL, adapt=False)
# A fresh agent that only bridges from a library of shared alignments (aligns nothing itself; the test
# still judges each bridge before it acts).
BRIDGE_FROM_ALIGNED = replace(OURS, candidates=("bridge",), share=False)
# The alignment default's parts: without its library, and without its test.
ALIGN_ONLY = replace(UNSUPERVISED, candidates=("align",), accept="off", share=False)
ALIGN_TESTED = replace(UNSUPERVISED, candidates=("align",), share=False)


@dataclass(frozen=True)
class Method:
    name: str
    label: str
    config: AgentConfig | None = None  # None: not an IDEA variant
    cost: str = "cheap"  # "costly": optimises 50 AdamW steps on every uncovered step
    asset: str = "prompt"  # the asset kind: prompt (the paper), token_map or input_map (the alignment rows)

    def make(
        self,
        source: np.ndarray | None,
        library: AssetLibrary | None = None,
        seed: int = 0,
        neutral: np.ndarray | None = None,
    ) -> SourceAgent | TentAgent | IdeaAgent:
        """A fresh agent (and, for IDEA variants, its library unless one is given); source: the source
        statistics an IDEA variant compares with (None: the library's)."""
        if self.name == "source":
            return SourceAgent(load_policy())
        if self.name == "tent":
            policy = load_policy()  # its own copy: Tent changes LayerNorm parameters
            return TentAgent(policy, [policy.model.get_submodule("fusion")], lr=1e-3)
        if self.config is None:
            raise ValueError(f"method {self.name!r} is not an IDEA variant and has no agent config")
        config = replace(self.config, seed=seed)
        return IdeaAgent(
            load_policy(asset=self.asset),
            library if library is not None else LocalLibrary(SPECS[self.asset]),
            source,
            config,
            name=self.name,
            neutral_prompt=neutral if config.init == "neutral" else None,
        )


METHODS: dict[str, Method] = {
    m.name: m
    for m in (
        Method("source", "Source (no adaptation)"),
        Method("tent", "Tent (LayerNorm, per step)"),
        Method("nearest", "Nearest-asset retrieval", replace(PAPER, bridge_method="nearest"), "costly"),
        Method("dpcore", "DPCore-style weights", replace(PAPER, bridge_method="dpcore"), "costly"),
        Method("idea-paper", "IDEA, paper settings (clip bridge)", replace(PAPER, bridge_method="paper"), "costly"),
        Method("idea", "IDEA, Fisher + exact bridge", PAPER, "costly"),
        # the layer-weight ablation (the paper's component study compares layer-wise decay with Fisher; uniform is
        # the plain average): beside "idea", Fisher + exact bridge
        Method("idea-decay", "IDEA, layer decay weights + exact bridge", replace(PAPER, weighting="decay"), "costly"),
        Method(
            "idea-uniform", "IDEA, uniform layer weights + exact bridge", replace(PAPER, weighting="uniform"), "costly"
        ),
        Method(
            "ours",
            "Ours: alignment + bridges from its library, entropy test, shares what passed",
            OURS,
            asset="input_map",
        ),
        Method("align", "Alignment alone (closed form, half-way, no test)", ALIGN_ONLY, asset="input_map"),
        Method("align-test", "Alignment + entropy test (no library)", ALIGN_TESTED, asset="input_map"),
        Method(
            "entropy-kl",
            "Our earlier default: token-map assets, windowed, gated, neutral start, entropy+KL",
            ENTROPY_KL,
            asset="token_map",
        ),
    )
}
MAIN_METHODS = tuple(METHODS)


class FixedPromptAgent:
    """The oracle row: acts with the asset fitted on labelled episodes of the current domain
    (the benchmark tells it the domain; no agent can know that). Any benchmark's policy may be
    given (BabyAI-C uses this too); the default is the DigitNav policy for that asset kind."""

    name = "oracle"

    def __init__(self, prompts: dict[str, np.ndarray], asset: str = "prompt", policy: Policy | None = None) -> None:
        self.policy = policy if policy is not None else load_policy(asset=asset)
        self.prompts = {k: torch.as_tensor(v, dtype=torch.float64) for k, v in prompts.items()}
        self.prompt: torch.Tensor | None = None
        self._step = 0

    def enter(self, domain_key: str) -> None:
        self.prompt = self.prompts.get(domain_key)

    def reset(self) -> None:
        pass

    def step(self, observation: Any) -> StepResult:
        with torch.no_grad():
            logits = self.policy(observation, self.prompt).logits
        trace = StepTrace(self._step, int(torch.argmax(logits)), int(logits.shape[0]), covered=self.prompt is not None)
        self._step += 1
        return StepResult(trace.action, trace)


def method(name: str) -> Method:
    if name in METHODS:
        return METHODS[name]
    raise KeyError(f"unknown method {name!r}; known: {sorted(METHODS)}")

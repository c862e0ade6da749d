"""Assets fitted offline on a batch of steps, beside the paper's online ones (docs/method.md).

- from labelled episodes: a robot (or an operator) with a few demonstrated or
  corrected episodes in one domain fits a prompt to their actions by
  cross-entropy, checks it on held-out labelled episodes of the same domain, and
  shares it only if it beats the unprompted policy there. The library then hands
  that correction to every agent whose statistics land near it, with no
  optimisation on their side.
- the neutral source asset: a prompt fitted to reproduce the unprompted policy's
  own decisions on source data, addressed by the source statistics, so the hull
  of every library contains "change nothing" and new prompts can start from it.

Both are addressed by the statistics of the *unprompted* forward at the window
granularity the agents use online (adapt.windowed_stats).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any

import numpy as np
import torch

from .adapt import Fitted, HeldOut, fit_prompt, heldout_check, neutral_targets, windowed_stats
from .library import AssetLibrary
from .policy import Policy

LabelledStep = tuple[Any, int]  # (observation, the right action)


@dataclass(frozen=True)
class FittedAsset:
    """prompt (L, C) float32; stats (2C,) float32; uncertainty from the held-out loss."""

    prompt: np.ndarray
    stats: np.ndarray
    uncertainty: float
    heldout: HeldOut
    losses: list[float]

    @property
    def shareable(self) -> bool:
        return self.heldout.helps

    def record(self) -> dict[str, Any]:
        """The asset and its held-out check as JSON-ready data (a benchmark's fit record)."""
        return {
            "prompt": self.prompt.tolist(),
            "stats": self.stats.tolist(),
            "uncertainty": self.uncertainty,
            "heldout": asdict(self.heldout),
            "shareable": self.shareable,
        }


def address(policy: Policy, observations: Sequence[Any], window: int) -> np.ndarray:
    """Windowed last-layer statistics of the unprompted forward over steps in order: (2C,)."""
    with torch.no_grad():
        last = [policy(o, None).layers[-1].double() for o in observations]
    return windowed_stats(last, window)


def fit_labelled_asset(
    policy: Policy,
    train: Sequence[LabelledStep],
    heldout: Sequence[LabelledStep],
    prompt_len: int,
    window: int,
    **fit: Any,
) -> FittedAsset:
    """A prompt fitted on labelled steps of one domain, judged on held-out ones.

    train, heldout: (observation, action) in episode order (the order sets the windows).
    fit: epochs, batch_size, lr, weight_decay, seed of adapt.fit_prompt.
    """
    if not train or not heldout:
        raise ValueError("a labelled asset needs training steps and held-out steps")
    observations, actions = [o for o, _ in train], [int(a) for _, a in train]
    fitted = fit_prompt(policy, observations, actions, prompt_len, **fit)
    check = heldout_check(policy, fitted.prompt, [o for o, _ in heldout], [int(a) for _, a in heldout])
    return _asset(fitted, address(policy, observations, window), check)


def share(library: AssetLibrary, asset: FittedAsset, agent_id: str | None = None) -> str | None:
    """Submit a fitted asset if it proved itself on held-out steps; returns the library's action or None."""
    if not asset.shareable:
        return None
    return library.submit(asset.prompt, asset.stats, asset.uncertainty, agent_id=agent_id)


def fit_neutral_asset(
    policy: Policy, source_observations: Sequence[Any], prompt_len: int, window: int, **fit: Any
) -> FittedAsset:
    """The source asset: a prompt that reproduces pi_0 on source steps, at Gamma_S.

    Its held-out check is its agreement with pi_0 on the last fifth of the steps.
    """
    cut = max(1, len(source_observations) * 4 // 5)
    train, rest = list(source_observations[:cut]), list(source_observations[cut:]) or list(source_observations)
    fitted = fit_prompt(policy, train, neutral_targets(policy, train), prompt_len, **fit)
    with torch.no_grad():
        agreed = [int(torch.argmax(policy(o, None).logits)) for o in rest]
    check = heldout_check(policy, fitted.prompt, rest, agreed)
    return _asset(fitted, address(policy, source_observations, window), check)


def _asset(fitted: Fitted, stats: np.ndarray, check: HeldOut) -> FittedAsset:
    """The uncertainty of an asset fitted offline is its held-out cross-entropy."""
    return FittedAsset(fitted.prompt.float().cpu().numpy(), stats, float(check.loss), check, fitted.losses)

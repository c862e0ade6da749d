"""What every DigitNav-C run starts from: the source statistics, the neutral asset, a fresh
library holding both, and the expert's labelled steps. Shared by the benchmark and the demo."""

from __future__ import annotations

from collections.abc import Iterable
from functools import lru_cache
from typing import TYPE_CHECKING

import numpy as np

from .images import split_pools
from .methods import SPEC, SPECS, WINDOW
from .policy import Observation, observe
from .train import load_policy
from .world import Episode, training_episodes

if TYPE_CHECKING:
    from assetbridge.client import LocalLibrary
    from assetbridge.client.fitted import FittedAsset


@lru_cache(maxsize=4)
def source_statistics(window: int | None = None) -> np.ndarray:
    """Gamma_S per layer from 128 clean training trajectories (None: pooled, the paper; W: per window)."""
    from assetbridge.client.adapt import source_stats

    policy = load_policy()
    episodes = training_episodes(split_pools(0), 128, seed=99)
    return source_stats(policy, [expert_observations(e) for e in episodes], window=window)


@lru_cache(maxsize=1)
def source_statistics_with_inputs(window: int = 32) -> np.ndarray:
    """(M + 1, 2C): the input moments at the policy's embed point, then Gamma_S per layer, from the same
    128 clean trajectories, per window of `window` steps (what an aligning agent and its library carry)."""
    from assetbridge.client.adapt import source_stats

    policy = load_policy(asset="input_map")
    episodes = training_episodes(split_pools(0), 128, seed=99)
    return source_stats(policy, [expert_observations(e) for e in episodes], window=window, inputs=True)


def expert_observations(episode: Episode) -> list[Observation]:
    """The observations along the expert's path of one episode."""
    return [observe(episode, n, t, list(episode.path[: t + 1])) for t, n in enumerate(episode.path)]


def labelled_steps(episodes: Iterable[Episode]) -> list[tuple[Observation, int]]:
    """(observation, the expert's action) for every step of the episodes."""
    return [
        (observe(e, n, t, list(e.path[: t + 1])), e.right_action(t)) for e in episodes for t, n in enumerate(e.path)
    ]


@lru_cache(maxsize=1)
def neutral_asset() -> FittedAsset:
    """The source asset of a token-map library: the identity (zeros), exactly neutral, at the windowed Gamma_S."""
    from assetbridge.client.adapt import HeldOut
    from assetbridge.client.fitted import FittedAsset, address

    episodes = training_episodes(split_pools(0), 80, seed=98)
    observations = [o for e in episodes for o in expert_observations(e)]
    stats = address(load_policy(asset="token_map"), observations, WINDOW)
    return FittedAsset(np.zeros((4, SPEC.dim), np.float32), stats, 0.0, HeldOut(1.0, 1.0, 0.0, 0.0), [])


def identity_map() -> np.ndarray:
    """The input-map asset that changes nothing (zeros): what a library of alignments starts with."""
    return np.zeros((SPECS["input_map"].prompt_len, SPECS["input_map"].dim), np.float32)


def aligned_library() -> LocalLibrary:
    """A library of alignments (input-map assets, our unsupervised default's): the source's input moments as
    its first statistics row, and the identity addressed by them (what a deployment's library starts with)."""
    from assetbridge.client import LocalLibrary

    library = LocalLibrary(SPECS["input_map"])
    source = source_statistics_with_inputs()
    library.set_source_stats(source)
    library.submit(identity_map(), source[0], 0.0, agent_id="neutral")
    return library


def fresh_library(with_neutral: bool = True) -> LocalLibrary:
    """A token-map library with the windowed source statistics (and the neutral asset)."""
    from assetbridge.client import LocalLibrary

    library = LocalLibrary(SPECS["token_map"])
    library.set_source_stats(source_statistics(WINDOW))
    if with_neutral:
        n = neutral_asset()
        library.submit(n.prompt, n.stats, n.uncertainty, agent_id="neutral")
    return library

"""Running any agent on BabyAI-C: episodes, streams of visual domains, and the metrics.

The public entry point is `run_domains`: it walks an agent (anything with the client's
`reset()` / `step(observation)` interface: SourceAgent, TentAgent, IdeaAgent, ...)
through a stream of domains given as plain callables `corrupt(image, rng) -> image`
on the RGB view, so a user can test the shifts of their own deployment:

    from assetbridge.babyai.run import run_domains
    rows = run_domains(agent, {"my-fog": fog}, level=LEVEL, visits=3, episodes_per_visit=10)

`run_domains_in_turn` walks several agents through the same episodes in turn, episode by
episode (a cost comparison timed under one load).

Metrics per episode: success (the mission done before minigrid's step limit), SPL with
the bot's path length on the same seed as the reference, episode length, ms per
episode, and the steps a bridge answered (coverage).
"""

from __future__ import annotations

import time
import zlib
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
import torch

from .env import EVAL_SEEDS, LEVEL, SEED_SPAN, BabyAIEnv, bot_demo, encode_mission, make_env, quiet_reset, tiles
from .policy import HISTORY, Observation
from .shifts import Corruption, checked

if TYPE_CHECKING:
    from assetbridge.client import Agent


def observation(view: np.ndarray, taken: Sequence[int], mission: np.ndarray) -> Observation:
    return Observation(
        view=torch.from_numpy(tiles(view)),
        history=torch.tensor(list(taken[-HISTORY:]), dtype=torch.long),
        mission=torch.from_numpy(mission),
    )


@dataclass
class EpisodeResult:
    seed: int
    success: bool
    steps: int
    reference: int  # the bot's episode length on the same seed
    spl: float
    ms: float
    covered: int
    optimised: int
    library: int  # steps acting with an asset the library gave (StepTrace.from_library)


def run_episode(
    agent: Agent,
    level: str,
    seed: int,
    corrupt: Corruption,
    rng: np.random.Generator,
    env: BabyAIEnv | None = None,
) -> EpisodeResult:
    """The agent acts until the mission succeeds or minigrid's step limit ends the episode."""
    env = env or make_env(level)
    reference = bot_demo(level, seed, env).steps
    obs, _ = quiet_reset(env, seed)
    mission = encode_mission(obs["mission"])
    agent.reset()
    taken: list[int] = []
    covered = optimised = library = 0
    reward, done = 0.0, False
    start = time.perf_counter()
    while not done:
        result = agent.step(observation(corrupt(obs["image"], rng), taken, mission))
        covered += bool(result.trace.covered)
        optimised += bool(result.trace.optimised)
        library += result.trace.from_library
        taken.append(int(result.action))
        obs, reward, terminated, truncated, _ = env.step(int(result.action))
        done = terminated or truncated
    success = bool(reward > 0)
    return EpisodeResult(
        seed=seed,
        success=success,
        steps=len(taken),
        reference=reference,
        spl=float(success) * reference / max(len(taken), reference),
        ms=1e3 * (time.perf_counter() - start),
        covered=covered,
        optimised=optimised,
        library=library,
    )


def episode_seeds(tag: str, visit: int, count: int, base: int = EVAL_SEEDS) -> list[int]:
    """Seeds of one visit's episodes: new layouts on every visit, fixed by (tag, visit)."""
    rng = np.random.default_rng([zlib.crc32(tag.encode()), visit])
    return (base + rng.choice(SEED_SPAN, size=count, replace=False)).tolist()


def run_domains(
    agent: Agent,
    domains: Mapping[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]],
    level: str = LEVEL,
    visits: int = 3,
    episodes_per_visit: int = 10,
    seed: int = 0,
    on_visit: Callable[[str], None] | None = None,
    progress: Callable[[], None] | None = None,
    first_round: int = 0,
) -> list[dict[str, Any]]:
    """Walk the agent through `visits` rounds over the named domains (round-robin), each
    visit a batch of new episodes; returns one row per episode (keys: visit, episode,
    domain, success, spl, steps, reference, ms, covered, optimised, library).

    Every callable is checked on every call: it must return the view's shape and uint8.
    Episodes and per-view randomness depend only on (seed, domain name, round), so two
    agents run on the same arguments see identical episodes (paired comparisons); a visit
    is named "domain#round". first_round starts later in the same sequence of rounds (a
    fleet splits one stream between agents by calling this per visit)."""
    walked = _walk_in_turn(
        {"agent": agent}, domains, level, visits, episodes_per_visit, seed, on_visit, progress, first_round
    )
    return walked["agent"]


def run_domains_in_turn(
    agents: Mapping[str, Agent],
    domains: Mapping[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]],
    level: str = LEVEL,
    visits: int = 3,
    episodes_per_visit: int = 10,
    seed: int = 0,
) -> dict[str, list[dict[str, Any]]]:
    """Each agent's rows of run_domains on the same arguments, walked in turn episode by episode (every
    agent's first episode, then every agent's second, ...): each agent sees exactly the episodes and views
    its own run_domains gives it, and their timings are made side by side, so that a ratio of their costs
    holds whatever else loads the machine meanwhile (the benchmark's cost goal)."""
    if not agents:
        raise ValueError("run_domains_in_turn needs at least one agent")
    return _walk_in_turn(agents, domains, level, visits, episodes_per_visit, seed)


def _walk_in_turn(
    agents: Mapping[str, Agent],
    domains: Mapping[str, Callable[[np.ndarray, np.random.Generator], np.ndarray]],
    level: str,
    visits: int,
    episodes_per_visit: int,
    seed: int,
    on_visit: Callable[[str], None] | None = None,
    progress: Callable[[], None] | None = None,
    first_round: int = 0,
) -> dict[str, list[dict[str, Any]]]:
    if not domains:
        raise ValueError("run_domains needs at least one domain")
    wrapped = {name: checked(fn, name) for name, fn in domains.items()}
    env = make_env(level)
    rows: dict[str, list[dict[str, Any]]] = {k: [] for k in agents}
    for round_ in range(first_round, first_round + visits):
        for name, corrupt in wrapped.items():
            if on_visit is not None:
                on_visit(name)
            # each agent its own stream of per-view randomness, the same one for every agent
            rngs = {k: np.random.default_rng([seed, zlib.crc32(name.encode()), round_]) for k in agents}
            for i, s in enumerate(episode_seeds(f"{level}/{name}/{seed}", round_, episodes_per_visit)):
                for k, agent in agents.items():
                    r = run_episode(agent, level, s, corrupt, rngs[k], env)
                    rows[k].append(
                        {
                            "visit": f"{name}#{round_}",
                            "episode": i,
                            "domain": name,
                            "success": r.success,
                            "spl": r.spl,
                            "steps": r.steps,
                            "reference": r.reference,
                            "ms": r.ms,
                            "covered": r.covered,
                            "optimised": r.optimised,
                            "library": r.library,
                        }
                    )
                if progress is not None:
                    progress()
    return rows


def labelled_steps(
    level: str, corrupt: Corruption, seeds: Sequence[int], seed: int = 0
) -> list[tuple[Observation, int]]:
    """The expert's demonstrations on `seeds` (`expert.expert_demo`), seen through the domain:
    (observation, the expert's action) in order."""
    from .expert import expert_demo

    env = make_env(level)
    rng = np.random.default_rng(seed)
    out: list[tuple[Observation, int]] = []
    for s in seeds:
        demo = expert_demo(level, s, env)
        mission = encode_mission(demo.mission)
        for t, view in enumerate(demo.views):
            out.append((observation(corrupt(view, rng), demo.actions[:t].tolist(), mission), int(demo.actions[t])))
    return out

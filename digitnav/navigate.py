"""Running agents through episodes, and the VLN metrics (paper appendix; distances in hops).

TL   trajectory length: moves made
NE   navigation error: shortest-path hops from where the agent stopped to the goal
SR   success: stopped at the goal (NE = 0)
OSR  oracle success: the goal was visited at some step
SPL  success weighted by path length: SR * l / max(TL, l), l the start-goal shortest path
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

from assetbridge.client import Agent, Policy, StepTrace

from .policy import observe
from .stats import Metric
from .stats import summarise as summarise_rows
from .world import Episode


@dataclass
class EpisodeResult:
    house: str
    domain: str
    tl: int
    ne: int
    success: bool
    oracle: bool
    spl: float
    ms: float  # the agent's episode, the environment included; the reference's audit forwards are not
    steps: int
    covered: int  # steps answered by a bridge
    optimised: int  # steps that built a new asset
    library: int  # steps acting with an asset the library gave (StepTrace.from_library)
    traces: list[StepTrace] = field(default_factory=list, repr=False)
    audit: list[tuple[str, bool, bool]] = field(
        default_factory=list, repr=False
    )  # (kind, agent right, reference right) per on-path step
    audit_ms: float = 0.0  # the reference's forwards, timed apart and left out of ms


def step_kind(trace: StepTrace) -> str:
    if trace.skipped:
        return "skipped"
    if trace.covered:
        return "covered"
    return "optimised" if trace.optimised else "plain"


def on_path(episode: Episode, walked: list[int]) -> bool:
    """Every move so far followed the described path (so the right action is known)."""
    return len(walked) <= len(episode.path) and tuple(walked) == episode.path[: len(walked)]


def run_episode(
    agent: Agent, episode: Episode, keep_traces: bool = False, reference: Policy | None = None
) -> EpisodeResult:
    """The agent acts until it picks STOP or runs out of steps (len(instruction) + 3).

    reference: a policy whose unprompted choice is compared with the agent's on every
    step taken on the described path (where the right action is known). Its forwards are
    timed apart (audit_ms) and left out of the episode's ms, which is the agent's cost.
    """
    import torch

    house = episode.house
    node, moves, walked = episode.start, 0, [episode.start]
    traces: list[StepTrace] = []
    audit: list[tuple[str, bool, bool]] = []
    start = time.perf_counter()
    audited = 0.0  # seconds spent in the reference's audit forwards
    agent.reset()
    for _ in range(episode.max_steps):
        observation = observe(episode, node, moves, walked)
        result = agent.step(observation)
        traces.append(result.trace)
        neighbours = house.adjacency[node]
        if reference is not None and on_path(episode, walked):
            right = episode.right_action(moves)
            audit_start = time.perf_counter()
            with torch.no_grad():
                ref_action = int(torch.argmax(reference(observation).logits))
            audited += time.perf_counter() - audit_start
            audit.append((step_kind(result.trace), result.action == right, ref_action == right))
        if result.action >= len(neighbours):  # STOP
            break
        node = neighbours[result.action]
        moves += 1
        walked.append(node)
    visited = set(walked)
    elapsed_ms = 1e3 * (time.perf_counter() - start - audited)
    ne = int(house.distances_from(episode.goal)[node])
    shortest = int(house.distances_from(episode.start)[episode.goal])
    success = ne == 0
    return EpisodeResult(
        house=house.house_id,
        domain=house.domain.name,
        tl=moves,
        ne=ne,
        success=success,
        oracle=episode.goal in visited,
        spl=float(success) * shortest / max(moves, shortest),
        ms=elapsed_ms,
        steps=len(traces),
        covered=sum(bool(t.covered) for t in traces),
        optimised=sum(bool(t.optimised) for t in traces),
        library=sum(t.from_library for t in traces),
        traces=traces if keep_traces else [],
        audit=audit,
        audit_ms=1e3 * audited,
    )


EPISODE_METRICS: tuple[Metric, ...] = (
    ("TL", "tl", "mean"),
    ("NE", "ne", "mean"),
    ("SR", "success", "%"),
    ("OSR", "oracle", "%"),
    ("SPL", "spl", "%"),
    ("ms", "ms", "mean"),
    ("coverage", "covered", "% of steps"),
)


def summarise(results: list[EpisodeResult]) -> dict[str, float]:
    return summarise_rows([vars(r) for r in results], EPISODE_METRICS)

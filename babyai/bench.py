"""The BabyAI-C benchmark: gates, methods, sharing protocols; writes reports/babyai.md.

    python -m assetbridge.babyai.bench [--quick] [--workers 2] [--from-cache]

Every method walks the same streams through `run.run_domains` (paired episodes). A stream
visits each domain of a split several times, each visit a batch of new layouts. Settings of
our options are chosen on the val families only; the test families are run once.
Results are cached per task in reports/.runs-babyai.jsonl, so an interrupted run resumes.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path
from typing import Any

import numpy as np
import torch

from assetbridge.client import (
    UNSUPERVISED,
    Agent,
    AgentConfig,
    AssetLibrary,
    IdeaAgent,
    LocalLibrary,
    Policy,
    SourceAgent,
    TentAgent,
)
from assetbridge.core import LibrarySpec
from assetbridge.digitnav.harness import (
    add_labelled,
    fit_row,
    fleet_server,
    main_row,
    oracle_assets,
    row_identity,
    same_settings,
    shared_row,
)
from assetbridge.digitnav.methods import BRIDGE_ONLY, ENTROPY_KL, FIT_LR, GATES, PAPER, WINDOW, FixedPromptAgent
from assetbridge.digitnav.pools import Task, TaskRunner, forget_cached
from assetbridge.digitnav.stats import Row

from .env import FIT_SEEDS, LEVEL
from .policy import DIM
from .protocol import LEVEL_DOMAINS, LEVEL_RUN, METHODS, SPLITS, split_domains
from .report import write_report
from .run import episode_seeds, labelled_steps, run_domains, run_domains_in_turn
from .shifts import Domain
from .train import load_policy

ALIGN_WINDOW = 32  # an aligning agent's window (steps): its moments, its test's observations
# Our unsupervised default (docs/method.md, "Alignment and the acceptance test"), chosen on val only
# (reports/babyai_align_probe.md: every family at two severities on val domains, 20 episodes each):
# half-way alignment judged by the window's mean entropy was the one variant with no val domain made
# worse by more than one episode in four (+13.0 mean; untested three-quarter alignment +15.0 but
# noise-4 -20, haze-4 -10; untested full +11.8 with noise and haze -10 to -15).
# The change threshold (restart the window when its newest 8 steps are further from the rest than the
# rest is from the source) was chosen on a val stream of five val domains in turn (120 episodes: no
# restart +16.7, 0.5 +16.7, 1.0 +20.0; unresolved between them).
# The acceptance test is the prior test (AgentConfig(accept="prior"): the window's mean entropy plus its mean
# decision's KL from the frozen policy's action marginal on clean source steps), BabyAI-C's default since
# 2026-12-25: on the val streams (benchmarks/babyai_refine_probe.py --change accept=prior, seeds 0-2) it
# gained +3.1 [+1.1, +5.3] over the entropy test on GoToLocal and tied on the maze (+0.0 [-1.9, +1.9]),
# the rule written before it ran. It needs a fixed action set and the source's action marginal
# (source_action_prior), which a BabyAI-C agent has; DigitNav-C's varying candidate sets keep the entropy
# test (the client's UNSUPERVISED).
# Decisions every 16 steps, with a check for a change of environment every 8 (a detected change restarts
# the window and decides at once), since 2026-12-25 (docs/method.md, "Deciding half as often"): a decision
# scores three candidates on the 32-step window, about two thirds of the default's time, and the default
# cost 3.61x a plain step on both levels. On the val streams, paired with deciding every 8 steps: seeds
# 0-2 GoToLocal +0.3 [-0.6, +1.1], the maze -0.9 [-3.2, +1.4] (the first rule missed by its lower end);
# the one registered replication, seeds 3-5, GoToLocal -0.6 [-2.2, +0.8], the maze -0.5 [-1.4, +0.0]
# (rule: at least -1 with the lower end at least -3 on both levels): adopted.
ALIGNED_EVERY_8 = replace(UNSUPERVISED, accept="prior")  # the default until then, kept as a probe variant
ALIGNED = replace(ALIGNED_EVERY_8, decide_every=16, change_every=8)
ALIGN_TESTED = replace(ALIGNED, candidates=("align",), share=False)  # alignment + test, no library
ALIGN_UNTESTED = replace(ALIGN_TESTED, accept="off")  # alignment alone, no test
# A fresh agent that only bridges from a library of shared alignments (its own alignment off).
BRIDGE_FROM_ALIGNED = replace(ALIGNED, candidates=("bridge",), share=False)
# The smoke run leaves out the ablations of our default (the same code path with other settings) and our
# earlier default, whose entropy + KL optimisation the labelled + online sharing row still runs.
QUICK_SKIPS = ("align", "align+test", "entropy-kl")
METHOD_CONFIGS = {"ours": ALIGNED, "align": ALIGN_UNTESTED, "align+test": ALIGN_TESTED, "entropy-kl": ENTROPY_KL}


def spec(level: str, kind: str) -> LibrarySpec:
    """The library of `kind` assets (prompt or token_map) for the shipped policy of `level`."""
    return LibrarySpec(
        dim=DIM, prompt_len=4, k_max=32, lam=0.4, tau=0.7, feature_space=f"babyai-{level.lower()}@shipped/{kind}"
    )


# Our default, the paper's settings, the fits' learning rates and the candidate abstention gates are
# DigitNav-C's, chosen there on val: nothing below is tuned on BabyAI except the sharing gate (on val).


@dataclass(frozen=True)
class BenchConfig:
    level: str = LEVEL
    seed: int = 0
    domains_per_family: int = 2
    visits: int = 6  # visits per domain
    episodes_per_visit: int = 10
    fit_episodes: int = 60  # labelled (expert) episodes per domain for the oracle and shared assets
    heldout_episodes: int = 20
    fit_epochs: int = 20
    costly_visits: int = 1  # visits walked by the paper's IDEA (50 AdamW steps per uncovered step); 0: not run
    paper_steps: int = PAPER.steps  # the paper's IDEA's AdamW steps per uncovered step (the paper's 50)
    asset: str = "prompt"

    @classmethod
    def for_level(cls, level: str, **changes: Any) -> BenchConfig:
        """The run settings of a level (protocol.LEVEL_RUN over the defaults), then `changes`."""
        return cls(level=level, **{**LEVEL_RUN.get(level, {}), **changes})


def domains(split: str, config: BenchConfig) -> dict[str, Domain]:
    """The split's domains by name (family-severity-k); seeds depend on the split and config.seed only."""
    out: dict[str, Domain] = {}
    for family, severity in split_domains(config.level)[split]:
        for k in range(config.domains_per_family):
            seed = zlib.crc32(f"babyai/{split}/{family}/{config.seed}/{k}".encode()) % 100_000
            out[f"{family}-{severity}-{k}"] = Domain(family, severity, seed)
    return out


@lru_cache(maxsize=4)
def source_statistics(level: str, window: int | None) -> np.ndarray:
    """Gamma_S per layer from 128 clean expert episodes on training seeds (None: pooled; W: per window)."""
    from assetbridge.client.adapt import source_stats

    return source_stats(load_policy(level), _clean_trajectories(level), window=window)


@lru_cache(maxsize=2)
def source_statistics_with_inputs(level: str, window: int = ALIGN_WINDOW) -> np.ndarray:
    """(M + 1, 2C): the input moments at the policy's embed point, then Gamma_S per layer, from the same
    128 clean expert episodes, per window of `window` steps (an aligning agent's granularity)."""
    from assetbridge.client.adapt import source_stats

    return source_stats(load_policy(level, "input_map"), _clean_trajectories(level), window=window, inputs=True)


@lru_cache(maxsize=2)
def source_action_prior(level: str) -> np.ndarray:
    """(A,): the frozen policy's mean action distribution on the same clean expert episodes, the prior test's
    reference (AgentConfig(accept="prior"))."""
    from assetbridge.client.adapt import source_actions

    return source_actions(load_policy(level, "input_map"), _clean_trajectories(level))


def _clean_trajectories(level: str) -> list[list[Any]]:
    """The source data of every statistics row: 128 clean expert episodes on training seeds."""
    return [[o for o, _ in labelled_steps(level, Domain(), [s])] for s in range(50_000, 50_128)]


@lru_cache(maxsize=2)
def neutral_stats(level: str) -> np.ndarray:
    from assetbridge.client.fitted import address

    steps = labelled_steps(level, Domain(), list(range(60_000, 60_080)))
    return address(load_policy(level, "token_map"), [o for o, _ in steps], WINDOW)


def fresh_library(level: str, kind: str) -> LocalLibrary:
    """A library with the windowed source statistics; a token-map library also holds the identity. An
    input-map library (our unsupervised default's) carries the source's input moments as its first
    statistics row, the source's action prior (the prior test's), and the identity addressed by them."""
    library = LocalLibrary(spec(level, kind))
    if kind == "input_map":
        source = source_statistics_with_inputs(level)
        library.set_source_stats(source, source_action_prior(level))
        library.submit(np.zeros((4, DIM), np.float32), source[0], 0.0, agent_id="neutral")
        return library
    library.set_source_stats(source_statistics(level, WINDOW))
    if kind == "token_map":
        library.submit(np.zeros((4, DIM), np.float32), neutral_stats(level), 0.0, agent_id="neutral")
    return library


def make_agent(
    name: str,
    config: BenchConfig,
    library: AssetLibrary | None = None,
    agent_config: AgentConfig | None = None,
    from_library: bool = False,
) -> SourceAgent | TentAgent | IdeaAgent:
    """A fresh agent of a method (protocol.METHODS). "ours" is our unsupervised default (ALIGNED): the
    closed-form alignment at the policy's embed point, bridges from an input-map library, the label-free
    test; library: the one it bridges from and shares to (default a fresh input-map library).
    from_library: an aligning agent takes the source's statistics and action prior from the library, as a
    robot with no source data does, instead of computing them here (the same values where the library
    holds this level's)."""
    level = config.level
    if name == "source":
        return SourceAgent(load_policy(level))
    if name == "tent":
        policy = load_policy(level)
        return TentAgent(policy, [policy.model.get_submodule("fusion")], lr=1e-3)
    if name in ("ours", "align", "align+test"):
        library = library if library is not None else fresh_library(level, "input_map")
        return IdeaAgent(
            load_policy(level, "input_map"),
            library,
            None if from_library else source_statistics_with_inputs(level),
            replace(agent_config or METHOD_CONFIGS[name], seed=config.seed),
            name=name,
            source_actions=None if from_library else source_action_prior(level),
        )
    if name == "entropy-kl":
        return token_map_agent(config, library, agent_config or ENTROPY_KL, name)
    if name == "idea-paper":
        return IdeaAgent(
            load_policy(level),
            LocalLibrary(spec(level, "prompt")),
            source_statistics(level, None),
            replace(PAPER, bridge_method="paper", steps=config.paper_steps, seed=config.seed),
            name=name,
        )
    raise KeyError(f"unknown method {name!r}")


def token_map_agent(
    config: BenchConfig, library: AssetLibrary | None, agent_config: AgentConfig, name: str = "token-map"
) -> IdeaAgent:
    """An IDEA agent over a token-map library (the labelled assets' kind, and our earlier default's)."""
    level = config.level
    return IdeaAgent(
        load_policy(level, "token_map"),
        library if library is not None else fresh_library(level, "token_map"),
        source_statistics(level, WINDOW),
        replace(agent_config, seed=config.seed),
        name=name,
        neutral_prompt=np.zeros((4, DIM)),
    )


def _walk(
    agent: Agent,
    split: str,
    config: BenchConfig,
    visits: int | None = None,
    on_visit: Callable[[str], None] | None = None,
) -> list[Row]:
    torch.set_num_threads(1)
    return run_domains(
        agent,
        domains(split, config),
        config.level,
        visits=visits or config.visits,
        episodes_per_visit=config.episodes_per_visit,
        seed=config.seed,
        on_visit=on_visit,
    )


def run_method(name: str, split: str, config: BenchConfig) -> Row:
    torch.manual_seed(config.seed)
    agent = make_agent(name, config)
    start = time.perf_counter()
    rows = _walk(agent, split, config, config.costly_visits if name == "idea-paper" else None)
    return main_row(name, split, rows, seconds=time.perf_counter() - start)


def run_cost(split: str, config: BenchConfig) -> Row:
    """The cost goal's measurement: the frozen policy and our default walk the split's episodes in turn,
    episode by episode (run_domains_in_turn), so both are timed under the same load; each walk's outcomes
    are those of its main row (the same episodes, the same agent)."""
    torch.manual_seed(config.seed)
    agents = {"source": make_agent("source", config), "ours": make_agent("ours", config)}
    torch.set_num_threads(1)
    start = time.perf_counter()
    walked = run_domains_in_turn(
        agents,
        domains(split, config),
        config.level,
        visits=config.visits,
        episodes_per_visit=config.episodes_per_visit,
        seed=config.seed,
    )
    return {"kind": "cost", "split": split, **walked, "seconds": time.perf_counter() - start}


def run_clean(config: BenchConfig) -> Row:
    """The frozen policy on clean episodes: the top of every gate's gap."""
    torch.set_num_threads(1)
    episodes = max(config.episodes_per_visit, 50 if config.visits > 1 else 5)
    rows = run_domains(
        SourceAgent(load_policy(config.level)), {"clean": Domain()}, config.level, 4, episodes, config.seed
    )
    return {"kind": "clean", "rows": rows}


def fit_domain(split: str, name: str, config: BenchConfig, kind: str, policy: Policy | None = None) -> Row:
    """The labelled asset of one domain: fitted on the expert's episodes (fit seeds, never evaluated), judged on
    held-out ones. policy: the one to fit (default the shipped network; benchmarks/labelled_fit.py passes it wrapped)."""
    from assetbridge.client.fitted import fit_labelled_asset

    torch.set_num_threads(1)
    domain = domains(split, config)[name]
    seeds = episode_seeds(
        f"fit/{config.level}/{split}/{name}/{config.seed}", 0, config.fit_episodes + config.heldout_episodes, FIT_SEEDS
    )
    steps_train = labelled_steps(config.level, domain, seeds[: config.fit_episodes], seed=1)
    steps_held = labelled_steps(config.level, domain, seeds[config.fit_episodes :], seed=2)
    start = time.perf_counter()
    fitted = fit_labelled_asset(
        load_policy(config.level, kind) if policy is None else policy,
        steps_train,
        steps_held,
        4,
        WINDOW,
        epochs=config.fit_epochs,
        lr=FIT_LR[kind],
    )
    return fit_row(split, name, kind, fitted, time.perf_counter() - start)


def run_oracle(split: str, fits: list[Row], config: BenchConfig, kind: str) -> Row:
    agent = FixedPromptAgent(oracle_assets(fits, split, kind), kind, policy=load_policy(config.level, kind))
    return main_row(f"oracle-{kind}", split, _walk(agent, split, config, on_visit=agent.enter))


def labelled_library(fits: list[Row], split: str, config: BenchConfig, leave_out: str | None = None) -> LocalLibrary:
    library = fresh_library(config.level, "token_map")
    return add_labelled(library, fits, split, family=lambda domain: domain.split("-")[0], leave_out=leave_out)


def _shared(
    protocol: str, split: str, gate: float | None, agent: Agent, config: BenchConfig, library: LocalLibrary
) -> Row:
    """A sharing protocol's row: the agent walks the split's stream bridging from (and maybe adding to) library."""
    return shared_row(protocol, split, gate, _walk(agent, split, config), library_size=library.library.size)


def run_shared(split: str, fits: list[Row], config: BenchConfig, gate: float | None) -> Row:
    """A fresh agent, no optimisation, bridging from the library of labelled assets of the split's domains."""
    library = labelled_library(fits, split, config)
    agent = token_map_agent(config, library, replace(BRIDGE_ONLY, gate=gate))
    return _shared("labelled", split, gate, agent, config, library)


def run_shared_online(split: str, fits: list[Row], config: BenchConfig) -> Row:
    """The labelled library again, with online adaptation on (our default): the agent bridges where
    the library covers its window and optimises (adding what it learns) where it does not."""
    library = labelled_library(fits, split, config)
    agent = token_map_agent(config, library, ENTROPY_KL)
    return _shared("labelled + online", split, ENTROPY_KL.gate, agent, config, library)


def run_unsupervised_library(split: str, config: BenchConfig) -> Row:
    """A library built by our unsupervised default on other episodes of the split (visits shifted by a
    seed): the alignments it accepted, then a fresh agent that bridges from it and aligns nothing itself
    (the test still judges each bridge before it acts)."""
    library = fresh_library(config.level, "input_map")
    builder = make_agent("ours", replace(config, seed=config.seed + 1000), library)
    _walk(builder, split, replace(config, seed=config.seed + 1000), visits=2)
    agent = make_agent("ours", config, library, BRIDGE_FROM_ALIGNED)
    return _shared("unsupervised", split, None, agent, config, library)


def run_fleet(split: str, config: BenchConfig, agents: int = 3, agent_config: AgentConfig | None = None) -> Row:
    """N agents with our default (or agent_config) share one library on a live server (taking the
    stream's visits in turn) against the same agents each alone; then a late joiner starting from the
    fleet's library against a fresh agent and the frozen policy, on later rounds of the same domains."""
    from assetbridge.client import RemoteLibrary

    torch.set_num_threads(1)
    library_spec = spec(config.level, "input_map")
    named = domains(split, config)
    out: Row = {"kind": "fleet", "split": split, "agents": agents, "fleet": [], "alone": []}

    def walk(agent: Agent, name: str, round_: int, visits: int = 1) -> list[Row]:
        return run_domains(
            agent, {name: named[name]}, config.level, visits, config.episodes_per_visit, config.seed, first_round=round_
        )

    moments = source_statistics_with_inputs(config.level)
    prior = source_action_prior(config.level)
    with fleet_server(
        library_spec, moments, np.zeros((4, DIM), np.float32), moments[0], source_actions=prior
    ) as client:

        def member(library: AssetLibrary, k: int, from_library: bool = False) -> Agent:
            return make_agent("ours", replace(config, seed=config.seed + k), library, agent_config, from_library)

        # the fleet's members and the late joiner read the source's statistics and action prior from the
        # server's library, as robots with no source data do
        fleet = [member(RemoteLibrary(client, "fleet", bridge_timeout=10.0), k, True) for k in range(agents)]
        alone = [member(fresh_library(config.level, "input_map"), k) for k in range(agents)]
        turn = 0
        for round_ in range(config.visits):
            for name in named:
                out["fleet"] += walk(fleet[turn % agents], name, round_)
                out["alone"] += walk(alone[turn % agents], name, round_)
                turn += 1
        out["library_size"] = client.get_library("fleet").size
        late_rounds = max(1, config.visits // 3)
        late = member(RemoteLibrary(client, "fleet", bridge_timeout=10.0), agents, True)
        out["late"] = [r for name in named for r in walk(late, name, 100, late_rounds)]
    fresh = member(fresh_library(config.level, "input_map"), agents)
    out["fresh"] = [r for name in named for r in walk(fresh, name, 100, late_rounds)]
    source = SourceAgent(load_policy(config.level))
    out["late_source"] = [r for name in named for r in walk(source, name, 100, late_rounds)]
    return out


# ---- orchestration ---------------------------------------------------------------------


def _call(task: Task) -> Row:
    fn, args = task
    return globals()[fn](*args)


def _agent_configs(task: Task) -> list[AgentConfig]:
    """The agent settings a task's result depends on beyond its arguments (a changed default must not
    resume from the old default's results)."""
    fn, args = task
    if fn == "run_method":
        return [c for c in (METHOD_CONFIGS.get(str(args[0])),) if c is not None]
    if fn in ("run_unsupervised_library", "run_fleet"):
        return [ALIGNED, BRIDGE_FROM_ALIGNED]
    if fn == "run_cost":
        return [ALIGNED]
    return []


def _key(task: Task) -> str:
    fn, args = task
    parts = [fn] + [a if isinstance(a, str | int | float) or a is None else "" for a in args if not isinstance(a, list)]
    cfg = next(a for a in args if isinstance(a, BenchConfig))
    # the level's families too: a changed protocol must not resume from the old families' results
    key: list[Any] = [parts, asdict(cfg), split_domains(cfg.level)]
    configs = _agent_configs(task)
    if configs:
        key.append([asdict(c) for c in configs])
    return json.dumps(key, default=str)


def run_all(
    config: BenchConfig,
    workers: int,
    cache: Path | None,
    progress: Callable[[Task], object] | None = None,
    tally: dict[str, int] | None = None,
    skip: tuple[str, ...] = (),
) -> list[Row]:
    """tally, if given, receives how many tasks came from the cache and how many ran now; skip: methods not run."""
    runner = TaskRunner(_call, _key, workers, cache, progress, tally)
    fits = runner.run(fit_tasks(config))
    return fits + runner.run(method_tasks(config, fits, skip))


def fit_tasks(config: BenchConfig) -> list[Task]:
    return [
        ("fit_domain", (s, n, config, k)) for s in SPLITS for n in domains(s, config) for k in ("prompt", "token_map")
    ]


def method_tasks(config: BenchConfig, fits: list[Row], skip: tuple[str, ...] = ()) -> list[Task]:
    methods = [m for m in METHODS if (m != "idea-paper" or config.costly_visits > 0) and m not in skip]
    # the long serial tasks first, so that the pool does not end on one of them with a worker idle
    tasks: list[Task] = [("run_fleet", ("test", config))]
    tasks += [("run_unsupervised_library", (s, config)) for s in SPLITS]
    tasks += [("run_method", (m, s, config)) for m in methods for s in SPLITS]
    tasks += [("run_cost", ("test", config)), ("run_clean", (config,))]
    tasks += [("run_oracle", (s, fits, config, k)) for s in SPLITS for k in ("prompt", "token_map")]
    tasks += [("run_shared", (s, fits, config, g)) for s in SPLITS for g in GATES]
    tasks += [("run_shared_online", (s, fits, config)) for s in SPLITS]
    return tasks


RERUN_KINDS = ("cost", "fleet")  # task kinds --rerun names beside the methods


def seed_cache(config: BenchConfig, payload: dict[str, Any], cache: Path, rerun: tuple[str, ...] = ()) -> int:
    """Write the results of an earlier run (a committed report's JSON) into the cache for every task whose
    result cannot have changed: those that depend on no agent setting of ours (_agent_configs), and those
    whose agent settings the earlier run recorded (its "agent_configs") and are unchanged. A run then
    resumes them and runs the rest; the report says how many it resumed. rerun: methods (or task kinds:
    "cost", "fleet") run again all the same, e.g. `cost` to time the cost walk in a quiet sitting. Returns
    that count."""
    earlier, now = payload["config"], asdict(config)
    defaults = asdict(BenchConfig())
    # a setting the earlier run did not have yet must be at its default (what that run did implicitly)
    if any(earlier.get(k, defaults[k]) != v for k, v in now.items()) or set(earlier) - set(now):
        raise ValueError(
            f"the earlier run was made with other settings ({earlier}, now {now}); its results cannot be reused"
        )
    rows = {row_identity(r): r for r in payload["results"]}
    fits = [r for r in payload["results"] if r["kind"] == "fit"]
    tasks = [*fit_tasks(config), *method_tasks(config, fits)]
    recorded = payload.get("agent_configs")  # None: a run from before they were recorded

    def asked_again(task: Task) -> bool:
        fn, args = task
        return (fn == "run_method" and args[0] in rerun) or _call_identity(fn, args)[0] in rerun

    forget_cached(cache, {_key(t) for t in tasks if asked_again(t)})
    seeded = 0
    with cache.open("a") as f:
        for task in tasks:
            fn, args = task
            probe = _call_identity(fn, args)
            if asked_again(task):
                continue
            if _agent_configs(task) and (
                recorded is None or not same_settings(recorded.get(json.dumps(probe)), _configs_of(task))
            ):
                continue  # settings of ours it depends on, unrecorded or changed since: run it again
            if probe in rows:
                f.write(json.dumps({"key": _key(task), "result": rows[probe]}) + "\n")
                seeded += 1
    return seeded


def _configs_of(task: Task) -> list[dict[str, Any]]:
    return json.loads(json.dumps([asdict(c) for c in _agent_configs(task)], default=str))


def agent_configs(config: BenchConfig, fits: list[Row]) -> dict[str, list[dict[str, Any]]]:
    """Each task's agent settings, by the identity of its row: what a run's JSON records so that a later
    --resume-from resumes the tasks whose settings are unchanged and runs the others."""
    return {json.dumps(_call_identity(*t)): _configs_of(t) for t in [*fit_tasks(config), *method_tasks(config, fits)]}


def _call_identity(fn: str, args: tuple[Any, ...]) -> tuple[Any, ...]:
    """The identity of the row a task would return (see harness.row_identity)."""
    if fn == "fit_domain":
        return "fit", args[0], args[1], args[3]
    if fn == "run_method":
        return "main", args[0], args[1]
    if fn == "run_oracle":
        return "main", f"oracle-{args[3]}", args[0]
    if fn == "run_shared":
        return "shared", "labelled", args[0], args[3]
    if fn == "run_shared_online":
        return "shared", "labelled + online", args[0], ENTROPY_KL.gate
    if fn == "run_unsupervised_library":
        return "shared", "unsupervised", args[0], None
    if fn == "run_fleet":
        return "fleet", args[0]
    if fn == "run_cost":
        return "cost", args[0]
    return ("clean",)


def report_name(level: str) -> str:
    """reports/<name>.md: babyai for the main level, babyai-<level> for the others."""
    return "babyai" if level == LEVEL else f"babyai-{level.lower()}"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="the BabyAI-C benchmark (writes reports/babyai.md)")
    parser.add_argument("--quick", action="store_true", help="a tiny run (one domain per family, few episodes)")
    parser.add_argument("--level", default=LEVEL, choices=sorted(LEVEL_DOMAINS), help=f"the level (default {LEVEL})")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("reports"))
    parser.add_argument("--no-cache", action="store_true")
    parser.add_argument("--render-only", action="store_true", help="rewrite the report from OUT/babyai.json")
    parser.add_argument(
        "--resume-from",
        type=Path,
        default=None,
        help="an earlier run's JSON (e.g. the committed report's): its tasks that depend on none of our agent "
        "settings are resumed from it, the rest run",
    )
    parser.add_argument(
        "--rerun",
        nargs="+",
        default=[],
        metavar="METHOD",
        help="with --resume-from: methods (or task kinds: cost, fleet) run again all the same (cost: the cost "
        "walk timed again in a quiet sitting)",
    )
    args = parser.parse_args(argv)
    if args.render_only:
        name = report_name(args.level)
        payload = json.loads((args.out / f"{name}.json").read_text())
        write_report(payload, args.out / f"{name}.md")
        print(f"wrote {args.out / (name + '.md')}")
        return 0
    config = BenchConfig.for_level(args.level)
    if args.quick:
        config = replace(
            config,
            domains_per_family=1,
            visits=1,
            episodes_per_visit=3,
            fit_episodes=4,
            heldout_episodes=2,
            fit_epochs=2,
            paper_steps=2,  # a smoke test of every path: 50 steps would be most of its time (the report says 2)
        )
    args.out.mkdir(parents=True, exist_ok=True)
    cache = None if args.no_cache or args.quick else args.out / f".runs-{report_name(args.level)}.jsonl"
    if args.resume_from is not None:
        if cache is None:
            parser.error("--resume-from needs the cache (not with --quick or --no-cache)")
        unknown = [m for m in args.rerun if m not in (*METHODS, *RERUN_KINDS)]
        if unknown:
            parser.error(
                f"--rerun: unknown names {unknown}; known: the methods {list(METHODS)} and {list(RERUN_KINDS)}"
            )
        seeded = seed_cache(config, json.loads(args.resume_from.read_text()), cache, tuple(args.rerun))
        print(f"resuming {seeded} tasks from {args.resume_from}", flush=True)
    start = time.perf_counter()
    tally: dict[str, int] = {}
    results = run_all(
        config,
        args.workers,
        cache,
        progress=lambda t: print(f"done {t[0]} {[a for a in t[1] if isinstance(a, str)]}", flush=True),
        tally=tally,
        skip=QUICK_SKIPS if args.quick else (),
    )

    payload = {
        "config": asdict(config),
        "results": results,
        "seconds": time.perf_counter() - start,
        "tasks": tally,
        "argv": sys.argv[1:],
        "agent_configs": agent_configs(config, [r for r in results if r["kind"] == "fit"]),
    }
    name = report_name(args.level) + ("-quick" if args.quick else "")
    (args.out / f"{name}.json").write_text(json.dumps(payload))
    write_report(payload, args.out / f"{name}.md")
    print(f"wrote {args.out / (name + '.md')} in {payload['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Run DigitNav-C v2 and write reports/digitnav.md with its plots.

    python -m assetbridge.digitnav.bench [--workers 2] [--quick] [--seed 0]

Protocols (docs/method.md and the report say why each exists):
- main: every method walks each split's stream with a fresh agent; the costly
  paper-family methods walk the first `costly_visits` rounds only (paired on those);
- oracle: a prompt per domain fitted on labelled episodes of other houses;
- sharing, training-free: a fresh agent with no optimisation bridges from a library of
  those labelled assets (+ the neutral source asset); leave-one-domain-out; and from a
  library that unsupervised agents built on other houses;
- the gate threshold of our options is chosen on the val splits only.
Every comparison is paired (same episodes); intervals are 95% bootstrap over visits.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .assets import (
    aligned_library,
    fresh_library,
    identity_map,
    labelled_steps,
    neutral_asset,
    source_statistics,
    source_statistics_with_inputs,
)
from .harness import (
    add_labelled,
    fit_row,
    fleet_server,
    main_row,
    oracle_assets,
    row_identity,
    same_settings,
    shared_row,
)
from .images import split_pools
from .methods import (
    BRIDGE_FROM_ALIGNED,
    BRIDGE_ONLY,
    ENTROPY_KL,
    FIT_LR,
    GATES,
    MAIN_METHODS,
    OURS,
    SPEC,
    SPECS,
    WINDOW,
    FixedPromptAgent,
    Method,
    method,
)
from .navigate import run_episode
from .pools import Task, TaskRunner, forget_cached
from .report import write_report
from .stats import Row, best_gate, summarise_rows
from .train import load_policy
from .world import SPLITS, StreamConfig, Visit, make_stream

if TYPE_CHECKING:
    from assetbridge.client import Agent, AgentConfig, AssetLibrary, IdeaAgent, LocalLibrary, Policy


LABELLED_HOUSES, HELDOUT_HOUSES = 6, 2  # per domain: labelled episodes on 6 houses, 2 held-out houses


@dataclass(frozen=True)
class BenchConfig:
    seed: int = 0
    stream: StreamConfig = StreamConfig()
    costly_visits: int = 1  # rounds walked by the paper-family methods (50 AdamW steps per uncovered step)
    fit_epochs: int = 30
    labelled_episodes: int = 10  # per labelled house (60 per domain)


def visit_key(visit: Visit) -> str:
    d = visit.domain
    return f"{d.family}-{d.severity}-{d.seed}"


# ---- one run: an agent walking a stream ------------------------------------------------


def walk(
    agent: Agent,
    visits: list[Visit],
    reference: Policy | None = None,
    on_visit: Callable[[Visit], object] | None = None,
) -> list[Row]:
    return walk_in_turn({"agent": agent}, visits, reference, on_visit)["agent"]


def walk_in_turn(
    agents: dict[str, Agent],
    visits: list[Visit],
    reference: Policy | None = None,
    on_visit: Callable[[Visit], object] | None = None,
) -> dict[str, list[Row]]:
    """Each agent's rows of walk on the same visits, walked in turn episode by episode, so that their
    timings are made side by side under one load (the cost goal's measurement)."""
    rows: dict[str, list[Row]] = {k: [] for k in agents}
    for visit in visits:
        if on_visit is not None:
            on_visit(visit)
        for i, episode in enumerate(visit.episodes):
            for name, agent in agents.items():
                rows[name].append(_episode_row(visit, i, run_episode(agent, episode, reference=reference)))
    return rows


def _episode_row(visit: Visit, i: int, r: Any) -> Row:
    return {
        "visit": visit.index,
        "episode": i,
        "domain": visit_key(visit),
        "family": visit.domain.name,
        "control": visit.control,
        "success": r.success,
        "spl": r.spl,
        "ne": r.ne,
        "tl": r.tl,
        "oracle": r.oracle,
        "ms": r.ms,
        "steps": r.steps,
        "covered": r.covered,
        "optimised": r.optimised,
        "library": r.library,
        "audit": r.audit,
    }


def stream(split: str, config: BenchConfig, house_offset: int = 0, costly: bool = False) -> list[Visit]:
    c = config.stream
    if costly:
        c = replace(c, visits=min(c.visits, config.costly_visits))
    return make_stream(split, split_pools(0), config.seed, c, house_offset=house_offset)


def run_method(name: str, split: str, config: BenchConfig, agent_config: AgentConfig | None = None) -> Row:
    """A method's walk of the split's stream; agent_config: other settings for an IDEA variant (probes)."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    m = method(name) if agent_config is None else replace(method(name), config=agent_config)
    agent, library = method_agent(m, config)
    start = time.perf_counter()
    rows = walk(agent, stream(split, config, costly=m.cost == "costly"), reference=load_policy())
    out = main_row(name, split, rows, seconds=time.perf_counter() - start)
    if library is not None:
        out["library_size"] = library.library.size
    return out


def method_agent(m: Method, config: BenchConfig) -> tuple[Agent, LocalLibrary | None]:
    """A fresh agent of the method as run_method walks it, and the library it starts from (None: none)."""
    if m.asset == "input_map":  # the alignment rows compare the input rows' moments too
        source = source_statistics_with_inputs()
    else:
        source = source_statistics(WINDOW if m.config is not None and m.config.window > 1 else None)
    neutral_start = m.config is not None and m.config.init == "neutral"  # the entropy+KL default: token maps
    library: LocalLibrary | None = fresh_library() if neutral_start else None
    if library is None and m.config is not None:
        from assetbridge.client import LocalLibrary

        library = LocalLibrary(SPECS[m.asset])
    neutral = neutral_asset().prompt if neutral_start else None
    return m.make(source, library=library, seed=config.seed, neutral=neutral), library


COST_KEPT = ("visit", "episode", "domain", "control", "success", "steps", "ms")  # what the cost line reads


def run_cost(split: str, config: BenchConfig) -> Row:
    """The cost goal's measurement: the frozen policy and our default walk the split's stream in turn,
    episode by episode (walk_in_turn), so both are timed under one load; each walk's outcomes are its
    main row's (the same episodes, the same agent)."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(config.seed)
    agents = {name: method_agent(method(name), config)[0] for name in ("source", "ours")}
    start = time.perf_counter()
    walked = walk_in_turn(agents, stream(split, config), reference=load_policy())
    slim = {k: [{f: r[f] for f in COST_KEPT} for r in rows] for k, rows in walked.items()}
    return {"kind": "cost", "split": split, **slim, "seconds": time.perf_counter() - start}


# ---- labelled assets, the oracle, the sharing protocols ----------------------------------------


def fit_domain(
    split: str, domain_index: int, config: BenchConfig, asset: str = "token_map", policy: Policy | None = None
) -> Row:
    """The labelled asset of one domain: fitted on 60 labelled episodes of 6 houses no evaluation shows,
    judged on 2 further houses. policy: the one to fit (default the shipped network for the asset kind;
    benchmarks/labelled_fit.py passes it wrapped)."""
    import torch

    from assetbridge.client.fitted import fit_labelled_asset
    from assetbridge.digitnav.world import episodes_in, make_house, split_domains

    torch.set_num_threads(1)
    domain, control = split_domains(split, config.stream, config.seed)[domain_index]
    rng = np.random.default_rng([config.seed, domain_index, 7])
    from .world import SPLIT_POOLS

    pool = split_pools(0)[SPLIT_POOLS[split]]
    houses = [make_house(pool, domain, rng, f"fit-{i}") for i in range(LABELLED_HOUSES + HELDOUT_HOUSES)]
    train = [e for h in houses[:LABELLED_HOUSES] for e in episodes_in(h, config.labelled_episodes, rng)]
    held = [e for h in houses[LABELLED_HOUSES:] for e in episodes_in(h, config.labelled_episodes, rng)]
    start = time.perf_counter()
    fitted = fit_labelled_asset(
        load_policy(asset=asset) if policy is None else policy,
        labelled_steps(train),
        labelled_steps(held),
        SPEC.prompt_len,
        WINDOW,
        epochs=config.fit_epochs,
        lr=FIT_LR[asset],
    )
    key = f"{domain.family}-{domain.severity}-{domain.seed}"
    return fit_row(split, key, asset, fitted, time.perf_counter() - start, control=control)


def run_clean(config: BenchConfig, houses: int = 8) -> Row:
    """The frozen policy on clean houses of the unseen pool: the top of every gate's gap."""
    from .images import Domain
    from .world import episodes_in, make_house

    rng = np.random.default_rng([config.seed, 11])
    visits = []
    for i in range(houses):
        house = make_house(split_pools(0)["unseen"], Domain(), rng, f"clean-{i}")
        visits.append(Visit(i, Domain(), house, tuple(episodes_in(house, config.stream.episodes_per_visit, rng))))
    return {"kind": "clean", "rows": walk(method("source").make(None), visits)}


def run_oracle(split: str, fits: list[Row], config: BenchConfig, asset: str = "token_map") -> Row:
    agent = FixedPromptAgent(oracle_assets(fits, split, asset), asset)
    rows = walk(agent, stream(split, config), on_visit=lambda v: agent.enter(visit_key(v)))
    return main_row("oracle" if asset == "token_map" else "oracle-prompt", split, rows)


def labelled_library(
    fits: list[Row], split: str, leave_out: str | None = None, only_shareable: bool = True
) -> LocalLibrary:
    return add_labelled(
        fresh_library(),
        fits,
        split,
        family=lambda domain: domain.rsplit("-", 1)[0],
        leave_out=leave_out,
        keep=lambda f: not f["control"] and (f["shareable"] or not only_shareable),
    )


def run_shared(split: str, fits: list[Row], config: BenchConfig, gate: float | None, protocol: str) -> Row:
    """A fresh agent, no optimisation, bridging from the labelled library (full, or leaving each family out)."""
    import torch

    torch.set_num_threads(1)
    agent_config = replace(BRIDGE_ONLY, gate=gate, seed=config.seed)
    visits = stream(split, config)
    rows: list[Row] = []
    if protocol == "labelled":
        rows = walk(bridge_agent(labelled_library(fits, split), agent_config), visits)
    elif protocol == "leave-one-out":
        for family in sorted({v.domain.name for v in visits if not v.control}):
            agent = bridge_agent(labelled_library(fits, split, family), agent_config)
            rows += walk(agent, [v for v in visits if v.domain.name == family])
    return shared_row(protocol, split, gate, rows)


def bridge_agent(library: AssetLibrary, agent_config: AgentConfig) -> IdeaAgent:
    from assetbridge.client import IdeaAgent

    return IdeaAgent(
        load_policy(asset="token_map"),
        library,
        source_statistics(WINDOW),
        agent_config,
        name="shared",
        neutral_prompt=neutral_asset().prompt,
    )


def run_unsupervised_library(split: str, config: BenchConfig) -> Row:
    """Our default builds a library of the alignments it used on other houses of the split's domains; a
    fresh agent then bridges from it and aligns nothing itself (the test still judges each bridge), on
    the evaluation stream."""
    import torch

    from assetbridge.client import IdeaAgent

    torch.set_num_threads(1)
    library = aligned_library()
    builder = method("ours").make(source_statistics_with_inputs(), library, config.seed)
    built = walk(builder, stream(split, config, house_offset=3))
    bridging = replace(BRIDGE_FROM_ALIGNED, seed=config.seed)
    agent = IdeaAgent(load_policy(asset="input_map"), library, source_statistics_with_inputs(), bridging, name="shared")
    rows = walk(agent, stream(split, config))
    return shared_row(
        "unsupervised library",
        split,
        None,
        rows,
        builder_optimised=sum(r["optimised"] for r in built),
        library_size=library.library.size,
    )


def run_fleet(split: str, config: BenchConfig, agents: int = 3, agent_config: AgentConfig | None = None) -> Row:
    """N agents with our default (or agent_config) share one library of alignments on a live server (each
    walks every N-th visit, in stream order) against the same agents each alone; then a late joiner
    starting from the fleet's library against a fresh agent, on visits of other houses."""
    import torch

    from assetbridge.client import RemoteLibrary

    torch.set_num_threads(1)
    visits = [v for v in stream(split, config) if not v.control]
    late_visits = [v for v in stream(split, config, house_offset=4) if not v.control][: max(1, len(visits) // 4)]
    moments = source_statistics_with_inputs()

    ours = method("ours") if agent_config is None else replace(method("ours"), config=agent_config)

    def agent(library: AssetLibrary, k: int) -> Agent:
        return ours.make(moments, library, config.seed + k)

    out: Row = {"kind": "fleet", "split": split, "agents": agents}
    with fleet_server(SPECS["input_map"], moments, identity_map(), moments[0]) as client:
        fleet = [agent(RemoteLibrary(client, "fleet", bridge_timeout=10.0), k) for k in range(agents)]
        alone = [agent(aligned_library(), k) for k in range(agents)]
        out["fleet"], out["alone"] = [], []
        for i, visit in enumerate(visits):  # interleaved: the fleet's agents walk in turn
            out["fleet"] += walk(fleet[i % agents], [visit])
            out["alone"] += walk(alone[i % agents], [visit])
        out["library_size"] = client.get_library("fleet").size
        out["late"] = walk(agent(RemoteLibrary(client, "fleet", bridge_timeout=10.0), agents), late_visits)
    out["fresh"] = walk(agent(aligned_library(), agents), late_visits)
    out["late_source"] = walk(method("source").make(None), late_visits)
    return out


def gradient_check(config: BenchConfig, split: str = "val_unseen", domains: int = 4, windows: int = 6) -> list[Row]:
    """Cosine between each objective's gradient at the neutral prompt and the supervised cross-entropy's,
    over windows of expert steps on gated val domains (the check the issue asks before any full run)."""
    import torch

    from assetbridge.client.adapt import decision_objective, step_loss, windowed_discrepancy

    policy = load_policy(asset="token_map")
    source = torch.as_tensor(source_statistics(WINDOW), dtype=torch.float64)
    alpha = torch.full((policy.num_layers,), 1.0 / policy.num_layers, dtype=torch.float64)
    out: list[Row] = []
    for visit in stream(split, config)[:domains]:
        steps = labelled_steps(visit.episodes)
        for w in range(windows):
            chunk = steps[w * WINDOW : (w + 1) * WINDOW]
            if len(chunk) < WINDOW:
                break
            grads: dict[str, torch.Tensor] = {}
            for name in ("cross-entropy", "discrepancy", "entropy-kl"):
                prompt = torch.as_tensor(neutral_asset().prompt, dtype=torch.float64).clone().requires_grad_(True)
                if name == "cross-entropy":
                    loss = torch.stack([step_loss(policy, o, a, prompt) for o, a in chunk]).mean()
                    (g,) = torch.autograd.grad(loss, prompt)
                    grads[name] = g.flatten()
                    continue
                outs = [policy(o, prompt) for o, _ in chunk]
                if name == "discrepancy":
                    loss = windowed_discrepancy([x.layers for x in outs], source, alpha)
                else:
                    with torch.no_grad():
                        ref = [torch.log_softmax(policy(o, None).logits.double(), -1) for o, _ in chunk]
                    loss = decision_objective([x.logits for x in outs], ref, ENTROPY_KL.kl_weight)
                (g,) = torch.autograd.grad(loss, prompt)
                grads[name] = g.flatten()
            for name in ("discrepancy", "entropy-kl"):
                cos = torch.nn.functional.cosine_similarity(grads[name], grads["cross-entropy"], dim=0)
                out.append({"domain": visit_key(visit), "objective": name, "cosine": float(cos)})
    return out


# ---- the whole run ---------------------------------------------------------------------------


def _call(task: Task) -> Row:
    fn, args = task
    return globals()[fn](*args)


def _agent_configs(task: Task) -> list[AgentConfig]:
    """The agent settings a task's result depends on beyond its arguments (a changed setting must not
    resume from the old setting's results)."""
    fn, args = task
    if fn == "run_method":
        config = method(str(args[0])).config
        return [config] if config is not None else []
    if fn == "run_shared":
        return [BRIDGE_ONLY]
    if fn in ("run_unsupervised_library", "run_fleet"):
        return [OURS, BRIDGE_FROM_ALIGNED]
    if fn == "run_cost":
        return [OURS]
    return []


def task_key(task: Task, config: BenchConfig) -> str:
    """Everything a task's result depends on: its arguments, the run's configuration, the protocol's
    families (changing them invalidates the cache) and the agent settings it runs with."""
    from .world import CONTROL_DOMAINS, SPLIT_DOMAINS

    fn, args = task
    named = [a if isinstance(a, str | int | float | type(None)) else type(a).__name__ for a in args]
    tag = [asdict(config), SPLIT_DOMAINS, CONTROL_DOMAINS]
    return json.dumps([tag, fn, named, [asdict(c) for c in _agent_configs(task)]], sort_keys=True, default=str)


def fit_tasks(config: BenchConfig) -> list[Task]:
    from .world import split_domains

    return [
        ("fit_domain", (s, i, config, kind))
        for kind in ("token_map", "prompt")
        for s in SPLITS
        for i in range(len(split_domains(s, config.stream, config.seed)))
    ]


def main_tasks(config: BenchConfig) -> list[Task]:
    costly = [n for n in MAIN_METHODS if method(n).cost == "costly"]
    cheap = [n for n in MAIN_METHODS if n not in costly]
    return [("run_method", (n, s, config)) for n in costly + cheap for s in SPLITS]


def shared_tasks(config: BenchConfig, fits: list[Row]) -> list[Task]:
    shared: list[Task] = [("run_clean", (config,))]
    shared += [("run_oracle", (s, fits, config, kind)) for s in SPLITS for kind in ("token_map", "prompt")]
    shared += [
        ("run_shared", (s, fits, config, g, p)) for s in SPLITS for g in GATES for p in ("labelled", "leave-one-out")
    ]
    shared += [("run_unsupervised_library", (s, config)) for s in SPLITS]
    shared += [("run_fleet", ("test_unseen", config)), ("run_cost", ("test_unseen", config))]
    return shared


def _task_identity(task: Task) -> tuple[Any, ...]:
    """The identity (see harness.row_identity) of the row a task returns."""
    from .world import split_domains

    fn, args = task
    if fn == "fit_domain":
        split, index, config, asset = args
        domain, _control = split_domains(split, config.stream, config.seed)[index]
        return "fit", split, f"{domain.family}-{domain.severity}-{domain.seed}", asset
    if fn == "run_method":
        return "main", args[0], args[1]
    if fn == "run_oracle":
        return "main", "oracle" if args[3] == "token_map" else "oracle-prompt", args[0]
    if fn == "run_shared":
        return "shared", args[4], args[0], args[3]
    if fn == "run_unsupervised_library":
        return "shared", "unsupervised library", args[0], None
    if fn == "run_fleet":
        return "fleet", args[0]
    if fn == "run_cost":
        return "cost", args[0]
    return ("clean",)


def seed_cache(config: BenchConfig, payload: dict[str, Any], cache: Path, rerun: tuple[str, ...] = ()) -> int:
    """Write an earlier run's results (a committed report's JSON) into the cache, so a run resumes them
    and runs only the tasks that run lacks (a method added since, say); the report counts what it resumed.
    The earlier run must have the same configuration. rerun: methods whose rows are run again (the frozen
    policy's, say, so that the cost ratios compare episodes timed on one machine). Returns how many tasks
    were seeded."""
    if payload["config"] != json.loads(json.dumps(asdict(config))):
        raise ValueError(
            f"the earlier run was made with other settings ({payload['config']}, now {asdict(config)}); "
            "its results cannot be reused"
        )
    rows = {row_identity(r): r for r in payload["results"]}
    fits = [r for r in payload["results"] if r["kind"] == "fit"]
    recorded = payload.get("agent_configs")  # None: a run from before they were recorded, taken as it is
    tasks = [*fit_tasks(config), *main_tasks(config), *shared_tasks(config, fits)]

    def asked_again(task: Task) -> bool:  # a method's rows, or a task kind ("cost": the cost walk)
        return (task[0] == "run_method" and task[1][0] in rerun) or _task_identity(task)[0] in rerun

    forget_cached(cache, {task_key(t, config) for t in tasks if asked_again(t)})
    seeded = 0
    with cache.open("a") as f:
        for task in tasks:
            row = rows.get(_task_identity(task))
            if recorded is not None and not same_settings(
                recorded.get(json.dumps(_task_identity(task))), _configs_of(task)
            ):
                continue  # an agent setting changed since: run it again
            if asked_again(task):
                continue
            if row is not None:
                f.write(json.dumps({"key": task_key(task, config), "result": row}) + "\n")
                seeded += 1
    return seeded


def _configs_of(task: Task) -> list[dict[str, Any]]:
    return json.loads(json.dumps([asdict(c) for c in _agent_configs(task)]))


def agent_configs(config: BenchConfig, fits: list[Row]) -> dict[str, list[dict[str, Any]]]:
    """Each task's agent settings, by the identity of its row: what a run's JSON records so that a later
    --resume-from resumes only the tasks whose settings are unchanged."""
    tasks = [*fit_tasks(config), *main_tasks(config), *shared_tasks(config, fits)]
    return {json.dumps(_task_identity(t)): _configs_of(t) for t in tasks}


def run_all(
    config: BenchConfig,
    workers: int,
    progress: Callable[[Task], object] | None = None,
    cache: Path | None = None,
    tally: dict[str, int] | None = None,
) -> list[Row]:
    """tally, if given, receives how many tasks came from the cache and how many ran now."""
    execute = TaskRunner(_call, lambda task: task_key(task, config), workers, cache, progress, tally).run
    fits = execute(fit_tasks(config))
    out = list(fits) + execute(main_tasks(config))
    out += execute(shared_tasks(config, fits))
    out.append({"kind": "gradient", "rows": gradient_check(config)})
    return out


def choose_gate(results: list[Row]) -> float | None:
    """The gate with the best mean SR over the val splits' full and leave-one-out libraries."""
    return best_gate(
        results,
        GATES,
        lambda r: r["split"] != "test_unseen" and r["protocol"] in ("labelled", "leave-one-out"),
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--seed", type=int, default=0, help="the streams' seed (domains, houses, episodes)")
    parser.add_argument("--quick", action="store_true", help="a tiny stream: a smoke run in about a minute")
    parser.add_argument("--out", type=Path, default=Path("reports"))
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--fresh", action="store_true", help="ignore finished runs kept in OUT/.runs-v2.jsonl")
    parser.add_argument("--render-only", action="store_true", help="rewrite the report from OUT/digitnav.json")
    parser.add_argument(
        "--from-cache",
        type=float,
        default=0.0,
        metavar="SECONDS",
        help="write the report from the runs finished so far (give the wall time they took)",
    )
    parser.add_argument(
        "--resume-from",
        type=Path,
        metavar="JSON",
        help="an earlier run's OUT/digitnav.json (same settings): its tasks are resumed from it, the rest run",
    )
    parser.add_argument(
        "--rerun",
        nargs="+",
        default=[],
        metavar="METHOD",
        help="with --resume-from: methods run again all the same, or cost (the cost walk, timed again on this machine)",
    )
    args = parser.parse_args(argv)

    raw = args.out / "digitnav.json"
    if args.render_only:
        data = json.loads(raw.read_text())
        print(f"wrote {write_report(args.out, data)}")
        return 0
    if args.from_cache:  # a report from the runs finished so far (an interrupted run)
        entries = [json.loads(line) for line in (args.out / ".runs-v2.jsonl").read_text().splitlines()]
        results = [e["result"] for e in entries if isinstance(e, dict) and "result" in e]  # TaskRunner's lines
        results.append({"kind": "gradient", "rows": gradient_check(BenchConfig(seed=args.seed))})
        data = {
            "config": asdict(BenchConfig(seed=args.seed)),
            "results": results,
            "gate": choose_gate(results),
            "seconds": args.from_cache,
            "argv": ["(interrupted; rendered with --from-cache)"],
            "agent_configs": agent_configs(BenchConfig(seed=args.seed), [r for r in results if r["kind"] == "fit"]),
        }
        raw.write_text(json.dumps(data))
        print(f"wrote {write_report(args.out, data)}")
        return 0
    config = BenchConfig(seed=args.seed)
    if args.quick:
        config = BenchConfig(
            seed=args.seed,
            stream=StreamConfig(domains_per_family=1, visits=1, episodes_per_visit=2, control=False),
            costly_visits=1,
            fit_epochs=2,
            labelled_episodes=2,
        )
    from tqdm import tqdm

    bar = tqdm(desc="DigitNav-C v2", unit="task", disable=args.quiet)
    started = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    cache = None if args.fresh else args.out / (".runs-v2-quick.jsonl" if args.quick else ".runs-v2.jsonl")

    def tick(task: Task) -> None:
        bar.set_postfix_str(f"{task[0]} {task[1][:2]}")
        bar.update(1)

    if args.resume_from is not None:
        if cache is None or args.quick:
            parser.error("--resume-from needs the cache (not with --quick or --fresh)")
        unknown = [m for m in args.rerun if m not in (*MAIN_METHODS, "cost")]
        if unknown:
            parser.error(f"--rerun: unknown methods {unknown}; known: {list(MAIN_METHODS)} and cost (the cost walk)")
        seeded = seed_cache(config, json.loads(args.resume_from.read_text()), cache, tuple(args.rerun))
        print(f"resuming {seeded} tasks from {args.resume_from}", flush=True)
    tally: dict[str, int] = {}
    results = run_all(config, args.workers, tick, cache, tally)
    bar.close()
    command = argv if argv is not None else sys.argv[1:]
    data = {
        "config": asdict(config),
        "results": results,
        "gate": choose_gate(results),
        "seconds": time.perf_counter() - started,
        "argv": command,
        "tasks": tally,
        "agent_configs": agent_configs(config, [r for r in results if r["kind"] == "fit"]),
    }
    raw.write_text(json.dumps(data))
    print(f"wrote {write_report(args.out, data)} and its plots")
    return 0


__all__ = ["BenchConfig", "fresh_library", "main", "neutral_asset", "source_statistics", "summarise_rows"]

if __name__ == "__main__":
    raise SystemExit(main())

"""The demo: a small fleet of DigitNav-C v2 agents sharing one asset library over HTTP.

    assetbridge demo [--agents 3] [--episodes 30] [--method entropy-kl] ...

It starts an assetbridge server on the embedded SQLite default. First the fleet
has no labels at all: the agents walk new houses with our unsupervised default
(the closed-form alignment of the view tokens under a label-free test, sharing
the alignments that passed through a library of their own), beside the frozen
policy on the same episodes. Then it creates a library with the policy's
windowed source statistics and the neutral source asset, and robot-1, which has a few demonstrated episodes in each of the
fleet's domains, fits a token-map asset per domain from them, checks each on held-out
demonstrations, and shares those that beat the unprompted policy. The agents
(threads, each with its own copy of the frozen policy and an offline-tolerant
client) then walk NEW houses of those domains with the entropy+KL options (windowed,
gated bridges; they optimise only where the library does not cover them). One
agent joins late; a fresh agent with an empty library walks the late joiner's
episodes for comparison. It ends with a summary (SR next to the frozen policy's
on the same episodes, with the paired difference) for both phases, what robot-1's
demonstrations add over the unlabelled fleet on the same episodes, a report, and
the server's URL and admin key.
"""

from __future__ import annotations

import argparse
import secrets
import sys
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from assetbridge.client import AssetLibrary, IdeaAgent, SourceAgent, TentAgent
from assetbridge.core import split_stats

from .images import Domain
from .methods import SPEC_INPUT, WINDOW, method
from .methods import SPEC_MAP as SPEC
from .navigate import EpisodeResult, run_episode
from .stats import paired_difference
from .train import load_policy
from .world import Episode, StreamConfig

if TYPE_CHECKING:
    from assetbridge.client import AssetBridgeClient, CachedRemoteLibrary
    from assetbridge.server.embedded import LoggedProcess

LIBRARY = "digitnav-fleet"
# methods the labelled phase can run: those that act on the library's token maps (or on none)
LABELLED_PHASE_METHODS = ("entropy-kl", "idea", "idea-paper", "nearest", "dpcore", "source", "tent")
UNLABELLED = "digitnav-fleet-unlabelled"  # the alignments the fleet shares before anyone has labels


@dataclass
class AgentRun:
    name: str
    episodes: list[EpisodeResult] = field(default_factory=list)
    keys: list[tuple[int, int]] = field(default_factory=list)  # (visit, episode index) for pairing
    source_successes: list[bool] = field(default_factory=list)
    added: int = 0
    merged: int = 0


def parse(argv: Sequence[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="assetbridge demo", description=(__doc__ or "").splitlines()[0])
    p.add_argument("--agents", type=int, default=3, help="agents from the start (default 3); one more joins late")
    p.add_argument(
        "--episodes", type=int, default=60, help="episodes per agent (default 60); the late agent walks half"
    )
    p.add_argument(
        "--gate",
        type=float,
        default=0.5,
        help="abstention gate of the agents' bridges (default 0.5, the value chosen on the val splits in "
        "reports/digitnav.md); 0 turns it off",
    )
    p.add_argument(
        "--method",
        default="entropy-kl",
        choices=LABELLED_PHASE_METHODS,
        help="what the agents run once robot-1 has shared labelled token maps: entropy-kl (default: windowed "
        "statistics, gated bridges, neutral start, entropy+KL where the library does not cover them), idea (the "
        "paper's defaults), idea-paper, nearest, dpcore, source, tent. The phase with no labels always runs our "
        "unsupervised default (the alignment)",
    )
    p.add_argument("--split", default="test_unseen", choices=["val_seen", "val_unseen", "test_unseen"])
    p.add_argument("--environments", type=int, default=2, help="distinct corrupted domains the fleet shares")
    p.add_argument(
        "--demonstrations",
        type=int,
        default=60,
        help="demonstrated episodes robot-1 has per domain (default 60, the benchmark's labelled fits; 0: share nothing)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--port", type=int, default=0, help="server port (default: a free one)")
    p.add_argument(
        "--data-dir", type=Path, default=None, help="where the SQLite database and spools go (default: a temp dir)"
    )
    p.add_argument("--report-dir", type=Path, default=Path("reports"), help="where demo.md and its plots go")
    p.add_argument("--no-wait", action="store_true", help="stop the server at the end instead of waiting for Ctrl-C")
    return p.parse_args(argv)


def main(argv: Sequence[str] | None = None) -> int:
    args = parse(argv)
    import torch
    from tqdm import tqdm

    from assetbridge.client import AssetBridgeClient
    from assetbridge.server.embedded import free_port

    from .assets import neutral_asset, source_statistics

    torch.set_num_threads(1)
    data_dir = args.data_dir or Path(tempfile.mkdtemp(prefix="assetbridge-demo-"))
    data_dir.mkdir(parents=True, exist_ok=True)
    port = args.port or free_port()
    admin_key = "ab_demo_" + secrets.token_urlsafe(16)
    url = f"http://127.0.0.1:{port}"
    print(f"starting the server at {url} (SQLite in {data_dir / 'assetbridge.db'})", flush=True)
    server = _start_server(data_dir / "assetbridge.db", port, admin_key)
    try:
        admin = AssetBridgeClient(url, api_key=admin_key)
        admin.create_library(
            LIBRARY, SPEC.feature_space, SPEC.dim, SPEC.prompt_len, k_max=SPEC.k_max, lam=SPEC.lam, tau=SPEC.tau
        )
        admin.put_source_stats(LIBRARY, source_statistics(WINDOW))
        neutral = neutral_asset()
        admin.submit_asset(
            LIBRARY, neutral.prompt, *split_stats(neutral.stats), neutral.uncertainty, agent_id="neutral"
        )
        from .assets import source_statistics_with_inputs

        admin.create_library(
            UNLABELLED, SPEC_INPUT.feature_space, SPEC_INPUT.dim, SPEC_INPUT.prompt_len, k_max=SPEC_INPUT.k_max
        )
        moments = source_statistics_with_inputs()
        admin.put_source_stats(UNLABELLED, moments)
        admin.submit_asset(
            UNLABELLED, np.zeros((4, SPEC.dim), np.float32), *split_stats(moments[0]), 0.0, agent_id="neutral"
        )
        keys = [admin.create_key("agent", [LIBRARY, UNLABELLED]) for _ in range(args.agents + 1)]  # one per robot
        domains = _domains(args)
        unlabelled = _run_fleet(
            args, url, [k.key for k in keys], data_dir, tqdm, domains, UNLABELLED, _aligning_agent, "no labels"
        )
        shared = _share_demonstrations(args, url, keys[0].key, domains)
        runs = _run_fleet(args, url, [k.key for k in keys], data_dir, tqdm, domains)
        info = admin.get_library(LIBRARY).model_dump()
        _tally_actions(admin, runs, [k.id for k in keys])
        report = _write_report(args, runs, info, shared, unlabelled)
        _print_unlabelled(unlabelled)
        _print_summary(runs, info, report, shared)
        print(_added_line(runs, unlabelled))
        admin.close()
        print(f"\nserver: {url}   console: {url}/console/   docs: {url}/docs   admin key: {admin_key}")
        print(f"library: curl -H 'Authorization: Bearer {admin_key}' {url}/v1/libraries/{LIBRARY}")
        if not args.no_wait and sys.stdin.isatty():
            print("the server keeps running for you to look around; press Ctrl-C to stop it")
            try:
                server.wait()
            except KeyboardInterrupt:
                pass
    finally:
        server.terminate()
        server.wait(timeout=20)
    return 0


def _domains(args: argparse.Namespace) -> list[Domain]:
    from .world import split_domains

    config = StreamConfig(domains_per_family=max(1, args.environments), control=False)
    return [d for d, _ in split_domains(args.split, config, args.seed)][: args.environments]


def _share_demonstrations(
    args: argparse.Namespace, url: str, key: str, domains: Sequence[Domain]
) -> list[dict[str, Any]]:
    """Robot-1 fits a prompt per domain from its demonstrations and shares those that prove themselves."""
    from assetbridge.client import AssetBridgeClient, RemoteLibrary
    from assetbridge.client.fitted import fit_labelled_asset, share

    from .assets import labelled_steps
    from .images import split_pools
    from .train import load_policy
    from .world import SPLIT_POOLS, episodes_in, make_house

    if args.demonstrations <= 0:
        return []
    policy = load_policy(asset="token_map")
    pool = split_pools(0)[SPLIT_POOLS[args.split]]
    out: list[dict[str, Any]] = []
    with AssetBridgeClient(url, api_key=key) as client:
        library = RemoteLibrary(client, LIBRARY, bridge_timeout=5.0)
        for k, domain in enumerate(domains):
            rng = np.random.default_rng([args.seed, k, 5])
            houses = [make_house(pool, domain, rng, f"demo-{k}-{i}") for i in range(4)]
            per_house = max(1, args.demonstrations // 3)
            train = [e for h in houses[:3] for e in episodes_in(h, per_house, rng)]
            held = episodes_in(houses[3], max(4, per_house), rng)
            print(
                f"robot-1 fits a token-map asset from {len(train)} demonstrated episodes of {domain.name} (seed {domain.seed}) ...",
                flush=True,
            )
            asset = fit_labelled_asset(
                policy, labelled_steps(train), labelled_steps(held), SPEC.prompt_len, WINDOW, epochs=20, lr=1e-2
            )
            action = share(library, asset, agent_id="robot-1")
            out.append(
                {
                    # two domains of one family differ by their seed (their fixed parts), so it is named too
                    "domain": f"{domain.name} (seed {domain.seed})",
                    "episodes": len(train),
                    "heldout": asset.heldout.accuracy,
                    "plain": asset.heldout.plain_accuracy,
                    "shared": action is not None,
                }
            )
    return out


def _start_server(db: Path, port: int, admin_key: str) -> LoggedProcess:
    from assetbridge.server.embedded import spawn_server

    return spawn_server(f"sqlite:///{db}", port, admin_key)


def _tally_actions(admin: AssetBridgeClient, runs: list[AgentRun], key_ids: list[str]) -> None:
    """Assets added / merged per agent, from the library's audit trail (each robot has its own key)."""
    by_key = {k: r for k, r in zip(key_ids, runs, strict=False)}  # the fresh comparison agent has no key
    cursor = None
    while True:
        page = admin.events(LIBRARY, cursor=cursor, limit=500)
        for event in page.items:
            run = by_key.get(event.actor)
            if run is not None and event.kind in ("asset_added", "asset_merged"):
                if event.kind == "asset_added":
                    run.added += 1
                else:
                    run.merged += 1
        cursor = page.next_cursor
        if not cursor:
            return


def _run_fleet(
    args: argparse.Namespace,
    url: str,
    agent_keys: list[str],
    data_dir: Path,
    tqdm: Callable[..., Any],
    domains: Sequence[Domain],
    library_name: str = LIBRARY,
    make: Callable[[argparse.Namespace, AssetLibrary, int], IdeaAgent | SourceAgent] | None = None,
    label: str = "fleet",
) -> list[AgentRun]:
    """The agents walk new houses of the domains (the late one from half-way, the last alone with a library of
    its own) over library_name; make(args, library, i) builds agent i (default: args.method's agent)."""
    from assetbridge.client import AssetBridgeClient, CachedRemoteLibrary

    from .assets import fresh_library, neutral_asset, source_statistics
    from .images import split_pools
    from .world import SPLIT_POOLS, episodes_in, make_house

    pool = split_pools(0)[SPLIT_POOLS[args.split]]
    rng = np.random.default_rng([args.seed, 99])
    base: list[tuple[int, int, Episode]] = []  # (visit, episode index, episode) on houses no demonstration came from
    for v in range(max(2, args.episodes // 5) * len(domains)):
        house = make_house(pool, domains[v % len(domains)], rng, f"fleet-{v}")
        base += [(v, i, e) for i, e in enumerate(episodes_in(house, 5, rng))]
    names = [f"robot-{i + 1}" for i in range(args.agents)] + [f"robot-{args.agents + 1} (late)", "fresh (alone)"]
    counts = [args.episodes] * args.agents + [max(1, args.episodes // 2)] * 2
    # on a terminal the bar redraws in place; into a file or a CI log every redraw is written out, so
    # there it is redrawn every 15 s, not several times a second
    bar = tqdm(total=sum(counts), desc=label, unit="episode", mininterval=0.1 if sys.stderr.isatty() else 15.0)
    lock = threading.Lock()
    half_done = threading.Event()
    done_first = [0]
    runs = [AgentRun(n) for n in names]
    errors: list[BaseException] = []
    late = args.agents

    def drive(i: int) -> None:
        try:
            if i >= late:
                half_done.wait()  # the late agent joins once the others are half-way
            start = np.random.default_rng(args.seed * 100 + min(i, late)).integers(0, len(base))
            episodes = [base[(start + j) % len(base)] for j in range(counts[i])]
            client: AssetBridgeClient | None = None
            remote: CachedRemoteLibrary | None = None
            library: AssetLibrary
            if i <= late:
                client = AssetBridgeClient(url, api_key=agent_keys[i], retries=2)
                spool = data_dir / f"spool-{library_name}-{i}"
                library = remote = CachedRemoteLibrary(client, library_name, spool, bridge_timeout=0.05)
            else:  # the comparison: the same episodes as the late joiner, an empty library of its own
                library = fresh_library() if make is None else _fresh_unlabelled()
            agent: IdeaAgent | SourceAgent | TentAgent
            if make is not None:
                agent = make(args, library, i)
            else:
                agent = method(args.method).make(
                    source_statistics(WINDOW), library=library, seed=args.seed + i, neutral=neutral_asset().prompt
                )
            if isinstance(agent, IdeaAgent):
                if agent.config.window > 1 and make is None:
                    agent.config = replace(agent.config, gate=args.gate or None)
                agent.agent_id = names[i]
            reference = SourceAgent(load_policy())
            for visit, index, episode in episodes:
                result = run_episode(agent, episode, keep_traces=True)
                runs[i].episodes.append(result)
                runs[i].keys.append((visit, index))
                runs[i].source_successes.append(run_episode(reference, episode).success)
                with lock:
                    bar.update(1)
                    if i < late:
                        done_first[0] += 1
                        if done_first[0] >= args.agents * args.episodes // 2:
                            half_done.set()
            if remote is not None and client is not None:
                remote.close(flush_timeout=30)
                client.close()
        except BaseException as exc:  # surface it in the main thread
            errors.append(exc)
            half_done.set()

    threads = [threading.Thread(target=drive, args=(i,), name=names[i]) for i in range(len(names))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    bar.close()
    if errors:
        raise errors[0]
    return runs


def _aligning_agent(args: argparse.Namespace, library: AssetLibrary, i: int) -> IdeaAgent:
    """Our unsupervised default (client.UNSUPERVISED) over library: the source's input moments come from it."""
    from assetbridge.client import UNSUPERVISED

    return IdeaAgent(load_policy(asset="input_map"), library, config=replace(UNSUPERVISED, seed=args.seed + i))


def _fresh_unlabelled() -> AssetLibrary:
    from assetbridge.client import LocalLibrary

    from .assets import source_statistics_with_inputs

    library = LocalLibrary(SPEC_INPUT)
    moments = source_statistics_with_inputs()
    library.set_source_stats(moments)
    library.submit(np.zeros((4, SPEC.dim), np.float32), moments[0], 0.0, agent_id="neutral")
    return library


def _print_unlabelled(runs: list[AgentRun]) -> None:
    print(
        "\nno labels: our unsupervised default (alignment of the view tokens under a label-free test), "
        f"sharing what passed through {UNLABELLED!r}"
    )
    print(f"{'agent':<16} {'episodes':>8} {'SR %':>6} {'source SR %':>12} {'paired diff [95%]':>22} {'aligned %':>10}")
    for r in runs:
        x = _row(r)
        d = x["diff"]
        print(
            f"{r.name:<16} {x['episodes']:>8} {x['sr']:>6.1f} {x['source']:>12.1f} "
            f"{f'{d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}]':>22} {x['coverage']:>10.1f}"
        )
    print(_pooled_line(runs))


def _added_line(labelled: list[AgentRun], unlabelled: list[AgentRun]) -> str:
    """What robot-1's demonstrations add: the labelled phase against the unlabelled one, on the same episodes."""
    rows_a, rows_b = [], []
    for a, b in zip(labelled[:-1], unlabelled[:-1], strict=True):
        for (visit, index), e, f in zip(a.keys, a.episodes, b.episodes, strict=True):
            rows_a.append({"visit": visit, "episode": (a.name, index), "success": e.success})
            rows_b.append({"visit": visit, "episode": (a.name, index), "success": f.success})
    mean, lo, hi, n = paired_difference(rows_a, rows_b)
    return (
        f"what robot-1's demonstrations add over the fleet with no labels, on the same {n} episodes: "
        f"{mean:+.1f} [{lo:+.1f}, {hi:+.1f}] SR (95%, resampling houses)"
    )


def _paired(run: AgentRun) -> tuple[float, float, float]:
    rows_a = [
        {"visit": k[0], "episode": k[1], "success": e.success} for k, e in zip(run.keys, run.episodes, strict=True)
    ]
    rows_b = [
        {"visit": k[0], "episode": k[1], "success": s} for k, s in zip(run.keys, run.source_successes, strict=True)
    ]
    mean, lo, hi, _ = paired_difference(rows_a, rows_b)
    return mean, lo, hi


def _pooled(runs: list[AgentRun]) -> tuple[float, float, float, int]:
    """The paired difference over every episode of the agents that share the library (all but the last,
    which walks alone), each house one cluster of the bootstrap: agents' walks overlap, so an episode
    two agents walked is not counted as two independent draws."""
    rows_a, rows_b = [], []
    for run in runs[:-1]:
        for (visit, index), e, s in zip(run.keys, run.episodes, run.source_successes, strict=True):
            rows_a.append({"visit": visit, "episode": (run.name, index), "success": e.success})
            rows_b.append({"visit": visit, "episode": (run.name, index), "success": s})
    return paired_difference(rows_a, rows_b)


def _pooled_line(runs: list[AgentRun]) -> str:
    mean, lo, hi, n = _pooled(runs)
    return (
        f"the fleet pooled ({', '.join(r.name for r in runs[:-1])}: every agent that shares the library), "
        f"{n} episodes: {mean:+.1f} [{lo:+.1f}, {hi:+.1f}] SR against the frozen policy on the same episodes "
        "(95%, resampling houses)"
    )


def _row(r: AgentRun) -> dict[str, Any]:
    steps = sum(e.steps for e in r.episodes) or 1
    traces = [t for e in r.episodes for t in e.traces]
    diff = _paired(r)
    return {
        "episodes": len(r.episodes),
        "sr": 100 * np.mean([e.success for e in r.episodes]),
        "source": 100 * np.mean(r.source_successes),
        "diff": diff,
        "coverage": 100 * sum(e.covered for e in r.episodes) / steps,
        "optimised": sum(e.optimised for e in r.episodes),
        "fallbacks": sum(
            1 for t in traces if t.bridge_served_by == "cache" or str(t.bridge_served_by).startswith("failed")
        ),
    }


def _print_summary(runs: list[AgentRun], info: dict[str, Any], report: Path, shared: list[dict[str, Any]]) -> None:
    print()
    for s in shared:
        print(
            f"robot-1's demonstrations, {s['domain']}: {s['episodes']} episodes, held-out step accuracy "
            f"{s['heldout']:.3f} prompted vs {s['plain']:.3f} plain -> {'shared' if s['shared'] else 'not shared'}"
        )
    print(
        f"\n{'agent':<16} {'episodes':>8} {'SR %':>6} {'source SR %':>12} {'paired diff [95%]':>22} "
        f"{'coverage %':>11} {'optimised':>10} {'added':>6} {'merged':>7} {'fallbacks':>10}"
    )
    for r in runs:
        x = _row(r)
        d = x["diff"]
        print(
            f"{r.name:<16} {x['episodes']:>8} {x['sr']:>6.1f} {x['source']:>12.1f} "
            f"{f'{d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}]':>22} {x['coverage']:>11.1f} {x['optimised']:>10} "
            f"{r.added:>6} {r.merged:>7} {x['fallbacks']:>10}"
        )
    late, fresh = _row(runs[-2]), _row(runs[-1])
    print(f"\n{_pooled_line(runs)}")
    print(
        f"the late joiner spent {late['optimised']} optimisations for SR {late['sr']:.1f}; an agent starting alone "
        f"on the same episodes spent {fresh['optimised']} for SR {fresh['sr']:.1f}"
    )
    footprint = 4 * (info["size"] * (SPEC.prompt_len * SPEC.dim + 2 * SPEC.dim + 2) + 4 * 2 * SPEC.dim) / 1024
    print(
        f"library {LIBRARY!r}: {info['size']} assets (budget {info['k_max']}) carrying {info['submissions']} submissions "
        f"({info['submissions'] - info['size']} merged), version {info['version']}, footprint {footprint:.1f} KB as float32"
    )
    print(f"report: {report}")


def _cells(r: AgentRun) -> tuple[dict[str, Any], list[str]]:
    """An agent's summary, and the report cells every table starts with: name, episodes, SR, the frozen
    policy's SR on the same episodes, the paired difference."""
    x = _row(r)
    d = x["diff"]
    diff = f"{d[0]:+.1f} [{d[1]:+.1f}, {d[2]:+.1f}]"
    return x, [r.name, str(x["episodes"]), f"{x['sr']:.1f}", f"{x['source']:.1f}", diff]


def _write_report(
    args: argparse.Namespace,
    runs: list[AgentRun],
    info: dict[str, Any],
    shared: list[dict[str, Any]],
    unlabelled: list[AgentRun] | None = None,
) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = args.report_dir
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for r in runs:
        diff = np.cumsum([e.success for e in r.episodes]) - np.cumsum(r.source_successes)
        ax.plot(100 * diff / np.arange(1, len(diff) + 1), label=r.name)
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xlabel("episode of the agent")
    ax.set_ylabel("SR minus frozen policy's so far (points)")
    ax.set_title("each agent against the frozen policy on the same episodes")
    ax.legend(fontsize=8)
    fig.tight_layout()
    plot = out / "demo_sr.png"
    fig.savefig(plot, dpi=110)
    plt.close(fig)
    lines = [
        "# Fleet demo",
        "",
        f"Command: `assetbridge demo --agents {args.agents} --episodes {args.episodes} --method {args.method} "
        f"--split {args.split} --environments {args.environments} --demonstrations {args.demonstrations} "
        f"--gate {args.gate} --seed {args.seed}`.",
        "",
    ]
    if unlabelled:
        lines += [
            "## No labels",
            "",
            "Before anyone has demonstrations, the same agents walk the same episodes with our unsupervised default "
            "(the closed-form alignment of the view tokens, used only when a label-free test passes it; "
            f"docs/method.md), sharing the alignments that passed through the library {UNLABELLED!r}. "
            "'aligned %' is the share of steps that acted with an alignment or a bridge.",
            "",
            "| agent | episodes | SR % | source SR % (same episodes) | paired difference [95%] | aligned % |",
            "|---|---|---|---|---|---|",
        ]
        for r in unlabelled:
            x, cells = _cells(r)
            lines.append("| " + " | ".join([*cells, f"{x['coverage']:.1f}"]) + " |")
        pooled = _pooled_line(unlabelled)
        added = _added_line(runs, unlabelled)
        lines += ["", pooled[0].upper() + pooled[1:] + ".", "", "## With robot-1's demonstrations", "",
                  added[0].upper() + added[1:] + ".", ""]  # fmt: skip
    for s in shared:
        lines.append(
            f"- robot-1's demonstrations of {s['domain']}: {s['episodes']} episodes; held-out step accuracy "
            f"{s['heldout']:.3f} prompted vs {s['plain']:.3f} plain; {'shared' if s['shared'] else 'not shared'}."
        )
    lines += [
        "",
        "| agent | episodes | SR % | source SR % (same episodes) | paired difference [95%] | coverage % | optimisations "
        "| assets added | assets merged | bridge fallbacks |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        x, cells = _cells(r)
        rest = [f"{x['coverage']:.1f}", str(x["optimised"]), str(r.added), str(r.merged), str(x["fallbacks"])]
        lines.append("| " + " | ".join([*cells, *rest]) + " |")
    pooled = _pooled_line(runs)
    lines += [
        "",
        pooled[0].upper() + pooled[1:] + ".",
        "",
        f"Library: {info['size']} assets, {info['submissions']} submissions, version {info['version']}. "
        "'fresh (alone)' walks the late joiner's episodes with a library of its own (neutral asset only). "
        "'bridge fallbacks' counts bridges answered from the agent's local copy of the library (as last synced) "
        "because the server did not answer within 50 ms: it depends on the machine's load, not on the method.",
        "",
        f"![SR against the frozen policy]({plot.name})",
    ]
    path = out / "demo.md"
    path.write_text("\n".join(lines) + "\n")
    return path

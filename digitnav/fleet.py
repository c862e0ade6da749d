"""The demo: a small fleet of DigitNav agents sharing one asset library over HTTP.

    assetbridge demo [--agents 3] [--episodes 30] [--method idea] ...

It starts an assetbridge server on the embedded SQLite default, creates a
library with the policy's source statistics, and runs the agents (threads,
each with its own copy of the frozen policy and an offline-tolerant client) on
streams of the same corrupted environments. One agent joins late and starts
from what the others shared. It ends with a summary, a report with plots, and
the server's URL and admin key, so /docs and the library can be looked at.
"""

from __future__ import annotations

import argparse
import secrets
import sys
import tempfile
import threading
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .methods import SPEC, method
from .navigate import run_episode
from .world import StreamConfig, make_stream

LIBRARY = "digitnav-fleet"


@dataclass
class AgentRun:
    name: str
    episodes: list = field(default_factory=list)
    source_successes: list = field(default_factory=list)
    added: int = 0
    merged: int = 0
    library_sizes: list = field(default_factory=list)


def parse(argv) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="assetbridge demo", description=__doc__.splitlines()[0])
    p.add_argument("--agents", type=int, default=3, help="agents from the start (default 3); one more joins late")
    p.add_argument(
        "--episodes", type=int, default=30, help="episodes per agent (default 30); the late agent walks half"
    )
    p.add_argument(
        "--method",
        default="idea-kl",
        help="idea-kl (default: IDEA with the decision-preserving KL, the variant that served best on the val splits), "
        "idea (the paper's defaults), idea-paper, nearest, dpcore, source, tent",
    )
    p.add_argument("--split", default="test_unseen", choices=["val_seen", "val_unseen", "test_unseen"])
    p.add_argument("--environments", type=int, default=4, help="distinct corrupted environments the fleet shares")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--port", type=int, default=0, help="server port (default: a free one)")
    p.add_argument(
        "--data-dir", type=Path, default=None, help="where the SQLite database and spools go (default: a temp dir)"
    )
    p.add_argument("--report-dir", type=Path, default=Path("reports"), help="where demo.md and its plots go")
    p.add_argument("--no-wait", action="store_true", help="stop the server at the end instead of waiting for Ctrl-C")
    return p.parse_args(argv)


def main(argv=None) -> int:
    args = parse(argv)
    import torch
    from tqdm import tqdm

    from assetbridge.client import AssetBridgeClient
    from assetbridge.server.embedded import free_port

    from .bench import source_statistics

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
        admin.put_source_stats(LIBRARY, source_statistics())
        keys = [admin.create_key("agent", [LIBRARY]) for _ in range(args.agents + 1)]  # one per robot
        runs = _run_fleet(args, url, [k["key"] for k in keys], data_dir, tqdm)
        info = admin.get_library(LIBRARY)
        _tally_actions(admin, runs, [k["id"] for k in keys])
        report = _write_report(args, runs, info)
        _print_summary(runs, info, report)
        admin.close()
        print(f"\nserver: {url}   docs: {url}/docs   admin key: {admin_key}")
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


def _start_server(db: Path, port: int, admin_key: str):
    from assetbridge.server.embedded import spawn_server

    return spawn_server(f"sqlite:///{db}", port, admin_key)


def _tally_actions(admin, runs: list[AgentRun], key_ids: list[str]) -> None:
    """Assets added / merged per agent, from the library's audit trail (each robot has its own key)."""
    by_key = {k: r for k, r in zip(key_ids, runs, strict=True)}
    cursor = None
    while True:
        page = admin.events(LIBRARY, cursor=cursor, limit=500)
        for event in page["items"]:
            run = by_key.get(event["actor"])
            if run is not None and event["kind"] in ("asset_added", "asset_merged"):
                if event["kind"] == "asset_added":
                    run.added += 1
                else:
                    run.merged += 1
        cursor = page["next_cursor"]
        if not cursor:
            return


def _run_fleet(args, url: str, agent_keys: list[str], data_dir: Path, tqdm) -> list[AgentRun]:
    from assetbridge.client import AssetBridgeClient, CachedRemoteLibrary

    from .bench import source_statistics
    from .images import split_pools
    from .train import load_policy

    stream_config = StreamConfig(environments=args.environments, rounds=50, episodes_per_visit=1)
    base = make_stream(args.split, split_pools(0), args.seed, stream_config)
    names = [f"robot-{i + 1}" for i in range(args.agents)] + [f"robot-{args.agents + 1} (late)"]
    counts = [args.episodes] * args.agents + [max(1, args.episodes // 2)]
    bar = tqdm(total=sum(counts), desc="fleet", unit="episode")
    lock = threading.Lock()
    half_done = threading.Event()
    done_first = [0]
    runs = [AgentRun(n) for n in names]
    errors: list[BaseException] = []

    def drive(i: int) -> None:
        try:
            if i == args.agents:
                half_done.wait()  # the late agent joins once the others are half-way
            rng = np.random.default_rng(args.seed * 100 + i)
            episodes = [base[j] for j in rng.permutation(len(base))[: counts[i]]]
            client = AssetBridgeClient(url, api_key=agent_keys[i], retries=2)
            library = CachedRemoteLibrary(client, LIBRARY, data_dir / f"spool-{i}", bridge_timeout=0.05)
            agent = method(args.method).make(source_statistics(), library=library, seed=args.seed + i)
            agent.agent_id = names[i]
            reference = load_policy()
            for episode in episodes:
                result = run_episode(agent, episode, keep_traces=True)
                runs[i].episodes.append(result)
                runs[i].source_successes.append(_source_success(reference, episode))
                with lock:
                    bar.update(1)
                    if i < args.agents:
                        done_first[0] += 1
                        if done_first[0] >= args.agents * args.episodes // 2:
                            half_done.set()
            library.close(flush_timeout=30)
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


def _source_success(policy, episode) -> bool:
    """Would the frozen source policy have succeeded on this episode? (For the summary's comparison.)"""
    from assetbridge.client import SourceAgent

    return run_episode(SourceAgent(policy), episode).success


def _print_summary(runs: list[AgentRun], info: dict, report: Path) -> None:
    print()
    print(
        f"{'agent':<20} {'episodes':>8} {'SR %':>6} {'source SR %':>12} {'coverage %':>11} {'added':>6} {'merged':>7}"
    )
    for r in runs:
        steps = sum(e.steps for e in r.episodes) or 1
        covered = sum(e.covered for e in r.episodes)
        sr = 100 * np.mean([e.success for e in r.episodes])
        src = 100 * np.mean(r.source_successes)
        print(
            f"{r.name:<20} {len(r.episodes):>8} {sr:>6.1f} {src:>12.1f} {100 * covered / steps:>11.1f} {r.added:>6} {r.merged:>7}"
        )
    footprint = 4 * (info["size"] * (SPEC.prompt_len * SPEC.dim + 2 * SPEC.dim + 2) + 4 * 2 * SPEC.dim) / 1024
    print(
        f"\nlibrary {LIBRARY!r}: {info['size']} assets (budget {info['k_max']}) carrying {info['submissions']} submissions "
        f"({info['submissions'] - info['size']} merged), version {info['version']}, footprint {footprint:.1f} KB as float32"
    )
    print(f"report: {report}")


def _write_report(args, runs: list[AgentRun], info: dict) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = args.report_dir
    out.mkdir(parents=True, exist_ok=True)
    fig, ax = plt.subplots(figsize=(7, 3.5))
    for r in runs:
        covered = np.cumsum([e.covered for e in r.episodes]) / np.maximum(np.cumsum([e.steps for e in r.episodes]), 1)
        ax.plot(100 * covered, label=r.name)
    ax.set_xlabel("episode of the agent")
    ax.set_ylabel("steps covered by a bridge so far (%)")
    ax.set_title("coverage per agent: the late agent starts from the shared library")
    ax.legend(fontsize=8)
    fig.tight_layout()
    plot = out / "demo_coverage.png"
    fig.savefig(plot, dpi=110)
    plt.close(fig)
    lines = [
        "# Fleet demo",
        "",
        f"Command: `assetbridge demo --agents {args.agents} --episodes {args.episodes} --method {args.method} "
        f"--split {args.split} --seed {args.seed}`.",
        "",
        "| agent | episodes | SR % | source SR % on the same episodes | coverage % | assets added | assets merged |",
        "|---|---|---|---|---|---|---|",
    ]
    for r in runs:
        steps = sum(e.steps for e in r.episodes) or 1
        lines.append(
            f"| {r.name} | {len(r.episodes)} | {100 * np.mean([e.success for e in r.episodes]):.1f} | "
            f"{100 * np.mean(r.source_successes):.1f} | {100 * sum(e.covered for e in r.episodes) / steps:.1f} | {r.added} | {r.merged} |"
        )
    lines += [
        "",
        f"Library: {info['size']} assets, {info['submissions']} submissions, version {info['version']}.",
        "",
        f"![coverage]({plot.name})",
    ]
    path = out / "demo.md"
    path.write_text("\n".join(lines) + "\n")
    return path

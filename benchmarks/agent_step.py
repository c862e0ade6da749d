"""What one agent step costs: a plain forward vs a covered step vs an optimised step.

    ./dev bench agent_step        # rewrites the "Agent step" section of BENCHMARKS.md

On the DigitNav policy (C = 64, M = 4, L = 4, about 5 candidates), one thread.
A covered step is: forward without prompt, a bridge, forward with the bridge
prompt. An optimised step adds the Fisher traces, 50 AdamW steps, a forward
with P* and the submission. Coverage is forced by the library's tau (1e9:
always covered; 0: never), so each row times one path of the loop. The library
is in-process (LocalLibrary) or a live server on loopback (RemoteLibrary), to
show the network's share.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))  # the tests package: its live server helper

from assetbridge.client import AgentConfig, AssetBridgeClient, IdeaAgent, LocalLibrary, RemoteLibrary, SourceAgent  # noqa: E402
from assetbridge.client.adapt import source_stats  # noqa: E402
from assetbridge.core import LibrarySpec  # noqa: E402
from assetbridge.digitnav.images import split_pools  # noqa: E402
from assetbridge.digitnav.policy import observe  # noqa: E402
from assetbridge.digitnav.train import load_policy  # noqa: E402
from assetbridge.digitnav.world import make_stream, training_episodes  # noqa: E402

REUSE = 4  # AgentConfig.reuse of the amortised row: one decided step, then three prompted forwards


def observations(count: int):
    pools = split_pools(0)
    out = []
    for ep in (e for visit in make_stream("val_unseen", pools, seed=1) for e in visit.episodes):
        out += [observe(ep, node, t) for t, node in enumerate(ep.path)]
        if len(out) >= count:
            return out[:count]
    return out


def median_ms(agent, obs, warmup: int = 3, mean: bool = False) -> tuple[float, list]:
    """The median step (or, mean=True, the mean: a cycle of cheap and full steps, amortised)."""
    for o in obs[:warmup]:
        agent.step(o)
    traces, times = [], []
    for o in obs:
        start = time.perf_counter()
        traces.append(agent.step(o).trace)
        times.append(time.perf_counter() - start)
    return 1e3 * (statistics.fmean(times) if mean else statistics.median(times)), traces


def seeded_library(spec: LibrarySpec, policy, source, obs) -> LocalLibrary:
    """A library with a few real assets, built by an agent that never counts as covered."""
    lib = LocalLibrary(spec)
    builder = IdeaAgent(policy, lib, source, AgentConfig(tau=0.0, steps=10))
    for o in obs[:6]:
        builder.step(o)
    return lib


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=40, help="timed steps per row")
    parser.add_argument("--no-write", action="store_true")
    args = parser.parse_args()
    torch.set_num_threads(1)
    policy = load_policy()
    pools = split_pools(0)
    source = source_stats(
        policy, [[observe(e, n, t) for t, n in enumerate(e.path)] for e in training_episodes(pools, 128, 99)]
    )
    obs = observations(args.steps + 10)
    spec = LibrarySpec(dim=64, prompt_len=4, k_max=32, feature_space="digitnav@shipped")
    rows = {}
    rows["plain forward (source policy)"] = median_ms(SourceAgent(policy), obs)
    for label, tau in (("covered step (bridge)", 1e9), ("optimised step (50 AdamW steps)", 0.0)):
        lib = seeded_library(spec, policy, source, obs)
        rows[label + ", local library"] = median_ms(IdeaAgent(policy, lib, source, AgentConfig(tau=tau)), obs)
    lib = seeded_library(spec, policy, source, obs)
    rows[f"covered step, its prompt reused for {REUSE} steps (reuse = {REUSE}; mean per step), local library"] = (
        median_ms(IdeaAgent(policy, lib, source, AgentConfig(tau=1e9, reuse=REUSE)), obs, mean=True)
    )

    from tests.support.live import ServerProcess  # a real server on loopback

    with tempfile.TemporaryDirectory() as tmp:
        server = ServerProcess(f"sqlite:///{os.path.join(tmp, 'bench.db')}").start()
        try:
            client = AssetBridgeClient(server.url, api_key="test-admin-key")
            client.create_library("bench", spec.feature_space, 64, 4)
            for a in seeded_library(spec, policy, source, obs).library.assets:
                client.submit_asset("bench", a.prompt, a.stats[:64], a.stats[64:], a.uncertainty)
            for label, tau in (("covered step (bridge)", 1e9), ("optimised step (50 AdamW steps)", 0.0)):
                remote = RemoteLibrary(client, "bench", bridge_timeout=1.0)
                rows[label + ", server on loopback"] = median_ms(
                    IdeaAgent(policy, remote, source, AgentConfig(tau=tau)), obs
                )
            client.close()
        finally:
            server.stop()

    base = rows["plain forward (source policy)"][0]
    lines = [
        "## Agent step",
        "",
        f"Command: `./dev bench agent_step` ({args.steps} timed steps per row, medians unless the row says mean); one run on {platform.machine()}, "
        f"CPU, torch {torch.__version__}, one thread. DigitNav-C v2 policy through HookedPolicy "
        "(15-19 visual tokens a step): C = 64, M = 4 fusion layers, a prompt of L = 4 (the paper's step).",
        "",
        "| step | median (ms) | x plain forward | of which network (ms) | of which optimisation (ms) |",
        "|---|---|---|---|---|",
    ]
    for label, (ms, traces) in rows.items():
        net = 1e3 * statistics.median(t.network_s for t in traces)
        opt = 1e3 * statistics.median(t.optimisation_s for t in traces)
        lines.append(f"| {label} | {ms:.2f} | {ms / base:.1f} | {net:.2f} | {opt:.1f} |")
    lines += [
        "",
        "No GPU was lent to this task, so there is no accelerator row; the device check is one script away "
        "(`python benchmarks/agent_step.py --no-write` on the device machine).",
    ]
    text = "\n".join(lines) + "\n"
    print(text)
    if not args.no_write:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from solver import write_section

        write_section(text, name="agent_step")
        print("wrote BENCHMARKS.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""What one agent step costs: a plain forward vs a covered step vs an optimised step.

    ./dev bench agent_step        # rewrites the "Agent step" section of BENCHMARKS.md

On the DigitNav policy (C = 64, M = 4, L = 4, about 5 candidates), one thread.
An aligned step (alignment mode, docs/method.md) is one forward with the asset chosen
last; every decide_every steps it also scores its candidates on the window.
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

from assetbridge.client import (  # noqa: E402
    UNSUPERVISED,
    UNSUPERVISED_REFINED,
    AgentConfig,
    AssetBridgeClient,
    IdeaAgent,
    LocalLibrary,
    RemoteLibrary,
    SourceAgent,
)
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


STEPS = 128


def interleaved(agents: dict, obs, warmup: int = 3) -> dict:
    """Every agent steps through the same observations in turn, observation by observation, so a slow
    moment of a shared machine falls on every row alike: {label: (median or mean ms, traces)}."""
    for o in obs[:warmup]:
        for agent, _ in agents.values():
            agent.step(o)
    times: dict[str, list[float]] = {label: [] for label in agents}
    traces: dict[str, list] = {label: [] for label in agents}
    for o in obs:
        for label, (agent, _) in agents.items():
            start = time.perf_counter()
            traces[label].append(agent.step(o).trace)
            times[label].append(time.perf_counter() - start)
    return {
        label: (1e3 * (statistics.fmean(times[label]) if mean else statistics.median(times[label])), traces[label])
        for label, (_, mean) in agents.items()
    }


def seeded_library(spec: LibrarySpec, policy, source, obs) -> LocalLibrary:
    """A library with a few real assets, built by an agent that never counts as covered."""
    lib = LocalLibrary(spec)
    builder = IdeaAgent(policy, lib, source, AgentConfig(tau=0.0, steps=10))
    for o in obs[:6]:
        builder.step(o)
    return lib


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    # 128: the aligned rows then hold a whole cycle of the refinement's schedule (16 decisions of 8 steps)
    parser.add_argument("--steps", type=int, default=STEPS, help="timed steps per row")
    parser.add_argument("--no-write", action="store_true")
    parser.add_argument("--device", default="cpu", help="where the policy runs: cpu (default), cuda, cuda:1, ...")
    parser.add_argument("--dtype", default="float32", choices=("float32", "bfloat16", "float16"), help="the policy's")
    parser.add_argument("--no-server", action="store_true", help="skip the rows through a live server (its packages)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    device, dtype = torch.device(args.device), getattr(torch, args.dtype)
    policy = load_policy()
    policy.model.to(device=device, dtype=dtype)  # observations stay on the CPU, as a robot's sensors give them
    pools = split_pools(0)
    source = source_stats(
        policy, [[observe(e, n, t) for t, n in enumerate(e.path)] for e in training_episodes(pools, 128, 99)]
    )
    obs = observations(args.steps + 10)
    spec = LibrarySpec(dim=64, prompt_len=4, k_max=32, feature_space="digitnav@shipped")
    agents: dict[str, tuple[object, bool]] = {"plain forward (source policy)": (SourceAgent(policy), False)}
    for label, tau in (("covered step (bridge)", 1e9), ("optimised step (50 AdamW steps)", 0.0)):
        lib = seeded_library(spec, policy, source, obs)
        agents[label + ", local library"] = (IdeaAgent(policy, lib, source, AgentConfig(tau=tau)), False)
    lib = seeded_library(spec, policy, source, obs)
    agents["covered step, pipelined (pipeline = True: one paired forward, the last step's bridge), local library"] = (
        IdeaAgent(policy, lib, source, AgentConfig(tau=1e9, pipeline=True)),
        False,
    )
    lib = seeded_library(spec, policy, source, obs)
    agents[f"covered step, its prompt reused for {REUSE} steps (reuse = {REUSE}; mean per step), local library"] = (
        IdeaAgent(policy, lib, source, AgentConfig(tau=1e9, reuse=REUSE)),
        True,
    )

    aligning = load_policy(asset="input_map")
    aligning.model.to(device=device, dtype=dtype)
    trajectories = [[observe(e, n, t) for t, n in enumerate(e.path)] for e in training_episodes(pools, 128, 99)]
    moments = source_stats(aligning, trajectories, window=UNSUPERVISED.align_window, inputs=True)
    input_maps = LibrarySpec(dim=64, prompt_len=4, k_max=32, feature_space="digitnav@shipped/input-map")
    library = LocalLibrary(input_maps)
    agents[
        f"aligned step (client.UNSUPERVISED: a decision every {UNSUPERVISED.decide_every} steps; mean per step), "
        "local library"
    ] = (IdeaAgent(aligning, library, moments, UNSUPERVISED), True)
    refined = LocalLibrary(input_maps)
    agents[
        f"aligned step with the refinement (client.UNSUPERVISED_REFINED: {UNSUPERVISED_REFINED.refine_steps} AdamW "
        f"steps at most every {UNSUPERVISED_REFINED.refine_every} decisions; mean per step), local library"
    ] = (IdeaAgent(aligning, refined, moments, UNSUPERVISED_REFINED), True)
    rows = interleaved(agents, obs)

    if not args.no_server:
        rows.update(server_rows(spec, policy, source, obs))
    where = (
        f"CPU, torch {torch.__version__}, one thread"
        if device.type == "cpu"
        else f"{torch.cuda.get_device_name(device) if device.type == 'cuda' else device}, torch {torch.__version__}"
    )
    text = render(rows, args, where) + window_table(policy, source, obs)
    print(text)
    if not args.no_write:
        sys.path.insert(0, str(ROOT / "benchmarks"))
        from solver import write_section

        write_section(text, name="agent_step" if device.type == "cpu" else f"agent_step_{device.type}")
        print("wrote BENCHMARKS.md")
    return 0


def server_rows(spec: LibrarySpec, policy, source, obs) -> dict:
    """The covered and the optimised step with the library behind a live server on loopback."""
    from tests.support.live import ServerProcess  # a real server on loopback

    rows = {}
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
    return rows


class _PerStep:
    """The policy without batch_layers: the paper's objective calls it once per observation, as before."""

    def __init__(self, policy) -> None:
        self.policy, self.num_layers, self.dim = policy, policy.num_layers, policy.dim

    def __call__(self, observation, prompt=None):
        return self.policy(observation, prompt)

    def batch_logits(self, observations, prompt=None):
        return self.policy.batch_logits(observations, prompt)


def window_table(policy, source, obs, window: int = 8, steps: int = 10, repeats: int = 5) -> str:
    """One optimisation over a window of our default's size, at the same number of AdamW steps: the
    paper's discrepancy objective (batched watchers, and one call per step as before) and ours."""
    from assetbridge.client.adapt import optimise_window

    src = torch.as_tensor(source, dtype=torch.float64)
    alpha = torch.full((policy.num_layers,), 1.0 / policy.num_layers, dtype=torch.float64)
    init = 0.02 * torch.randn(4, policy.dim, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    cases = {
        "the paper's discrepancy, one padded forward per AdamW step (batch_layers)": (policy, "discrepancy"),
        "the paper's discrepancy, one call per observation (as before)": (_PerStep(policy), "discrepancy"),
        "ours, entropy + KL to the unprompted decisions (batch_logits)": (policy, "entropy-kl"),
    }
    times: dict[str, list[float]] = {label: [] for label in cases}
    for _ in range(repeats):  # interleaved, so a slow moment of the machine falls on every row alike
        for label, (p, objective) in cases.items():
            start = time.perf_counter()
            optimise_window(p, obs[:window], init, src, alpha, objective, steps=steps, lr=1e-2)
            times[label].append(time.perf_counter() - start)
    ours = statistics.median(times["ours, entropy + KL to the unprompted decisions (batch_logits)"])
    lines = [
        "",
        f"One window optimisation ({steps} AdamW steps over a window of {window} observations, our default's; median of "
        f"{repeats}, interleaved), the same policy and thread:",
        "",
        "| objective | ms | x ours |",
        "|---|---|---|",
    ]
    for label, seconds in times.items():
        ms = 1e3 * statistics.median(seconds)
        lines.append(f"| {label} | {ms:.1f} | {ms / (1e3 * ours):.2f} |")
    return "\n".join(lines) + "\n"


def render(rows: dict, args, where: str) -> str:
    base = rows["plain forward (source policy)"][0]
    on_cpu = args.device == "cpu"
    command = "./dev bench agent_step" + ("" if on_cpu else f" --device {args.device}")
    command += "" if args.dtype == "float32" else f" --dtype {args.dtype}"
    command += " --no-server" if args.no_server else ""
    command += "" if args.steps == STEPS else f" --steps {args.steps}"
    lines = [
        "## Agent step" + ("" if on_cpu else f" on {where.split(',')[0]}"),
        "",
        f"Command: `{command}` ({args.steps} timed steps per row, medians unless the row says mean; the local rows "
        f"interleaved, observation by observation); one run on {platform.machine()}, "
        f"{where}, the policy in {args.dtype}. DigitNav-C v2 policy through HookedPolicy "
        "(15-19 visual tokens a step): C = 64, M = 4 fusion layers, a prompt of L = 4 (the paper's step).",
        "",
        "| step | median (ms) | x plain forward | of which network (ms) | of which optimisation (ms) |",
        "|---|---|---|---|---|",
    ]
    for label, (ms, traces) in rows.items():
        net = 1e3 * statistics.median(t.network_s for t in traces)
        opt = 1e3 * statistics.median(t.optimisation_s for t in traces)
        lines.append(f"| {label} | {ms:.2f} | {ms / base:.1f} | {net:.2f} | {opt:.1f} |")
    if on_cpu:
        lines += [
            "",
            "No GPU has been lent to this project's tasks yet, so there is no accelerator table; the check is one "
            "script (`bash benchmarks/device_check.sh` on a machine with a CUDA GPU: this benchmark with "
            "`--device cuda`, in float32 and bfloat16, and the device tests on the GPU).",
        ]
    return "\n".join(lines) + "\n"


if __name__ == "__main__":
    sys.exit(main())

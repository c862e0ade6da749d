"""Train the BabyAI-C policy by imitation of the reactive expert (seeded, CPU), then DAgger rounds.

    python -m assetbridge.babyai.train [--level GoToLocal] [--out PATH]

Behaviour cloning on the demonstrations of `expert` (a planner whose every action the
policy's inputs determine: the BabyAI bot's depend on its memory of the episode), then
rounds of DAgger (Ross et al., 2011): the policy drives, the expert labels every state the
policy reaches, and the labels join the training set. Beside the action loss, a per-tile
loss teaches which view tiles hold the mission's target. Demonstrations are cheap, the
compounding errors of pure cloning are not. Training seeds are below `env.EVAL_SEEDS`;
no evaluation or labelled-fit episode uses one. The checkpoint is safetensors; the project
ships the one this script made (babyai/checkpoints/<level>.safetensors).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from assetbridge.client import HookedPolicy
from assetbridge.digitnav.policy import checkpoint_tensors
from assetbridge.digitnav.train import fit_supervised

from .env import ACTIONS, EVAL_SEEDS, LEVEL, encode_mission, make_env, quiet_reset, tiles
from .expert import expert_action, expert_demo, target_tiles
from .policy import HISTORY, BabyAINet, Observation, batch, load_net, policy
from .shifts import Corruption

CHECKPOINTS = Path(__file__).resolve().parent / "checkpoints"
TRAIN_SEEDS = 0  # training episodes use seeds from here up (below EVAL_SEEDS)
VALIDATION = 500  # layouts measuring each training phase (training range, never evaluated)


@dataclass
class Trajectory:
    """The views an agent saw (uint8 tiles), the actions it took, and the expert's label per step."""

    mission: np.ndarray
    views: list[np.ndarray] = field(default_factory=list)  # (49, 192) uint8 each
    taken: list[int] = field(default_factory=list)
    labels: list[int] = field(default_factory=list)
    targets: list[np.ndarray] = field(default_factory=list)  # (49,) bool per step: tiles holding a visible target


def uint8_tiles(view: np.ndarray) -> np.ndarray:
    return (tiles(view) * 255 + 0.5).astype(np.uint8)


def observation_at(traj: Trajectory, t: int) -> Observation:
    return Observation(
        view=torch.from_numpy(traj.views[t]).float() / 255,
        history=torch.tensor(traj.taken[max(0, t - HISTORY) : t], dtype=torch.long),
        mission=torch.from_numpy(traj.mission),
    )


def demos(level: str, seeds: range) -> list[Trajectory]:
    env = make_env(level)
    out: list[Trajectory] = []
    for seed in seeds:
        d = expert_demo(level, seed, env)
        t = Trajectory(encode_mission(d.mission))
        t.views = [uint8_tiles(v) for v in d.views]
        t.taken = d.actions.tolist()
        t.labels = d.actions.tolist()
        if d.target_tiles is None:  # the reactive expert's demos carry them (the bot's do not)
            raise ValueError(f"the demonstration of {level} seed {seed} has no target tiles")
        t.targets = list(d.target_tiles)
        out.append(t)
    return out


def rollouts(
    net: BabyAINet,
    level: str,
    seeds: Iterable[int],
    label: bool = False,
    corrupt: Corruption | None = None,
    rng_seed: int = 0,
    parallel: int = 64,
) -> tuple[list[Trajectory], list[bool], list[int]]:
    """The network drives `parallel` episodes at a time (batched forward, greedy actions).
    label: the reactive expert labels each state the network reaches. corrupt: a shift of the RGB view.
    Returns (trajectories, successes, episode lengths)."""
    seeds = list(seeds)
    trajectories: list[Trajectory] = []
    successes: list[bool] = []
    lengths: list[int] = []
    rng = np.random.default_rng(rng_seed)
    for lo in range(0, len(seeds), parallel):
        group = seeds[lo : lo + parallel]
        envs = [make_env(level) for _ in group]
        obs = [quiet_reset(e, s)[0] for e, s in zip(envs, group, strict=True)]
        trajs = [Trajectory(encode_mission(o["mission"])) for o in obs]
        alive = list(range(len(group)))
        done_success = [False] * len(group)
        while alive:
            for i in alive:
                view = obs[i]["image"] if corrupt is None else corrupt(obs[i]["image"], rng)
                trajs[i].views.append(uint8_tiles(view))
                if label:
                    trajs[i].labels.append(expert_action(envs[i], trajs[i].taken))
                    trajs[i].targets.append(target_tiles(envs[i]))
            with torch.no_grad():
                scores = net(*batch([observation_at(trajs[i], len(trajs[i].views) - 1) for i in alive]))
            actions = scores.argmax(1).tolist()
            still: list[int] = []
            for i, a in zip(alive, actions, strict=True):
                trajs[i].taken.append(a)
                obs[i], reward, terminated, truncated, _ = envs[i].step(a)
                if terminated or truncated:
                    done_success[i] = bool(reward > 0)
                else:
                    still.append(i)
            alive = still
        trajectories += trajs
        successes += done_success
        lengths += [len(t.taken) for t in trajs]
    return trajectories, successes, lengths


def _labelled(trajectories: list[Trajectory]) -> list[tuple[Trajectory, int]]:
    # a label outside ACTIONS (minigrid's `done`) is dropped; the expert never gives one
    return [(t, i) for t in trajectories for i, y in enumerate(t.labels) if y < len(ACTIONS)]


AUX_WEIGHT = 0.5  # the target-tile loss beside the action loss
TARGET_POS_WEIGHT = 10.0  # a target holds about one tile in 49


def fit(
    net: BabyAINet,
    samples: list[tuple[Trajectory, int]],
    epochs: int,
    lr: float,
    batch_size: int,
    rng: np.random.Generator,
    log: Callable[[str], object],
    tag: str,
) -> None:
    """Cross-entropy on the expert's actions plus AUX_WEIGHT x a per-tile binary loss on which
    tiles hold the mission's target (grounding the mission in the view is what the policy learns
    slowest from actions alone)."""

    def loss_of(chosen: list[tuple[Trajectory, int]]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        inputs = batch([observation_at(t, k) for t, k in chosen])
        targets = torch.tensor([t.labels[k] for t, k in chosen])
        tiles_true = torch.from_numpy(np.stack([t.targets[k] for t, k in chosen])).float()
        scores, tile_logits = net(*inputs, target_logits=True)
        loss = torch.nn.functional.cross_entropy(scores, targets)
        loss = loss + AUX_WEIGHT * torch.nn.functional.binary_cross_entropy_with_logits(
            tile_logits, tiles_true, pos_weight=torch.tensor(TARGET_POS_WEIGHT)
        )
        return loss, scores, targets

    fit_supervised(net, samples, loss_of, epochs, batch_size, lr, rng, log, "action accuracy", 0.15, f"{tag} ")
    net.eval()


def train(
    level: str = LEVEL,
    seed: int = 0,
    demo_episodes: int = 8000,
    dagger_rounds: int = 3,
    dagger_episodes: int = 2000,
    epochs: int = 6,
    dagger_epochs: int = 3,
    lr: float = 3e-3,
    batch_size: int = 128,
    log: Callable[[str], object] = print,
    on_phase: Callable[[BabyAINet, dict[str, Any]], object] | None = None,
) -> tuple[BabyAINet, dict[str, Any]]:
    """Behaviour cloning, then DAgger; returns the network and a training record.

    After cloning and after each round the policy is measured on `VALIDATION` fresh training-range
    layouts; the best of these phases is returned (a later round can be worse).
    on_phase(net, record), if given, runs after each phase (e.g. to save)."""
    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    data = demos(level, range(TRAIN_SEEDS, TRAIN_SEEDS + demo_episodes))
    log(
        f"{demo_episodes} expert demonstrations, {sum(len(t.taken) for t in data)} steps ({time.perf_counter() - start:.0f} s)"
    )
    net = BabyAINet()
    fit(net, _labelled(data), epochs, lr, batch_size, rng, log, "cloning")
    record: dict[str, Any] = {"level": level, "seed": seed, "demos": demo_episodes, "rounds": [], "validation": []}
    next_seed = TRAIN_SEEDS + demo_episodes
    best: dict[str, Any] = {}

    def validate(phase: str) -> None:
        nonlocal next_seed
        _, success, _ = rollouts(net, level, range(next_seed, next_seed + VALIDATION))
        next_seed += VALIDATION
        sr = 100 * float(np.mean(success))
        record["validation"].append({"phase": phase, "sr": sr})
        log(f"{phase}: validation SR {sr:.1f} on {VALIDATION} new training-range layouts")
        if not best or sr > best["sr"]:
            best.update(sr=sr, phase=phase, state={k: v.clone() for k, v in net.state_dict().items()})
        if on_phase:
            on_phase(net, record)

    validate("cloning")
    for r in range(dagger_rounds):
        seeds = range(next_seed, next_seed + dagger_episodes)
        next_seed += dagger_episodes
        new, success, _ = rollouts(net, level, seeds, label=True, rng_seed=seed + r)
        sr = 100 * float(np.mean(success))
        data += new
        log(
            f"DAgger round {r + 1}/{dagger_rounds}: the policy's SR while collecting {sr:.1f}; {len(_labelled(data))} labelled steps"
        )
        record["rounds"].append({"collect_sr": sr, "samples": len(_labelled(data))})
        fit(net, _labelled(data), dagger_epochs, lr / 2, batch_size, rng, log, f"round {r + 1}")
        validate(f"round {r + 1}")
    net.load_state_dict(best["state"])
    record["selected"] = best["phase"]
    log(f"kept the policy after {best['phase']} (validation SR {best['sr']:.1f})")
    record["seconds"] = time.perf_counter() - start
    return net, record


def clean_sr(net: BabyAINet, level: str, episodes: int = 500) -> float:
    _, success, _ = rollouts(net, level, range(EVAL_SEEDS, EVAL_SEEDS + episodes))
    return 100 * float(np.mean(success))


def checkpoint_path(level: str) -> Path:
    return CHECKPOINTS / f"{level}.safetensors"


def load_policy(level: str = LEVEL, asset: str = "prompt", path: Path | None = None) -> HookedPolicy:
    """The frozen policy from the shipped checkpoint, wrapped by HookedPolicy (each call its own copy)."""
    path = path or checkpoint_path(level)
    if not path.exists():
        raise FileNotFoundError(
            f"no BabyAI checkpoint at {path}; train one with python -m assetbridge.babyai.train --level {level}"
        )
    return policy(load_net(load_file(str(path))), asset)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="train the BabyAI-C policy by imitation of the expert, then DAgger")
    parser.add_argument("--level", default=LEVEL)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--demos", type=int, default=8000)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--dagger-episodes", type=int, default=1000)
    parser.add_argument("--epochs", type=int, default=6)
    parser.add_argument("--dagger-epochs", type=int, default=1)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    out = args.out or checkpoint_path(args.level)
    out.parent.mkdir(parents=True, exist_ok=True)
    partial = out.with_suffix(".partial.safetensors")

    def save_partial(net: BabyAINet, record: dict[str, Any]) -> None:  # a cut-off run keeps its last finished phase
        save_file(checkpoint_tensors(net), str(partial), metadata={"rounds": str(len(record["rounds"]))})

    net, record = train(
        args.level,
        args.seed,
        args.demos,
        args.rounds,
        args.dagger_episodes,
        args.epochs,
        args.dagger_epochs,
        on_phase=save_partial,
    )
    sr = clean_sr(net, args.level)
    save_file(
        checkpoint_tensors(net),
        str(out),
        metadata={
            "clean_sr": f"{sr:.1f}",
            "seconds": f"{record['seconds']:.0f}",
            "selected": record["selected"],
            "threads": str(args.threads),
        },
    )
    partial.unlink(missing_ok=True)
    print(f"clean SR {sr:.1f} on 500 evaluation seeds; trained in {record['seconds']:.0f} s; wrote {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

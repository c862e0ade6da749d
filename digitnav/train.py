"""Train the DigitNav-C v2 policy on clean houses by imitation of the expert path (seeded, CPU).

    python -m assetbridge.digitnav.train [--out PATH]

The checkpoint is a safetensors file. The project ships the one this script
made (digitnav/checkpoints/policy.safetensors); `load_policy()` reads it, or
trains and caches a new one when it is missing.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TypeVar

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from assetbridge.client import HookedPolicy

from .images import split_pools
from .policy import DigitNavNet, Observation, batch_inputs, checkpoint_tensors, load_net, observe, policy
from .world import VIEWS, Episode, training_episodes

SHIPPED = Path(__file__).resolve().parent / "checkpoints" / "policy.safetensors"


Sample = tuple[Observation, int]  # an observation and the right action there


def teacher_samples(episodes: Sequence[Episode]) -> list[Sample]:
    """One sample per step along each expert path: the observation and the right action."""
    samples: list[Sample] = []
    for ep in episodes:
        for t, node in enumerate(ep.path):
            samples.append((observe(ep, node, t, list(ep.path[: t + 1])), ep.right_action(t)))
    return samples


def collate(batch: Sequence[Sample]) -> tuple[tuple[torch.Tensor, ...], torch.Tensor, torch.Tensor]:
    """Padded tensors for DigitNavNet.forward (policy.batch_inputs), the candidate mask and the target row of each sample."""
    inputs = batch_inputs([o for o, _ in batch])
    h_max = inputs[2].shape[1]
    candidates = torch.zeros(len(batch), VIEWS + h_max + 1, dtype=torch.bool)
    targets = []
    for i, (o, action) in enumerate(batch):
        candidates[i, o.candidate_slots] = True
        candidates[i, -1] = True
        slots = o.candidate_slots.tolist()
        targets.append(slots[action] if action < len(slots) else VIEWS + h_max)
    return inputs, candidates, torch.tensor(targets)


def train(
    seed: int = 0,
    episodes: int = 6000,
    epochs: int = 8,
    batch_size: int = 128,
    lr: float = 2e-3,
    log: Callable[[str], object] = print,
) -> DigitNavNet:
    torch.manual_seed(seed)
    pools = split_pools(0)
    samples = teacher_samples(training_episodes(pools, episodes, seed))
    net = DigitNavNet()

    def loss_of(chosen: list[Sample]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        inputs, candidates, targets = collate(chosen)
        scores = net(*inputs).masked_fill(~candidates, float("-inf"))
        return torch.nn.functional.cross_entropy(scores, targets), scores, targets

    fit_supervised(net, samples, loss_of, epochs, batch_size, lr, np.random.default_rng(seed), log, "step accuracy")
    return net.eval()


T = TypeVar("T")  # a training sample


def fit_supervised(
    net: torch.nn.Module,
    samples: Sequence[T],
    loss_of: Callable[[list[T]], tuple[torch.Tensor, torch.Tensor, torch.Tensor]],
    epochs: int,
    batch_size: int,
    lr: float,
    rng: np.random.Generator,
    log: Callable[[str], object],
    what: str,
    pct_start: float = 0.3,
    tag: str = "",
) -> None:
    """Both benchmarks' policy training: AdamW under a one-cycle schedule over shuffled batches;
    loss_of(batch) gives (loss, scores, targets), and each epoch logs the accuracy of scores."""
    optimiser = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=0.01)
    steps = max(1, epochs * (len(samples) // batch_size))
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=lr, total_steps=steps, pct_start=pct_start)
    net.train()
    start = time.perf_counter()
    for epoch in range(epochs):
        order = rng.permutation(len(samples))
        correct = total = 0
        for i in range(len(samples) // batch_size):
            loss, scores, targets = loss_of([samples[j] for j in order[i * batch_size : (i + 1) * batch_size]])
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            correct += int((scores.argmax(1) == targets).sum())
            total += len(targets)
        took = time.perf_counter() - start
        log(f"{tag}epoch {epoch + 1}/{epochs}: {what} {correct / max(total, 1):.3f} ({took:.0f} s)")


def load_policy(path: Path | None = None, asset: str = "prompt") -> HookedPolicy:
    """The frozen policy from the shipped checkpoint (training and caching one if it is missing),
    wrapped by HookedPolicy; each call returns its own copy of the network."""
    path = path or SHIPPED
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file(checkpoint_tensors(train()), str(path))
    return policy(load_net(load_file(str(path))), asset)


def main() -> int:
    parser = argparse.ArgumentParser(description="train the DigitNav policy on clean houses")
    parser.add_argument("--out", type=Path, default=SHIPPED)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--episodes", type=int, default=6000)
    parser.add_argument("--epochs", type=int, default=8)
    args = parser.parse_args()
    torch.set_num_threads(2)
    net = train(args.seed, args.episodes, args.epochs)
    args.out.parent.mkdir(parents=True, exist_ok=True)
    save_file(checkpoint_tensors(net), str(args.out))
    print(f"wrote {args.out} ({args.out.stat().st_size / 1024:.0f} KB)")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Train the DigitNav policy on clean houses (seeded, about a minute on 2 CPU cores).

    python -m assetbridge.digitnav.train [--out PATH]

The checkpoint is a safetensors file. The project ships the one this script
made (digitnav/checkpoints/policy.safetensors); `load_policy()` reads it, or
trains and caches a new one when it is missing.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import numpy as np
import torch
from safetensors.numpy import load_file, save_file

from .images import split_pools
from .policy import DigitNavNet, DigitNavPolicy, checkpoint_tensors, load_net
from .world import MAX_INSTRUCTION, training_episodes

SHIPPED = Path(__file__).resolve().parent / "checkpoints" / "policy.safetensors"


def teacher_samples(episodes):
    """One sample per step along each expert path: (neighbour images, instruction, progress, target)."""
    samples = []
    for ep in episodes:
        house = ep.house
        for t, node in enumerate(ep.path):
            neighbours = house.adjacency[node]
            target = neighbours.index(ep.path[t + 1]) if t < len(ep.instruction) else len(neighbours)
            samples.append((house.rendered[neighbours], ep.instruction, t, target))
    return samples


def collate(batch):
    b = len(batch)
    n_max = max(len(s[0]) for s in batch)
    images = np.zeros((b, n_max, 8, 8), np.float32)
    instruction = np.zeros((b, MAX_INSTRUCTION), np.int64)
    text_mask = np.zeros((b, MAX_INSTRUCTION), bool)
    counts, progress, targets = [], [], []
    for i, (imgs, instr, t, target) in enumerate(batch):
        images[i, : len(imgs)] = imgs
        instruction[i, : len(instr)] = instr
        text_mask[i, : len(instr)] = True
        counts.append(len(imgs))
        progress.append(min(t, MAX_INSTRUCTION))
        # STOP is the last column after padding
        targets.append(target if target < len(imgs) else n_max)
    as_long = lambda x: torch.tensor(x, dtype=torch.long)  # noqa: E731
    return (
        torch.from_numpy(images),
        as_long(counts),
        torch.from_numpy(instruction),
        as_long(progress),
        torch.from_numpy(text_mask),
        as_long(targets),
    )


def train(
    seed: int = 0, episodes: int = 6000, epochs: int = 8, batch_size: int = 128, lr: float = 2e-3, log=print
) -> DigitNavNet:
    torch.manual_seed(seed)
    pools = split_pools(0)
    samples = teacher_samples(training_episodes(pools, episodes, seed))
    net = DigitNavNet()
    optimiser = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=0.01)
    steps = epochs * (len(samples) // batch_size)
    schedule = torch.optim.lr_scheduler.OneCycleLR(optimiser, max_lr=lr, total_steps=steps)
    rng = np.random.default_rng(seed)
    start = time.perf_counter()
    for epoch in range(epochs):
        order = rng.permutation(len(samples))
        correct = total = 0
        for i in range(len(samples) // batch_size):
            images, counts, instruction, progress, mask, targets = collate(
                [samples[j] for j in order[i * batch_size : (i + 1) * batch_size]]
            )
            logits = net.forward_batch(images, counts, instruction, progress, mask)
            loss = torch.nn.functional.cross_entropy(logits, targets)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            schedule.step()
            correct += int((logits.argmax(1) == targets).sum())
            total += len(targets)
        log(f"epoch {epoch + 1}/{epochs}: step accuracy {correct / total:.3f} ({time.perf_counter() - start:.0f} s)")
    return net.eval()


def load_policy(path: Path | None = None) -> DigitNavPolicy:
    """The frozen policy from the shipped checkpoint (training and caching one if it is missing)."""
    path = path or SHIPPED
    if not path.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file(checkpoint_tensors(train()), str(path))
    return DigitNavPolicy(load_net(load_file(str(path))))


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

"""A small real torch policy for the client tests: candidate tokens and an instruction
token fused by M stock nn.TransformerEncoderLayer modules, then a candidate head.
It knows nothing about prompts; HookedPolicy plugs it in."""

from __future__ import annotations

from typing import Any

import torch
from torch import nn

from assetbridge.client import HookedPolicy

DIM, LAYERS, FEATURES = 16, 3, 10


class FusionNet(nn.Module):
    def __init__(self, dim: int = DIM, layers: int = LAYERS, features: int = FEATURES, seed: int = 0) -> None:
        super().__init__()
        torch.manual_seed(seed)
        self.visual = nn.Linear(features, dim)
        self.instruction = nn.Linear(features, dim)
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(dim, nhead=2, dim_feedforward=2 * dim, dropout=0.0, batch_first=True)
            for _ in range(layers)
        )
        self.head = nn.Linear(dim, 1)

    def forward(self, candidates: torch.Tensor, instruction: torch.Tensor) -> torch.Tensor:
        """candidates: (N, F), instruction: (F,) -> logits (N,)."""
        x = torch.cat([self.instruction(instruction)[None], self.visual(candidates)])[None]  # (1, 1+N, C)
        for layer in self.layers:
            x = layer(x)
        return self.head(x[0, 1:]).squeeze(-1)


def observation(seed: int, n: int = 5, shift: float = 0.0, scale: float = 1.0) -> dict:
    g = torch.Generator().manual_seed(seed)
    return {
        "candidates": torch.randn(n, FEATURES, generator=g) * scale + shift,
        "instruction": torch.randn(FEATURES, generator=g),
    }


def hooked(net: FusionNet, **options: Any) -> HookedPolicy:
    """The tiny net as a Policy; options: more of HookedPolicy's arguments (asset=, embed="visual", ...)."""
    last = f"layers.{len(net.layers) - 1}"
    return HookedPolicy(
        net,
        run=lambda model, obs: model(obs["candidates"], obs["instruction"]),
        logits=lambda output, obs: output,
        inject="layers.0",
        watch=[f"layers.{i}" for i in range(len(net.layers))],
        strip=last,
        # CPU indices, as a robot's own code makes them (the client moves them to the policy's device)
        candidate_rows=lambda obs: torch.arange(1, 1 + obs["candidates"].shape[0], device="cpu"),
        dim=net.visual.out_features,
        **options,
    )


def frozen_policy(seed: int = 0, dtype=torch.float64) -> tuple[FusionNet, HookedPolicy]:
    net = FusionNet(seed=seed).to(dtype).eval()
    for p in net.parameters():
        p.requires_grad_(False)
    return net, hooked(net)


def cast(obs: dict, dtype=torch.float64) -> dict:
    return {k: v.to(dtype) for k, v in obs.items()}

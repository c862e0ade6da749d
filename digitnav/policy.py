"""The DigitNav policy: a visual encoder, an instruction embedding, M = 4 fusion layers, a candidate head.

Token sequence per step: [progress, digit_1..digit_K] (instruction) then the
candidates [neighbour_1..neighbour_n, STOP]; a prompt (L, C), when given, is
appended at the end before the first fusion layer and never reaches the head.
The policy implements assetbridge.client.Policy natively: it returns the
candidate rows of every fusion layer, routed so the logits depend on them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from assetbridge.client.policy import PolicyOutput

from .world import MAX_INSTRUCTION, Episode


@dataclass
class Observation:
    """What the agent sees at one step. images: (n, 8, 8) of the neighbours, rendered by the house's domain."""

    images: torch.Tensor
    instruction: torch.Tensor  # (K,) digits
    progress: int  # moves made so far
    token_map: tuple[torch.Tensor, torch.Tensor] | None = None  # camera: v -> v @ A + b

    @property
    def candidates(self) -> int:
        return self.images.shape[0] + 1


def observe(episode: Episode, node: int, moves: int) -> Observation:
    house = episode.house
    images = torch.from_numpy(house.rendered[house.adjacency[node]])
    token_map = house.domain.token_map(DIM)
    return Observation(
        images=images,
        instruction=torch.tensor(episode.instruction, dtype=torch.long),
        progress=min(moves, MAX_INSTRUCTION),
        token_map=None if token_map is None else (torch.from_numpy(token_map[0]), torch.from_numpy(token_map[1])),
    )


DIM, LAYERS, HEADS = 64, 4, 4


class DigitNavNet(nn.Module):
    def __init__(self, dim: int = DIM, layers: int = LAYERS, heads: int = HEADS) -> None:
        super().__init__()
        self.visual = nn.Sequential(nn.Flatten(), nn.Linear(64, 128), nn.GELU(), nn.Linear(128, dim), nn.LayerNorm(dim))
        self.digit = nn.Embedding(10, dim)
        self.slot = nn.Embedding(MAX_INSTRUCTION, dim)
        self.progress = nn.Embedding(MAX_INSTRUCTION + 1, dim)
        self.kind = nn.Embedding(3, dim)  # instruction, neighbour, stop
        self.stop = nn.Parameter(torch.zeros(dim))
        self.layers = nn.ModuleList(
            nn.TransformerEncoderLayer(dim, heads, 2 * dim, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(layers)
        )
        self.head = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 1))

    def visual_tokens(self, images: torch.Tensor, token_map=None) -> torch.Tensor:
        v = self.visual(images)
        if token_map is not None:
            v = v @ token_map[0] + token_map[1]
        return v

    def text_tokens(self, instruction: torch.Tensor, progress: torch.Tensor) -> torch.Tensor:
        """(B, 1 + K, C) for instruction (B, K) and progress (B,)."""
        k = instruction.shape[-1]
        words = self.digit(instruction) + self.slot(torch.arange(k)) + self.kind.weight[0]
        return torch.cat([(self.progress(progress) + self.kind.weight[0])[:, None], words], dim=1)

    def forward_batch(self, images, counts, instruction, progress, text_mask):
        """Training forward on padded batches. images: (B, n_max, 8, 8); counts: (B,) neighbours;
        instruction (B, K) with text_mask (B, K) True where real. Returns logits (B, n_max + 1), -inf on padding."""
        b, n_max = images.shape[:2]
        v = self.visual(images.reshape(b * n_max, 8, 8)).reshape(b, n_max, -1) + self.kind.weight[1]
        stop = (self.stop + self.kind.weight[2]).expand(b, 1, -1)
        x = torch.cat([self.text_tokens(instruction, progress), v, stop], dim=1)
        cand_valid = torch.arange(n_max)[None] < counts[:, None]
        valid = torch.cat(
            [torch.ones(b, 1, dtype=torch.bool), text_mask, cand_valid, torch.ones(b, 1, dtype=torch.bool)], 1
        )
        for layer in self.layers:
            x = layer(x, src_key_padding_mask=~valid)
        logits = self.head(x[:, 1 + instruction.shape[1] :]).squeeze(-1)
        return logits.masked_fill(~torch.cat([cand_valid, torch.ones(b, 1, dtype=torch.bool)], 1), float("-inf"))


class DigitNavPolicy:
    """The frozen DigitNav network as an assetbridge Policy."""

    num_layers = LAYERS
    dim = DIM

    def __init__(self, net: DigitNavNet) -> None:
        self.net = net.eval()
        for p in self.net.parameters():
            p.requires_grad_(False)

    def __call__(self, observation: Observation, prompt: torch.Tensor | None = None) -> PolicyOutput:
        net = self.net
        v = net.visual_tokens(observation.images, observation.token_map) + net.kind.weight[1]
        cands = torch.cat([v, (net.stop + net.kind.weight[2])[None]])
        text = net.text_tokens(observation.instruction[None], torch.tensor([observation.progress]))[0]
        start, n = text.shape[0], cands.shape[0]
        parts = [text, cands] if prompt is None else [text, cands, prompt.to(v.dtype)]
        x = torch.cat(parts)[None]
        layers = []
        for layer in net.layers:
            x = layer(x)
            tokens = x[0, start : start + n]
            if torch.is_grad_enabled() and not tokens.requires_grad:
                tokens = tokens.detach().requires_grad_(True)  # frozen net, plain inputs: start the graph here
            layers.append(tokens)
            x = torch.cat([x[:, :start], tokens[None], x[:, start + n :]], dim=1)
        logits = net.head(layers[-1]).squeeze(-1)
        return PolicyOutput(logits, layers)


def checkpoint_tensors(net: DigitNavNet) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in net.state_dict().items()}


def load_net(tensors: dict[str, np.ndarray]) -> DigitNavNet:
    net = DigitNavNet()
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in tensors.items()})
    return net.eval()

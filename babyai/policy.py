"""The BabyAI-C policy: an ordinary nn.Module shaped like DUET's fusion, wrapped by HookedPolicy.

Per step the fused sequence holds the 49 tile tokens of the egocentric view (a patch
embedding of each 8 x 8 RGB tile plus its position), then HISTORY memory tokens (the
agent's last actions, each with its age; an episode's first steps see "none"), then
one query token per action. The mission is encoded separately (word embeddings and
one self-attention layer) and reaches the tokens twice: a FiLM modulation of every tile
token (grounding "purple box" is a per-tile question) and cross-attention in each of the
M = 4 fusion layers (nn.TransformerDecoderLayer, as DigitNav-C v2). The head scores the
action tokens; they are the candidates.

`policy()` wraps the network as a user wraps DUET (docs/duet.md): the prompt is appended
to the input of the first fusion layer and stripped after the last; the statistics pool
over the 49 fused tile tokens. Its embed point is the patch embedding's output (before the
mission's FiLM): an input_map asset, and an aligning agent's moments, act there.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from assetbridge.client import HookedPolicy
from assetbridge.digitnav.policy import frozen_fusion_policy, load_weights

from .env import ACTIONS, MAX_MISSION, TILE, VIEW, VOCAB

DIM, LAYERS, HEADS = 64, 4, 4
TILES = VIEW * VIEW
HISTORY = 4  # memory tokens: the last actions taken
PIXELS = TILE * TILE * 3


@dataclass
class Observation:
    """What the agent sees at one step (tensors without a batch dimension)."""

    view: torch.Tensor  # (49, 192) tiles of the current view, as the domain renders it
    history: torch.Tensor  # (H,) long: the last actions taken, oldest first, 0 <= H <= HISTORY
    mission: torch.Tensor  # (K,) long word ids

    @property
    def rows(self) -> int:
        return TILES + HISTORY + len(ACTIONS)


class BabyAINet(nn.Module):
    """Batched forward: view (B, 49, 192), history (B, HISTORY) action ids (len(ACTIONS) = none),
    mission (B, K) word ids with mission_valid (B, K). Returns one score per action (B, A), and with
    target_logits=True also a (B, 49) logit per tile of holding the mission's target (training)."""

    def __init__(self, dim: int = DIM, layers: int = LAYERS, heads: int = HEADS) -> None:
        super().__init__()
        self.patch = nn.Sequential(nn.Linear(PIXELS, 128), nn.GELU(), nn.Linear(128, dim), nn.LayerNorm(dim))
        self.position = nn.Parameter(torch.zeros(TILES, dim))
        self.word = nn.Embedding(len(VOCAB), dim, padding_idx=0)
        self.word_position = nn.Parameter(torch.zeros(MAX_MISSION, dim))
        self.text = nn.TransformerEncoderLayer(dim, heads, 2 * dim, dropout=0.0, batch_first=True, norm_first=True)
        self.film = nn.Linear(dim, 2 * dim)
        self.action = nn.Embedding(len(ACTIONS) + 1, dim)  # the last index: no action yet
        self.age = nn.Embedding(HISTORY, dim)
        self.query = nn.Parameter(torch.randn(len(ACTIONS), dim) * 0.02)
        self.fusion = nn.ModuleList(
            nn.TransformerDecoderLayer(dim, heads, 2 * dim, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(layers)
        )
        self.head = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 1))
        # Training only: which fused tile tokens hold the mission's target (an auxiliary loss that
        # grounds the mission in the view); the policy's actions never read it.
        self.target = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 1))
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(
        self,
        view: torch.Tensor,
        history: torch.Tensor,
        mission: torch.Tensor,
        mission_valid: torch.Tensor,
        target_logits: bool = False,
    ) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """The action scores (B, len(ACTIONS)); with target_logits, also the tile tokens' target logits (B, TILES)."""
        b = view.shape[0]
        words = self.word(mission) + self.word_position[: mission.shape[1]]
        text = self.text(words, src_key_padding_mask=~mission_valid)
        weights = mission_valid.to(text.dtype)[..., None]
        pooled = (text * weights).sum(1) / weights.sum(1).clamp(min=1)
        gamma, beta = self.film(pooled).chunk(2, dim=-1)
        tiles = self.patch(view) + self.position
        tiles = tiles * (1 + gamma[:, None]) + beta[:, None]
        memory = self.action(history) + self.age.weight.flip(0)
        x = torch.cat([tiles, memory, self.query.expand(b, -1, -1)], dim=1)
        for layer in self.fusion:
            x = layer(x, text, memory_key_padding_mask=~mission_valid)
        scores = self.head(x[:, -len(ACTIONS) :]).squeeze(-1)
        if target_logits:
            return scores, self.target(x[:, :TILES]).squeeze(-1)
        return scores


def batch(observations: list[Observation]) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Padded inputs for BabyAINet.forward; history right-aligned (the latest action last)."""
    b = len(observations)
    k = max(int(o.mission.shape[0]) for o in observations)
    where = observations[0].view.device  # the observations' own (the CPU, as the environment gives them)
    history = torch.full((b, HISTORY), len(ACTIONS), dtype=torch.long, device=where)
    mission = torch.zeros(b, k, dtype=torch.long, device=where)
    for i, o in enumerate(observations):
        h = int(o.history.shape[0])
        if h:
            history[i, HISTORY - h :] = o.history
        mission[i, : o.mission.shape[0]] = o.mission
    view = torch.stack([o.view for o in observations])
    return view, history, mission, mission != 0


def _run(net: BabyAINet, o: Observation) -> torch.Tensor:
    """One observation (made on the CPU, as the environment gives it) through the network, on the
    network's device and in its dtype."""
    return _run_batch(net, [o])


def _run_batch(net: BabyAINet, observations: Sequence[Observation]) -> torch.Tensor:
    """Observations through the network in one padded forward: scores (B, len(ACTIONS))."""
    device, dtype = net.query.device, net.query.dtype
    view, history, mission, valid = batch(list(observations))
    return net(view.to(device=device, dtype=dtype), history.to(device), mission.to(device), valid.to(device))


ACTION_ROWS = torch.arange(TILES + HISTORY, TILES + HISTORY + len(ACTIONS))
TILE_ROWS = torch.arange(TILES)


def policy(net: BabyAINet, asset: str = "prompt") -> HookedPolicy:
    """The frozen network as an assetbridge Policy, through the public adapter. The head reads the
    last three rows of the last fusion layer, after the prompt rows are dropped: the original rows only."""
    return frozen_fusion_policy(
        net,
        LAYERS,
        run=_run,
        logits=lambda scores, o: scores[0],
        candidate_rows=lambda o: ACTION_ROWS,
        stat_rows=lambda o: TILE_ROWS,
        dim=DIM,
        asset=asset,
        run_batch=_run_batch,
        batch_logits=lambda scores, observations: list(scores),
        batch_rows=lambda observations: TILE_ROWS,  # a batch's rows are laid out as one observation's
        batch_stat_rows=lambda observations: [TILE_ROWS] * len(observations),
        embed="patch",  # the tile embeddings, before the mission's FiLM and the positions: where a view shift enters
    )


def load_net(tensors: dict[str, np.ndarray]) -> BabyAINet:
    return load_weights(BabyAINet(), tensors)

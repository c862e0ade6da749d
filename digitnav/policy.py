"""The DigitNav-C v2 policy: an ordinary nn.Module shaped like DUET, wrapped by HookedPolicy.

Per step the fused sequence holds the visual tokens of one kind: the panorama's
VIEWS views (navigable neighbours and distractors) and the graph nodes visited
so far (DUET's global map), then a STOP token. The instruction (digits and a
progress token) is encoded separately and cross-attended in each of the M = 4
fusion layers (nn.TransformerDecoderLayer: self-attention over the visual
tokens, cross-attention to the text, MLP). The head scores every row; the
candidates are the navigable views and STOP.

`policy()` wraps the network exactly as a user wraps DUET (docs/duet.md): the
prompt is appended to the input of the first fusion layer and stripped after
the last; the statistics pool over every visual row (views and graph nodes),
STOP excluded.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

import numpy as np
import torch
from torch import nn

from assetbridge.client import HookedPolicy

from .world import MAX_INSTRUCTION, VIEWS, Episode

DIM, LAYERS, HEADS = 64, 4, 4
Net = TypeVar("Net", bound=nn.Module)
MAX_HISTORY = MAX_INSTRUCTION + 4  # graph nodes kept (a wandering agent may exceed the path)


@dataclass
class Observation:
    """What the agent sees at one step (batch size 1 tensors)."""

    views: torch.Tensor  # (VIEWS, 8, 8) panorama images, as the domain renders them
    navigable: torch.Tensor  # (VIEWS,) bool
    candidate_slots: torch.Tensor  # (n,) long: the view slot of each neighbour, in adjacency order
    history: torch.Tensor  # (H, 8, 8) images of the visited nodes, oldest first, H >= 1
    instruction: torch.Tensor  # (K,) digits
    progress: int  # moves made so far (capped)
    token_map: tuple[torch.Tensor, torch.Tensor] | None = None  # camera: v -> v @ A + b

    @property
    def candidates(self) -> int:
        return int(self.candidate_slots.shape[0]) + 1

    @property
    def rows(self) -> int:
        """Visual rows before STOP."""
        return VIEWS + int(self.history.shape[0])


def observe(episode: Episode, node: int, moves: int, visited: list[int] | None = None) -> Observation:
    house = episode.house
    slots = house.panoramas[node]
    position = {int(r): i for i, r in enumerate(slots)}
    history = (visited or [node])[-MAX_HISTORY:]
    token_map = house.domain.token_map(DIM)
    return Observation(
        views=torch.from_numpy(house.rendered[slots]),
        navigable=torch.tensor([int(r) < house.size and int(r) in house.adjacency[node] for r in slots]),
        candidate_slots=torch.tensor([position[v] for v in house.adjacency[node]], dtype=torch.long),
        history=torch.from_numpy(house.rendered[history]),
        instruction=torch.tensor(episode.instruction, dtype=torch.long),
        progress=min(moves, MAX_INSTRUCTION),
        token_map=None if token_map is None else (torch.from_numpy(token_map[0]), torch.from_numpy(token_map[1])),
    )


class DigitNavNet(nn.Module):
    """Batched forward: views (B, V, 8, 8), navigable (B, V), history (B, H, 8, 8) with
    history_valid (B, H), instruction (B, K) with text_valid (B, K), progress (B,).
    Returns one score per row (B, V + H + 1), STOP last."""

    def __init__(self, dim: int = DIM, layers: int = LAYERS, heads: int = HEADS) -> None:
        super().__init__()
        self.visual = nn.Sequential(nn.Flatten(), nn.Linear(64, 128), nn.GELU(), nn.Linear(128, dim), nn.LayerNorm(dim))
        self.digit = nn.Embedding(10, dim)
        self.slot = nn.Embedding(MAX_INSTRUCTION, dim)
        self.progress = nn.Embedding(MAX_INSTRUCTION + 1, dim)
        self.kind = nn.Embedding(4, dim)  # view not navigable, view navigable, graph node, stop
        self.order = nn.Embedding(MAX_HISTORY, dim)  # graph node age (0 = current node)
        self.stop = nn.Parameter(torch.zeros(dim))
        self.fusion = nn.ModuleList(
            nn.TransformerDecoderLayer(dim, heads, 2 * dim, dropout=0.0, batch_first=True, norm_first=True)
            for _ in range(layers)
        )
        self.head = nn.Sequential(nn.LayerNorm(dim), nn.Linear(dim, 1))
        # No parameters: the point where the images' tokens leave the camera, before anything reads the
        # instruction (HookedPolicy's embed point; an input_map asset acts on its output).
        self.embedded = nn.Identity()

    def encode(self, images: torch.Tensor, token_map: tuple[torch.Tensor, torch.Tensor] | None = None) -> torch.Tensor:
        """(..., 8, 8) -> (..., C), the camera's token map applied when given."""
        shape = images.shape[:-2]
        v = self.visual(images.reshape(-1, 8, 8)).reshape(*shape, -1)
        if token_map is not None:
            v = v @ token_map[0] + token_map[1]
        return self.embedded(v)

    def forward(
        self,
        views: torch.Tensor,
        navigable: torch.Tensor,
        history: torch.Tensor,
        instruction: torch.Tensor,
        progress: torch.Tensor,
        history_valid: torch.Tensor | None = None,
        text_valid: torch.Tensor | None = None,
        token_map: tuple[torch.Tensor, torch.Tensor] | None = None,
    ) -> torch.Tensor:
        b, h, device = views.shape[0], history.shape[1], views.device
        v = self.encode(views, token_map) + self.kind(navigable.long())
        age = torch.arange(h - 1, -1, -1, device=device).clamp(max=MAX_HISTORY - 1)
        g = self.encode(history, token_map) + self.kind.weight[2] + self.order(age)
        stop = (self.stop + self.kind.weight[3]).expand(b, 1, -1)
        x = torch.cat([v, g, stop], dim=1)
        k = instruction.shape[1]
        words = self.digit(instruction) + self.slot(torch.arange(k, device=device))
        text = torch.cat([self.progress(progress)[:, None], words], dim=1)
        pad = None
        if history_valid is not None:
            ones = torch.ones(b, views.shape[1], dtype=torch.bool, device=device)
            pad = ~torch.cat([ones, history_valid, torch.ones(b, 1, dtype=torch.bool, device=device)], 1)
        if text_valid is None:
            text_pad = None
        else:
            text_pad = ~torch.cat([torch.ones(b, 1, dtype=torch.bool, device=device), text_valid], 1)
        for layer in self.fusion:
            x = layer(x, text, tgt_key_padding_mask=pad, memory_key_padding_mask=text_pad)
            if pad is not None and x.shape[1] > pad.shape[1]:  # rows a hook appended (a prompt's) are never padding
                pad = torch.cat([pad, pad.new_zeros(b, x.shape[1] - pad.shape[1])], 1)
        return self.head(x).squeeze(-1)


def _run(net: DigitNavNet, o: Observation) -> torch.Tensor:
    """One observation (made on the CPU, as a robot's sensors give it) through the network, on the
    network's device and in its dtype."""
    device, dtype = net.stop.device, net.stop.dtype
    token_map = None if o.token_map is None else (o.token_map[0].to(device, dtype), o.token_map[1].to(device, dtype))
    return net(
        o.views[None].to(device=device, dtype=dtype),
        o.navigable[None].to(device),
        o.history[None].to(device=device, dtype=dtype),
        o.instruction[None].to(device),
        torch.tensor([o.progress], device=device),
        token_map=token_map,
    )


def batch_inputs(observations: Sequence[Observation]) -> tuple[torch.Tensor, ...]:
    """Padded inputs for DigitNavNet.forward: (views, navigable, history, instruction, progress,
    history_valid, text_valid), history right-aligned (the current node is always last, with age 0, as
    in one observation's forward) and the instruction left-aligned; on the observations' device."""
    b = len(observations)
    h_max = max(o.history.shape[0] for o in observations)
    k_max = max(o.instruction.shape[0] for o in observations)
    where = observations[0].views.device
    history = torch.zeros(b, h_max, 8, 8, device=where)
    history_valid = torch.zeros(b, h_max, dtype=torch.bool, device=where)
    instruction = torch.zeros(b, k_max, dtype=torch.long, device=where)
    text_valid = torch.zeros(b, k_max, dtype=torch.bool, device=where)
    for i, o in enumerate(observations):
        h, k = o.history.shape[0], o.instruction.shape[0]
        history[i, h_max - h :] = o.history
        history_valid[i, h_max - h :] = True
        instruction[i, :k], text_valid[i, :k] = o.instruction, True
    views = torch.stack([o.views for o in observations])
    navigable = torch.stack([o.navigable for o in observations])
    progress = torch.tensor([o.progress for o in observations], device=where)
    return views, navigable, history, instruction, progress, history_valid, text_valid


def _run_batch(net: DigitNavNet, observations: Sequence[Observation]) -> torch.Tensor:
    """Several observations through the network in one padded forward, each with its own camera (token
    map; an observation without one takes the identity, exactly): scores (B, VIEWS + H + 1), STOP last."""
    device, dtype = net.stop.device, net.stop.dtype
    views, navigable, history, instruction, progress, history_valid, text_valid = batch_inputs(observations)
    token_map = None
    if any(o.token_map is not None for o in observations):
        eye, zero = torch.eye(DIM, device=device, dtype=dtype), torch.zeros(DIM, device=device, dtype=dtype)
        maps = [
            (eye, zero) if o.token_map is None else (o.token_map[0].to(device, dtype), o.token_map[1].to(device, dtype))
            for o in observations
        ]
        token_map = (torch.stack([m for m, _ in maps]), torch.stack([s for _, s in maps])[:, None])
    # a mask only where some row is padding: one that masks nothing changes no score, and costs each of
    # the fusion layers' attentions a third of their time (a pair of one observation has none)
    return net(
        views.to(device=device, dtype=dtype),
        navigable.to(device),
        history.to(device=device, dtype=dtype),
        instruction.to(device),
        progress.to(device),
        None if bool(history_valid.all()) else history_valid.to(device),
        None if bool(text_valid.all()) else text_valid.to(device),
        token_map=token_map,
    )


def _batch_logits(scores: torch.Tensor, observations: Sequence[Observation]) -> list[torch.Tensor]:
    stop = scores.shape[1] - 1
    return [
        scores[i].index_select(
            0, torch.cat([o.candidate_slots, torch.tensor([stop], device=o.candidate_slots.device)]).to(scores.device)
        )
        for i, o in enumerate(observations)
    ]


def _batch_rows(observations: Sequence[Observation]) -> torch.Tensor:
    """Every visual row of the padded batch (STOP, the last, excluded): those of each observation, and padding."""
    rows = VIEWS + max(int(o.history.shape[0]) for o in observations)
    return torch.arange(rows, device=observations[0].candidate_slots.device)


def _batch_stat_rows(observations: Sequence[Observation]) -> list[torch.Tensor]:
    """Each observation's visual rows (its views, then its history) where the padded batch holds them:
    the views first, the history right-aligned after them (STOP, excluded, is after both)."""
    h_max = max(int(o.history.shape[0]) for o in observations)
    where = observations[0].candidate_slots.device
    views = torch.arange(VIEWS, device=where)
    return [
        torch.cat(
            [views, VIEWS + h_max - int(o.history.shape[0]) + torch.arange(int(o.history.shape[0]), device=where)]
        )
        for o in observations
    ]


def _extend_pad(args: tuple[Any, ...], kwargs: dict[str, Any], length: int) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """A prompt's rows, appended at the first fusion layer, are attended to: a batch's padding mask grows
    by that many valid rows (one observation's forward has no mask; DigitNavNet grows it for later layers)."""
    pad = kwargs.get("tgt_key_padding_mask")
    if pad is not None:
        kwargs = {**kwargs, "tgt_key_padding_mask": torch.cat([pad, pad.new_zeros(pad.shape[0], length)], 1)}
    return args, kwargs


def _mask_prompt(
    args: tuple[Any, ...], kwargs: dict[str, Any], length: int, prompted: torch.Tensor
) -> tuple[tuple[Any, ...], dict[str, Any]]:
    """Before each fusion layer of a paired forward: the prompt's rows (the last `length`) are padding
    for the batch items that act without it, so no other row attends to them."""
    pad = kwargs.get("tgt_key_padding_mask")
    x = args[0] if args else kwargs["tgt"]
    pad = x.new_zeros(x.shape[:2], dtype=torch.bool) if pad is None else pad.clone()
    pad[:, -length:] = ~prompted[:, None]
    return args, {**kwargs, "tgt_key_padding_mask": pad}


def candidate_rows(o: Observation) -> torch.Tensor:
    return torch.cat([o.candidate_slots, torch.tensor([o.rows], device=o.candidate_slots.device)])


def policy(net: DigitNavNet, asset: str = "prompt") -> HookedPolicy:
    """The frozen network as an assetbridge Policy, through the public adapter.
    asset "prompt" (the paper) or "token_map" (a map of the visual tokens before fusion)."""
    return frozen_fusion_policy(
        net,
        LAYERS,
        run=_run,
        logits=lambda scores, o: scores[0].index_select(0, candidate_rows(o).to(scores.device)),
        candidate_rows=candidate_rows,
        stat_rows=lambda o: torch.arange(o.rows + 1, device=o.candidate_slots.device),
        # STOP: a constant token, no information
        exclude_rows=lambda o: torch.tensor([o.rows], device=o.candidate_slots.device),
        dim=DIM,
        asset=asset,
        extend=_extend_pad,
        run_batch=_run_batch,
        batch_logits=_batch_logits,
        batch_rows=_batch_rows,
        batch_stat_rows=_batch_stat_rows,
        mask_prompt=_mask_prompt,
        embed="embedded",  # every image's token as the camera gives it, before fusion with the instruction
    )


def frozen_fusion_policy(net: nn.Module, layers: int, **hooks: Any) -> HookedPolicy:
    """A network whose tokens pass through `fusion.0` ... `fusion.{layers - 1}` (this package's and
    BabyAI's), frozen, as an assetbridge Policy: the asset acts at the first fusion layer, every layer's
    statistics are read, and the prompt rows are dropped after the last; hooks: the rest of
    HookedPolicy's arguments. Tent adapts the network's LayerNorms (policy.model.fusion)."""
    net.eval()
    for p in net.parameters():
        p.requires_grad_(False)
    watch = [f"fusion.{i}" for i in range(layers)]
    return HookedPolicy(net, inject=watch[0], watch=watch, strip=watch[-1], **hooks)


def checkpoint_tensors(net: nn.Module) -> dict[str, np.ndarray]:
    return {k: v.detach().cpu().numpy() for k, v in net.state_dict().items()}


def load_weights(net: Net, tensors: dict[str, np.ndarray]) -> Net:
    """net with the checkpoint's tensors, in eval mode."""
    net.load_state_dict({k: torch.from_numpy(np.array(v)) for k, v in tensors.items()})
    return net.eval()


def load_net(tensors: dict[str, np.ndarray]) -> DigitNavNet:
    return load_weights(DigitNavNet(), tensors)

"""The adaptation pieces of IDEA, one function per step of SPEC's loop.

feature_stats      mean and std of one layer's candidate tokens
discrepancy        sum_l alpha_l (||mu_S - mu_l|| + ||sigma_S - sigma_l||)
fisher_traces      Tr F_l = E_{a~pi} ||d log pi(a) / d Z_l||^2 per layer
update_alpha       the EMA of the normalised traces
optimise_prompt    AdamW on the discrepancy, warm-started from the bridge
entropy            the uncertainty u of an asset
source_stats       Gamma_S per layer, pooled over source trajectories
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from .policy import Policy

EPS = 1e-6
FisherMode = Literal["exact", "sampled", "argmax"]


def feature_stats(tokens, eps: float = EPS):
    """(mean, std) over the rows of tokens (N, C): std = sqrt(unbiased var + eps).

    Works on torch tensors (differentiably) and numpy arrays. N < 2 has no variance.
    """
    if tokens.shape[0] < 2:
        raise ValueError(f"statistics need at least 2 candidate tokens, got {tokens.shape[0]}")
    if isinstance(tokens, torch.Tensor):
        return tokens.mean(dim=0), torch.sqrt(tokens.var(dim=0, unbiased=True) + eps)
    tokens = np.asarray(tokens, dtype=np.float64)
    return tokens.mean(axis=0), np.sqrt(tokens.var(axis=0, ddof=1) + eps)


def stats_vector(tokens) -> np.ndarray:
    """[mean; std] (2C,) float32 of tokens (N, C), detached."""
    if isinstance(tokens, torch.Tensor):
        tokens = tokens.detach()
    mean, std = feature_stats(tokens)
    if isinstance(mean, torch.Tensor):
        mean, std = mean.cpu().numpy(), std.cpu().numpy()
    return np.concatenate([mean, std]).astype(np.float32)


def layer_discrepancies(layers: Sequence[torch.Tensor], source: torch.Tensor) -> torch.Tensor:
    """d^(l) = ||mu_S - mu_l|| + ||sigma_S - sigma_l|| for each layer; source: (M, 2C). Returns (M,)."""
    dim = source.shape[1] // 2
    out = []
    for tokens, row in zip(layers, source, strict=True):
        mean, std = feature_stats(tokens)
        out.append(torch.linalg.vector_norm(row[:dim] - mean) + torch.linalg.vector_norm(row[dim:] - std))
    return torch.stack(out)


def discrepancy(layers: Sequence[torch.Tensor], source: torch.Tensor, alpha: torch.Tensor) -> torch.Tensor:
    """sum_l alpha_l d^(l) (a scalar tensor, differentiable)."""
    return torch.dot(alpha.to(source.dtype), layer_discrepancies(layers, source))


def entropy(logits: torch.Tensor) -> float:
    """Entropy of the action distribution softmax(logits)."""
    logp = torch.log_softmax(logits.detach().double(), dim=-1)
    return float(-(logp.exp() * logp).sum())


def fisher_traces(
    logits: torch.Tensor,
    layer_tokens: Sequence[torch.Tensor],
    mode: FisherMode = "exact",
    generator: torch.Generator | None = None,
) -> torch.Tensor:
    """Tr F_l = E_{a ~ pi} ||d log pi(a) / d Z_l||_F^2 for each layer; returns (M,).

    exact: the expectation over all N actions (one batched backward);
    sampled: one action drawn from pi (unbiased); argmax: the most likely action.
    The tokens must be on the autograd path to the logits.
    """
    logp = torch.log_softmax(logits, dim=-1)
    probs = logp.detach().exp()
    if mode == "exact":
        n = logp.shape[0]
        grads = _batched_grads(logp, layer_tokens, torch.eye(n, dtype=logp.dtype, device=logp.device))
        return torch.stack([(probs * g.pow(2).flatten(1).sum(1)).sum() for g in grads]).detach()
    if mode == "sampled":
        action = int(torch.multinomial(probs, 1, generator=generator))
    elif mode == "argmax":
        action = int(torch.argmax(probs))
    else:
        raise ValueError(f"unknown Fisher mode {mode!r}; expected exact, sampled or argmax")
    grads = torch.autograd.grad(logp[action], list(layer_tokens), retain_graph=True, allow_unused=True)
    return torch.stack([_sq_norm(g, t) for g, t in zip(grads, layer_tokens, strict=True)]).detach()


def _batched_grads(logp: torch.Tensor, tokens: Sequence[torch.Tensor], eye: torch.Tensor) -> list[torch.Tensor]:
    """d logp[a] / d tokens for every action a at once: M tensors (N_actions, N, C)."""
    try:
        grads = torch.autograd.grad(
            logp, list(tokens), grad_outputs=eye, retain_graph=True, is_grads_batched=True, allow_unused=True
        )
    except RuntimeError:  # an op without a batching rule: one backward per action
        rows = [
            torch.autograd.grad(logp[a], list(tokens), retain_graph=True, allow_unused=True)
            for a in range(eye.shape[0])
        ]
        grads = tuple(
            torch.stack([r[m] if r[m] is not None else torch.zeros_like(tokens[m]) for r in rows])
            for m in range(len(tokens))
        )
    return [
        g if g is not None else torch.zeros((eye.shape[0], *t.shape), dtype=t.dtype)
        for g, t in zip(grads, tokens, strict=True)
    ]


def _sq_norm(grad: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    return torch.zeros((), dtype=like.dtype) if grad is None else grad.pow(2).sum()


def update_alpha(alpha: torch.Tensor, traces: torch.Tensor, beta: float = 0.1) -> torch.Tensor:
    """alpha <- (1 - beta) alpha + beta Tr F / sum Tr F (unchanged when every trace is 0)."""
    total = float(traces.sum())
    if not np.isfinite(total) or total <= 0:
        return alpha
    return (1 - beta) * alpha + beta * traces.to(alpha.dtype) / total


def decay_alpha(num_layers: int, rate: float = 0.5) -> torch.Tensor:
    """Layer-decay weights (a baseline): the last layer weighs most, each earlier one `rate` times less."""
    weights = torch.tensor([rate ** (num_layers - 1 - i) for i in range(num_layers)], dtype=torch.float64)
    return weights / weights.sum()


@dataclass
class Optimised:
    prompt: torch.Tensor  # (L, C), detached
    losses: list[float]  # the objective before each step, then after the last


def optimise_prompt(
    policy: Policy,
    observation: Any,
    init: torch.Tensor,
    source: torch.Tensor,
    alpha: torch.Tensor,
    steps: int = 50,
    lr: float = 3e-3,
    weight_decay: float = 0.01,
    keep_decision: float = 0.0,
) -> Optimised:
    """P* = argmin_P sum_l alpha_l d^(l)(P) by AdamW (betas 0.9, 0.999), from init (L, C).

    keep_decision > 0 adds keep_decision * KL(pi_0 || pi_P), pulling the prompted action
    distribution towards the unprompted one (not in the paper; off by default).
    The recorded losses are the discrepancy alone.
    """
    prompt = init.detach().clone().to(source.dtype).requires_grad_(True)
    optimiser = torch.optim.AdamW([prompt], lr=lr, betas=(0.9, 0.999), weight_decay=weight_decay)
    reference = None
    if keep_decision > 0:
        with torch.no_grad():
            reference = torch.log_softmax(policy(observation, None).logits.double(), -1)
    losses = []
    for _ in range(steps):
        out = policy(observation, prompt)
        d = discrepancy(out.layers, source, alpha)
        loss = d
        if reference is not None:
            logp = torch.log_softmax(out.logits.double(), -1)
            loss = d + keep_decision * torch.sum(reference.exp() * (reference - logp))
        losses.append(float(d.detach()))
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        losses.append(float(discrepancy(policy(observation, prompt).layers, source, alpha)))
    return Optimised(prompt.detach(), losses)


def source_stats(policy: Policy, trajectories: Iterable[Iterable[Any]], limit: int = 128) -> np.ndarray:
    """Gamma_S^(l): mean and std per layer, pooled over every candidate token of every step
    of up to `limit` source trajectories (no prompt). Returns (M, 2C) float32."""
    pooled: list[list[torch.Tensor]] | None = None
    for count, trajectory in enumerate(trajectories):
        if count >= limit:
            break
        for observation in trajectory:
            with torch.no_grad():
                layers = policy(observation, None).layers
            if pooled is None:
                pooled = [[] for _ in layers]
            for bucket, tokens in zip(pooled, layers, strict=True):
                bucket.append(tokens.detach().double())
    if not pooled:
        raise ValueError("no source observations")
    return np.stack([stats_vector(torch.cat(bucket)) for bucket in pooled])

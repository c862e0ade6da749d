"""The adaptation pieces of IDEA, one function per step of the loop in docs/method.md.

feature_stats      mean and std of one layer's candidate tokens
discrepancy        sum_l alpha_l (||mu_S - mu_l|| + ||sigma_S - sigma_l||)
fisher_traces      Tr F_l = E_{a~pi} ||d log pi(a) / d Z_l||^2 per layer
update_alpha       the EMA of the normalised traces
optimise_prompt    AdamW on the discrepancy, warm-started from the bridge
entropy            the uncertainty u of an asset
source_stats       Gamma_S per layer, pooled over source trajectories, or per window

Beyond the paper (docs/method.md, "What v1 taught"):
window_stats       statistics of the last W steps' rows together (one granularity for
                   the target, the source and every asset)
decision_objective windowed entropy anchored by KL(pi_0 || pi_P)
optimise_window    AdamW on either objective over a window of observations
fit_prompt         a prompt fitted by cross-entropy to labelled (or pi_0's own) decisions
heldout_check      whether a fitted prompt beats the unprompted policy on held-out steps
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from assetbridge.core import split_stats, stack_stats

from .align import source_prior, step_probabilities
from .policy import Policy, batch_layers, batch_logits, policy_device

EPS = 1e-6
HELDOUT_BATCH = 64  # observations per forward in a held-out check (a policy that answers batch_logits)
FisherMode = Literal["exact", "sampled", "argmax"]


def feature_stats(tokens: Any, eps: float = EPS) -> tuple[Any, Any]:
    """(mean, std) over the rows of tokens (N, C): std = sqrt(unbiased var + eps).

    Works on torch tensors (differentiably) and numpy arrays. N < 2 has no variance.
    """
    if tokens.shape[0] < 2:
        raise ValueError(f"statistics need at least 2 candidate tokens, got {tokens.shape[0]}")
    if isinstance(tokens, torch.Tensor):
        return tokens.mean(dim=0), torch.sqrt(tokens.var(dim=0, unbiased=True) + eps)
    tokens = np.asarray(tokens, dtype=np.float64)
    return tokens.mean(axis=0), np.sqrt(tokens.var(axis=0, ddof=1) + eps)


def stats_vector(tokens: Any) -> np.ndarray:
    """[mean; std] (2C,) float32 of tokens (N, C), detached."""
    if isinstance(tokens, torch.Tensor):
        tokens = tokens.detach()
    mean, std = feature_stats(tokens)
    if isinstance(mean, torch.Tensor):
        mean, std = mean.cpu().numpy(), std.cpu().numpy()
    return stack_stats(mean, std).astype(np.float32)


def layer_moments(layers: Sequence[torch.Tensor]) -> tuple[torch.Tensor, torch.Tensor]:
    """Each layer's (mean, std) over its rows, as feature_stats gives them: two (M, C) tensors.

    Layers of one shape (every watched layer of a HookedPolicy) are reduced together, a handful of
    tensor operations in all rather than a dozen per layer (which were a tenth of a covered step)."""
    if len(layers) > 1 and all(t.shape == layers[0].shape for t in layers):
        tokens = torch.stack(list(layers))  # (M, N, C)
        if tokens.shape[1] < 2:
            raise ValueError(f"statistics need at least 2 candidate tokens, got {tokens.shape[1]}")
        return tokens.mean(dim=1), torch.sqrt(tokens.var(dim=1, unbiased=True) + EPS)
    moments = [feature_stats(tokens) for tokens in layers]
    return torch.stack([mean for mean, _ in moments]), torch.stack([std for _, std in moments])


def layer_discrepancies(layers: Sequence[torch.Tensor], source: torch.Tensor) -> torch.Tensor:
    """d^(l) = ||mu_S - mu_l|| + ||sigma_S - sigma_l|| for each layer; source: (M, 2C). Returns (M,)."""
    return moment_discrepancies(*layer_moments(layers), source)


def moment_discrepancies(mean: torch.Tensor, std: torch.Tensor, source: torch.Tensor) -> torch.Tensor:
    """layer_discrepancies from the layers' moments (M, C) each, as layer_moments gives them."""
    source_mean, source_std = split_stats(source)
    return torch.linalg.vector_norm(source_mean - mean, dim=-1) + torch.linalg.vector_norm(source_std - std, dim=-1)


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
        action = int(
            torch.multinomial(probs.cpu(), 1, generator=generator)
        )  # the CPU generator: same draw on any device
    elif mode == "argmax":
        action = int(torch.argmax(probs))
    else:
        raise ValueError(f"unknown Fisher mode {mode!r}; expected exact, sampled or argmax")
    single = torch.autograd.grad(logp[action], list(layer_tokens), retain_graph=True, allow_unused=True)
    return torch.stack([_sq_norm(g, t) for g, t in zip(single, layer_tokens, strict=True)]).detach()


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
        g if g is not None else torch.zeros((eye.shape[0], *t.shape), dtype=t.dtype, device=t.device)
        for g, t in zip(grads, tokens, strict=True)
    ]


def _sq_norm(grad: torch.Tensor | None, like: torch.Tensor) -> torch.Tensor:
    return torch.zeros((), dtype=like.dtype, device=like.device) if grad is None else grad.pow(2).sum()


def update_alpha(alpha: torch.Tensor, traces: torch.Tensor, beta: float = 0.1) -> torch.Tensor:
    """alpha <- (1 - beta) alpha + beta Tr F / sum Tr F (unchanged when every trace is 0)."""
    total = float(traces.sum())
    if not np.isfinite(total) or total <= 0:
        return alpha
    return (1 - beta) * alpha + beta * traces.to(alpha.dtype) / total


def decay_alpha(num_layers: int, rate: float = 0.5) -> torch.Tensor:
    """Layer-decay weights (a baseline): the last layer weighs most, each earlier one `rate` times less.
    On the CPU, like every piece of the agent's own state that it reads each step."""
    weights = torch.tensor([rate ** (num_layers - 1 - i) for i in range(num_layers)], dtype=torch.float64, device="cpu")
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
            loss = d + keep_decision * kl_to_reference(reference, out.logits)
        losses.append(float(d.detach()))
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        losses.append(float(discrepancy(policy(observation, prompt).layers, source, alpha)))
    return Optimised(prompt.detach(), losses)


def source_stats(
    policy: Policy,
    trajectories: Iterable[Iterable[Any]],
    limit: int = 128,
    window: int | None = None,
    inputs: bool = False,
) -> np.ndarray:
    """Gamma_S^(l) per layer from up to `limit` source trajectories (no prompt). Returns (M, 2C) float32.

    window None: mean and std pooled over every watched token of every step (the paper).
    window W: the steps taken in order, cut into consecutive windows of W steps, and the
    per-window [mean; std] averaged (see windowed_stats): the granularity an agent with
    AgentConfig(window=W) compares against online.
    inputs: also the moments of the policy's input rows (PolicyOutput.inputs, its embed point) at
    the same granularity, as a first row: (M + 1, 2C), what an aligning agent and its library carry.
    """
    steps: list[list[torch.Tensor]] = []
    for count, trajectory in enumerate(trajectories):
        if count >= limit:
            break
        for observation in trajectory:
            with torch.no_grad():
                out = policy(observation, None)
            if inputs and out.inputs is None:
                raise ValueError("inputs=True needs a policy with an embed point (PolicyOutput.inputs)")
            read = [out.inputs.double()] if inputs and out.inputs is not None else []
            steps.append(read + [t.detach().double() for t in out.layers])
    if not steps:
        raise ValueError("no source observations")
    layers = list(zip(*steps, strict=True))  # (1 +) M sequences of per-step tokens
    if window is None:
        return np.stack([stats_vector(torch.cat(list(per_step))) for per_step in layers])
    return np.stack([windowed_stats(list(per_step), window) for per_step in layers])


def source_actions(policy: Policy, trajectories: Iterable[Iterable[Any]], limit: int = 128) -> np.ndarray:
    """The source action prior (A,) for the prior test (AgentConfig(accept="prior")): the frozen policy's
    mean action distribution over the steps of up to `limit` source trajectories (no prompt), with a
    trace of the uniform mixed in (align.source_prior). The policy must have a fixed set of actions."""
    logits: list[torch.Tensor] = []
    for count, trajectory in enumerate(trajectories):
        if count >= limit:
            break
        with torch.no_grad():
            logits += [policy(observation, None).logits for observation in trajectory]
    if not logits:
        raise ValueError("no source observations")
    return source_prior(step_probabilities(logits))


def window_stats(steps: Sequence[torch.Tensor]) -> np.ndarray:
    """[mean; std] (2C,) float32 of the rows of several steps taken together (each (N_i, C))."""
    return stats_vector(torch.cat([s.detach() for s in steps]))


def windowed_stats(steps: Sequence[torch.Tensor], window: int) -> np.ndarray:
    """The mean, over consecutive windows of `window` steps, of each window's [mean; std].

    A trailing partial window counts when it has at least half the steps (or is the only
    one). This is how source statistics and assets fitted offline are addressed, so that
    they compare with an agent's online window at the same granularity.
    """
    if window < 1:
        raise ValueError(f"window must be >= 1, got {window}")
    chunks = [steps[i : i + window] for i in range(0, len(steps), window)]
    kept = [c for c in chunks if len(c) * 2 >= window] or chunks[:1]
    if not kept:
        raise ValueError("no steps")
    return np.mean([window_stats(c) for c in kept], axis=0).astype(np.float32)


def windowed_discrepancy(
    layers_per_step: Sequence[Sequence[torch.Tensor]], source: torch.Tensor, alpha: torch.Tensor
) -> torch.Tensor:
    """sum_l alpha_l d^(l) with each layer's statistics pooled over the window's steps."""
    pooled = [torch.cat(list(per_step)) for per_step in zip(*layers_per_step, strict=True)]
    return discrepancy(pooled, source, alpha)


def kl_to_reference(reference_logp: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """KL(pi_0 || pi_P) for pi_0 given as log-probabilities."""
    logp = torch.log_softmax(logits.double(), -1)
    return torch.sum(reference_logp.exp() * (reference_logp - logp))


def decision_objective(
    logits: Sequence[torch.Tensor], reference_logp: Sequence[torch.Tensor], kl_weight: float
) -> torch.Tensor:
    """Mean over the window of H(pi_P) + kl_weight * KL(pi_0 || pi_P).

    Entropy alone collapses onto a confident wrong action; the KL to the unprompted
    decision anchors it, so the prompt can only sharpen decisions pi_0 already leans to.
    """
    terms = []
    for lg, ref in zip(logits, reference_logp, strict=True):
        logp = torch.log_softmax(lg.double(), -1)
        terms.append(-(logp.exp() * logp).sum() + kl_weight * kl_to_reference(ref, lg))
    return torch.stack(terms).mean()


Objective = Literal["discrepancy", "entropy-kl"]


def optimise_window(
    policy: Policy,
    observations: Sequence[Any],
    init: torch.Tensor,
    source: torch.Tensor,
    alpha: torch.Tensor,
    objective: Objective = "entropy-kl",
    steps: int = 10,
    lr: float = 1e-2,
    weight_decay: float = 0.01,
    kl_weight: float = 1.0,
    anchor: torch.Tensor | None = None,
) -> Optimised:
    """P* by AdamW over a window of observations, from init (L, C); only the prompt has grad.
    anchor: the asset whose decisions entropy-kl's KL holds to (default None: the unprompted policy's).

    discrepancy: the paper's moment matching with statistics pooled over the window (a policy that
    answers batch_layers runs the window as one forward); entropy-kl: decision_objective, which needs
    the decisions only: a policy that answers batch_logits (client.policy) runs the window as one forward. The recorded losses are the
    objective's values.
    """
    if objective not in ("discrepancy", "entropy-kl"):
        raise ValueError(f"unknown objective {objective!r}; expected discrepancy or entropy-kl")
    prompt = init.detach().clone().to(source.dtype).requires_grad_(True)
    optimiser = torch.optim.AdamW([prompt], lr=lr, betas=(0.9, 0.999), weight_decay=weight_decay)
    reference = []
    if objective == "entropy-kl":
        with torch.no_grad():
            reference = [torch.log_softmax(z.double(), -1) for z in batch_logits(policy, observations, anchor)]

    def loss_of(p: torch.Tensor) -> torch.Tensor:
        if objective == "discrepancy":
            return windowed_discrepancy(batch_layers(policy, observations, p), source, alpha)
        return decision_objective(batch_logits(policy, observations, p), reference, kl_weight)

    losses = []
    for _ in range(steps):
        loss = loss_of(prompt)
        losses.append(float(loss.detach()))
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
    with torch.no_grad():
        losses.append(float(loss_of(prompt)))
    return Optimised(prompt.detach(), losses)


@dataclass
class Fitted:
    prompt: torch.Tensor  # (L, C) float64, detached
    losses: list[float]  # mean training loss per epoch


def fit_prompt(
    policy: Policy,
    observations: Sequence[Any],
    targets: Sequence[int | torch.Tensor],
    prompt_len: int,
    *,
    init: torch.Tensor | None = None,
    epochs: int = 30,
    batch_size: int = 16,
    lr: float = 3e-2,
    weight_decay: float = 0.0,
    seed: int = 0,
) -> Fitted:
    """A prompt (L, C) fitted by cross-entropy on labelled steps; the policy stays frozen.

    targets: the right action index per observation, or a probability vector (soft
    target, e.g. pi_0's own decision to fit a neutral prompt). Minibatches of
    `batch_size` steps, AdamW; init defaults to zeros (a small prompt). A policy that answers
    batch_logits (client.policy) runs each minibatch as one forward.
    """
    if len(observations) != len(targets) or not observations:
        raise ValueError(f"need as many targets as observations (got {len(observations)} and {len(targets)})")
    generator = torch.Generator().manual_seed(seed)  # the minibatch order: drawn on the CPU, the same on every device
    device = policy_device(policy)
    start = torch.zeros(prompt_len, policy.dim, dtype=torch.float64, device=device) if init is None else init
    prompt = start.detach().clone().to(device=device, dtype=torch.float64).requires_grad_(True)
    optimiser = torch.optim.AdamW([prompt], lr=lr, weight_decay=weight_decay)
    losses = []
    for _ in range(epochs):
        order = torch.randperm(len(observations), generator=generator, device="cpu").tolist()
        total = 0.0
        for i in range(0, len(order), batch_size):
            batch = order[i : i + batch_size]
            logits = batch_logits(policy, [observations[j] for j in batch], prompt)
            loss = torch.stack([logits_loss(z, targets[j]) for z, j in zip(logits, batch, strict=True)]).mean()
            optimiser.zero_grad(set_to_none=True)
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(batch)
        losses.append(total / len(order))
    return Fitted(prompt.detach(), losses)


def step_loss(
    policy: Policy, observation: Any, target: int | torch.Tensor, prompt: torch.Tensor | None
) -> torch.Tensor:
    """Cross-entropy of the (prompted) policy's decision against a label or a soft target."""
    return logits_loss(policy(observation, prompt).logits, target)


def logits_loss(logits: torch.Tensor, target: int | torch.Tensor) -> torch.Tensor:
    """Cross-entropy of logits (N,) against a label or a soft target (N,), in float64."""
    logp = torch.log_softmax(logits.double(), -1)
    if isinstance(target, torch.Tensor) and target.dim() == 1:
        return -(target.double() * logp).sum()
    return -logp[int(target)]


@dataclass(frozen=True)
class HeldOut:
    """A prompt judged on labelled steps it was not fitted on."""

    accuracy: float  # prompted step accuracy
    plain_accuracy: float  # the unprompted policy's on the same steps
    loss: float  # prompted mean cross-entropy
    plain_loss: float

    @property
    def helps(self) -> bool:
        """Share only what beats the unprompted policy on held-out steps (accuracy, ties by loss)."""
        if self.accuracy != self.plain_accuracy:
            return self.accuracy > self.plain_accuracy
        return self.loss < self.plain_loss


def heldout_check(policy: Policy, prompt: torch.Tensor, observations: Sequence[Any], actions: Sequence[int]) -> HeldOut:
    if not observations:
        raise ValueError("held-out check needs at least one labelled step")
    with torch.no_grad():
        scores = []
        for p in (prompt, None):
            right, loss = 0, 0.0
            for start in range(0, len(observations), HELDOUT_BATCH):
                chunk = list(observations[start : start + HELDOUT_BATCH])
                labels = actions[start : start + HELDOUT_BATCH]
                for logits, a in zip(batch_logits(policy, chunk, p), labels, strict=True):
                    right += int(torch.argmax(logits)) == int(a)
                    loss += float(logits_loss(logits, int(a)))
            scores.append((right / len(actions), loss / len(actions)))
    (acc, loss), (plain_acc, plain_loss) = scores
    return HeldOut(acc, plain_acc, loss, plain_loss)


def neutral_targets(policy: Policy, observations: Sequence[Any]) -> list[torch.Tensor]:
    """pi_0(. | o) for each observation: the soft targets of a prompt that changes nothing."""
    with torch.no_grad():
        return [torch.softmax(policy(o, None).logits.double(), -1) for o in observations]

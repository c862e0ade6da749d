"""Adaptation without labels by closed-form alignment, and the label-free test that decides whether to use it.

docs/method.md, "Alignment and the acceptance test". The pieces, one function each:

Moments            running per-channel moments of a window of steps' input rows, by step
alignment_map      the input_map asset [a, b, 0, 0] that gives a window the source's first two moments
score_candidates   each candidate's label-free score on a window of observations, one batched forward each
prior_gap          the "prior" test's window term: how far the window's mean decision is from the source's
paired_upper       an upper bound on a candidate's mean per-step gain over the identity (its noise in the window)
choose             the candidate to act with: the best only if it beats the identity by a margin

An agent never knows when its environment changes; `Moments.changed` tells it from the
statistics themselves (the newest block of steps against the rest of the window).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
import torch

from assetbridge.core import stats_w2

from .policy import Policy, batch_logits

AcceptTest = Literal["entropy", "confidence", "prior", "off"]
ACCEPT_TESTS = ("entropy", "confidence", "prior", "off")
IDENTITY = "identity"
_TINY = 1e-6  # a channel whose std is below this (relative to the source's) is left alone
PRIOR_FLOOR = 1e-6  # the share of a uniform distribution mixed into a source action prior (no zero in it)


class Moments:
    """Per-channel first and second moments of the rows of the last `capacity` steps, kept per step
    (sum, sum of squares, count) so the window slides and a block can be compared with the rest."""

    def __init__(self, dim: int, capacity: int) -> None:
        if capacity < 1:
            raise ValueError(f"capacity must be >= 1, got {capacity}")
        self.dim = dim
        self._steps: deque[tuple[np.ndarray, np.ndarray, int]] = deque(maxlen=capacity)

    def __len__(self) -> int:
        return len(self._steps)

    def add(self, rows: torch.Tensor | np.ndarray) -> None:
        """One step's rows (R, C); rows with a non-finite value are dropped."""
        x = rows.detach().double().cpu().numpy() if isinstance(rows, torch.Tensor) else np.asarray(rows, np.float64)
        x = x.reshape(-1, self.dim)
        x = x[np.isfinite(x).all(axis=1)]
        self._steps.append((x.sum(axis=0), (x * x).sum(axis=0), int(x.shape[0])))

    def clear(self) -> None:
        self._steps.clear()

    def keep_last(self, steps: int) -> None:
        """Forget all but the newest `steps` steps (a change of environment was detected before them)."""
        while len(self._steps) > steps:
            self._steps.popleft()

    def stats(self, first: int = 0, last: int | None = None) -> np.ndarray | None:
        """[mean; std] (2C,) float64 of the rows of steps [first, last) in the window (oldest first);
        None when they hold fewer than 2 rows."""
        picked = list(self._steps)[first:last]
        count = sum(n for _, _, n in picked)
        if count < 2:
            return None
        total = np.sum([s for s, _, _ in picked], axis=0)
        squares = np.sum([q for _, q, _ in picked], axis=0)
        mean = total / count
        var = np.maximum(squares / count - mean * mean, 0.0) * count / (count - 1)
        return np.concatenate([mean, np.sqrt(var)])

    def changed(self, block: int, threshold: float, source: np.ndarray) -> bool:
        """Whether the newest `block` steps look like another environment than the steps before them:
        W2(block, rest) > threshold * W2(rest, source), i.e. the jump is large against how far the
        window already is from the source. False while the window holds no more than one block."""
        if len(self._steps) <= block:
            return False
        recent, rest = self.stats(len(self._steps) - block), self.stats(0, len(self._steps) - block)
        if recent is None or rest is None:
            return False
        return float(stats_w2(recent, rest)) > threshold * max(float(stats_w2(rest, source)), 1e-12)


def alignment_map(
    target: np.ndarray | None, source: np.ndarray, shrink: float = 1.0, attenuate: bool = True
) -> np.ndarray:
    """The input_map asset (4, C) float32 x -> x * (1 + a) + b that moves rows with moments `target`
    ([mean; std], 2C) towards `source`'s: with shrink 1 they get the source's mean and std exactly,
    with shrink s in [0, 1] the moments s of the way (mean and std interpolated linearly), with 0 the
    identity. attenuate=False never lowers a channel's std (1 + a >= 1; its mean still moves): a
    per-channel gain cannot take out variance a shift added (noise, texture) without taking the
    signal's with it. A channel whose target or source std is degenerate (zero, NaN) is left unchanged;
    a missing or non-finite target gives the identity. Rows 2 and 3 (the rank-1 term) are zero."""
    source = np.asarray(source, np.float64).reshape(-1)
    c = source.shape[0] // 2
    out = np.zeros((4, c), np.float32)
    if not 0.0 <= shrink <= 1.0:
        raise ValueError(f"shrink must be in [0, 1], got {shrink}")
    if target is None:
        return out
    target = np.asarray(target, np.float64).reshape(-1)
    if target.shape != source.shape:
        raise ValueError(f"target moments have shape {target.shape}, the source's {source.shape}")
    m_t, s_t, m_s, s_s = target[:c], target[c:], source[:c], source[c:]
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        good = np.isfinite(m_t) & np.isfinite(s_t) & np.isfinite(m_s) & np.isfinite(s_s)
        good &= (s_s > 0) & (s_t > _TINY * s_s)
        scale = np.where(good, (s_t + shrink * (s_s - s_t)) / s_t, 1.0)
        if not attenuate:
            scale = np.maximum(scale, 1.0)
        shift = np.where(good, m_t + shrink * (m_s - m_t) - m_t * scale, 0.0)
    out[0], out[1] = np.nan_to_num(scale - 1.0), np.nan_to_num(shift)
    return out


def step_scores(logits: Sequence[torch.Tensor], test: AcceptTest = "entropy") -> list[float]:
    """Each step's score, lower is better: its action entropy (the tests "entropy" and "prior"), or one
    minus its top probability ("confidence")."""
    values = []
    for z in logits:
        logp = torch.log_softmax(z.detach().double(), -1)
        if test == "confidence":
            values.append(1.0 - float(logp.max().exp()))
        else:
            values.append(float(-(logp.exp() * logp).sum()))
    return values


def step_probabilities(logits: Sequence[torch.Tensor]) -> np.ndarray:
    """(n, A) float64: each step's action distribution. The "prior" test needs a fixed action set: steps
    whose numbers of actions differ (a policy that picks among candidates) are a ValueError."""
    sizes = {int(z.numel()) for z in logits}
    if len(sizes) > 1:
        raise ValueError(
            f"the prior test needs a fixed set of actions; these steps have {sorted(sizes)} (use accept='entropy')"
        )
    if not logits:
        return np.zeros((0, 0))
    return torch.stack([torch.softmax(z.detach().double().reshape(-1), -1) for z in logits]).cpu().numpy()


def source_prior(probabilities: np.ndarray) -> np.ndarray:
    """The source action prior (A,) from the frozen policy's action distributions on source steps (n, A):
    their mean, with PRIOR_FLOOR of a uniform distribution mixed in so that no action has probability 0."""
    p = np.asarray(probabilities, np.float64)
    if p.ndim != 2 or not len(p) or not np.isfinite(p).all() or (p < 0).any():
        raise ValueError(f"source action distributions must be a finite non-negative (n, A) array, got {p.shape}")
    mean = p.mean(axis=0)
    mean = mean / mean.sum()
    return (1.0 - PRIOR_FLOOR) * mean + PRIOR_FLOOR / len(mean)


def prior_gap(probabilities: np.ndarray, prior: np.ndarray) -> float:
    """KL(q || prior) for q the window's mean action distribution (the rows of probabilities, (n, A)):
    how far the window's decisions taken together are from the source's. A policy can be confident on
    every step and still be wrong in a way this sees (every step turning, or picking up, where the source
    walks); the entropy alone cannot (docs/method.md, "The prior test"). NaN for an empty window."""
    p = np.asarray(probabilities, np.float64)
    prior = np.asarray(prior, np.float64)
    if not len(p):
        return float("nan")
    if p.shape[1] != prior.shape[0]:
        raise ValueError(f"the window's decisions have {p.shape[1]} actions, the source prior {prior.shape[0]}")
    q = p.mean(axis=0)
    held = q > 0
    return float(np.sum(q[held] * (np.log(q[held]) - np.log(prior[held]))))


def window_score(
    scores: np.ndarray, test: AcceptTest, probabilities: np.ndarray | None = None, prior: np.ndarray | None = None
) -> float:
    """A window's score from its per-step scores: their mean; for the "prior" test plus prior_gap of the
    window's action distributions. NaN for an empty window."""
    if not len(scores):
        return float("nan")
    mean = float(np.mean(scores))
    if test != "prior":
        return mean
    if probabilities is None or prior is None:
        raise ValueError("the prior test needs the window's action distributions and a source prior")
    return mean + prior_gap(probabilities, prior)


def candidate_readings(
    policy: Policy,
    observations: Sequence[Any],
    candidates: Mapping[str, torch.Tensor | None],
    test: AcceptTest = "entropy",
) -> dict[str, tuple[np.ndarray, np.ndarray | None]]:
    """Each candidate's per-step scores on the observations (lower is better; None is the identity) and,
    for the "prior" test, its action distributions (n, A); one batched forward each where the policy can."""
    test = "entropy" if test == "off" else test
    out: dict[str, tuple[np.ndarray, np.ndarray | None]] = {}
    with torch.no_grad():
        for name, asset in candidates.items():
            logits = batch_logits(policy, observations, asset)
            probabilities = step_probabilities(logits) if test == "prior" else None
            out[name] = (np.asarray(step_scores(logits, test), np.float64), probabilities)
    return out


def candidate_step_scores(
    policy: Policy,
    observations: Sequence[Any],
    candidates: Mapping[str, torch.Tensor | None],
    test: AcceptTest = "entropy",
) -> dict[str, np.ndarray]:
    """Each candidate asset's score on every one of the observations (lower is better; None is the
    identity), one batched forward each where the policy can."""
    return {name: scores for name, (scores, _) in candidate_readings(policy, observations, candidates, test).items()}


def score_candidates(
    policy: Policy,
    observations: Sequence[Any],
    candidates: Mapping[str, torch.Tensor | None],
    test: AcceptTest = "entropy",
    prior: np.ndarray | None = None,
) -> dict[str, float]:
    """Each candidate asset's score on the observations (window_score of its per-step readings; the
    "prior" test needs the source prior)."""
    readings = candidate_readings(policy, observations, candidates, test)
    return {name: window_score(s, test, p, prior) for name, (s, p) in readings.items()}


def paired_upper(differences: np.ndarray, z: float) -> float:
    """An upper confidence bound on the mean of per-step score differences (candidate minus identity):
    mean + z x its standard error. With z = 0 the mean; with fewer than two finite steps and z > 0, +inf
    (nothing to judge the spread by: the candidate cannot pass)."""
    d = np.asarray(differences, np.float64)
    d = d[np.isfinite(d)]
    if not len(d):
        return float("inf")
    if z == 0:
        return float(d.mean())
    if len(d) < 2:
        return float("inf")
    return float(d.mean() + z * d.std(ddof=1) / np.sqrt(len(d)))


@dataclass(frozen=True)
class Choice:
    """What the acceptance test decided: the candidate acted with (IDENTITY when none passed), every
    candidate's score, and the bar a candidate had to clear."""

    chosen: str
    scores: dict[str, float]
    bar: float


def choose(
    scores: Mapping[str, float],
    margin: float,
    test: AcceptTest = "entropy",
    upper: Mapping[str, float] | None = None,
    preferred: Collection[str] = (),
) -> Choice:
    """The lowest-scoring candidate if its score is below (1 - margin) times the identity's and, where
    `upper` gives one, its paired upper bound against the identity (paired_upper) is below zero; else the
    identity. Where one of `preferred` passes, the lowest of those passing acts, whatever the others
    scored. With test "off" the first candidate that is not the identity is chosen, untested."""
    if IDENTITY not in scores:
        raise ValueError("the scores must include the identity's")
    if test == "off":
        return Choice(next((k for k in scores if k != IDENTITY), IDENTITY), dict(scores), float("inf"))
    bar = (1.0 - margin) * scores[IDENTITY]
    others = {k: v for k, v in scores.items() if k != IDENTITY and np.isfinite(v)}
    if upper is not None:  # a candidate whose gain the window cannot tell from its noise does not pass
        others = {k: v for k, v in others.items() if k in upper and upper[k] < 0}
    passed = {k: v for k, v in others.items() if v < bar} if np.isfinite(bar) else {}
    if not passed:
        return Choice(IDENTITY, dict(scores), bar)
    pool = {k: v for k, v in passed.items() if k in preferred} or passed
    return Choice(min(pool, key=lambda k: pool[k]), dict(scores), bar)

"""The bridge: project a target's statistics onto the convex hull of a library.

Minimise over the simplex {w >= 0, sum(w) = 1}

    J(w) = ||A w - b||^2 + lam * sum_j u_j w_j^2

with A = [Gamma_1 ... Gamma_K] (2C x K), b = Gamma_t (docs/method.md, "The
bridge"; paper Eq. 10-11). With H = A^T A + lam diag(u) and g = A^T b, the
equality-constrained minimiser is w = H^-1 (g - nu 1) (paper Eq. 12).

Two methods:
- ``paper``: that closed form on all K assets, negative weights clipped to zero
  and the rest renormalised. Feasible, not optimal in general.
- ``exact``: the true minimiser of J on the simplex, by a primal active-set loop
  over the same closed form, started from the paper's point. Each round is one
  small KKT solve; it ends in a handful of rounds in practice.

Two retrieval baselines share the interface (they do not minimise J):
- ``nearest``: all weight on the asset nearest in W2 (hard retrieval);
- ``dpcore``: DPCore-style soft weights, softmax of minus the W2 distance over a
  temperature (relative to the mean distance, DPCORE_TEMPERATURE).

H may be singular (duplicate assets, u = 0, lam = 0, K = 1). Every solve falls
back to a least-norm null-space solution then, so both methods return a valid
simplex point without NaN for any well-formed library; among tied minimisers
``exact`` prefers the least-norm one.
"""

from __future__ import annotations

from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from .faces import equality_minimiser, least_norm_minimiser

BridgeMethod = Literal["exact", "paper", "nearest", "dpcore"]
BRIDGE_METHODS: tuple[str, ...] = ("exact", "paper", "nearest", "dpcore")
SOLVED_METHODS: tuple[str, ...] = ("exact", "paper")
# which weights a bridge's answer lists: every asset's (zeros included, in the library's order), or only
# those of the assets it mixes (weight > 0): a K = 4,096 answer (base64 tensors) is 185 KB of JSON with the first, 28 KB with the second
WeightsShown = Literal["all", "support"]
# A first face larger than this is factored by LAPACK before the compiled loop takes over.
LAPACK_FACTOR_MIN = 64
# DPCore-style weights: softmax(-d_j / (T * mean_j d_j)); T relative to the mean distance.
DPCORE_TEMPERATURE = 0.1


@dataclass(frozen=True)
class BridgeSolution:
    """A bridge in weight space.

    weights: (K,) on the simplex; stats: (2C,) = A w, the induced statistics;
    residual: W2(Gamma_t, Gamma_b) = ||A w - b||; objective: J(w);
    rounds: closed-form solves used.
    """

    weights: np.ndarray
    stats: np.ndarray
    residual: float
    objective: float
    rounds: int


def check_finite_target(target: np.ndarray) -> None:
    """Refuse NaN / Inf targets: they have no bridge (the solver would fail deep inside, and
    retrieval would silently pick asset 0)."""
    bad = ~np.isfinite(target)
    if bad.any():
        raise ValueError(f"target statistics must be finite; {int(bad.sum())} of {target.size} entries are NaN or Inf")


def retrieval_weights(
    distances: np.ndarray, method: BridgeMethod, temperature: float = DPCORE_TEMPERATURE
) -> np.ndarray:
    """Weights of the retrieval baselines from the W2 distances (K,) to each asset."""
    if method == "nearest":
        weights = np.zeros(len(distances))
        weights[int(np.argmin(distances))] = 1.0
        return weights
    if method == "dpcore":
        scale = float(np.mean(distances)) * temperature
        if not np.isfinite(scale) or scale <= 0:
            return np.full(len(distances), 1.0 / len(distances))
        logits = -(distances - distances.min()) / scale
        weights = np.exp(logits)
        return weights / weights.sum()
    raise ValueError(f"unknown bridge method {method!r}; expected one of {BRIDGE_METHODS}")


def center_stats(stats: np.ndarray, target: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Shift statistics by the library mean m: (A - m, b - m).

    On the simplex A w - b = (A - m 1^T) w - (b - m), so J is unchanged, but the
    Gram matrix of assets that cluster far from the origin (the usual case:
    every environment is near the source statistics) loses its huge common
    component and with it most of its rounding error.
    """
    shift = stats.mean(axis=0)
    if target is None:
        return stats - shift, shift
    return stats - shift, target - shift


def evaluate_bridge(
    stats: np.ndarray, target: np.ndarray, uncertainty: np.ndarray, lam: float, weights: np.ndarray, rounds: int = 0
) -> BridgeSolution:
    """J, residual and induced statistics of given weights.

    The residual is formed directly (A w - b) rather than from the quadratic
    form, so J stays accurate when the target lies inside the hull.
    """
    mixed = weights @ stats
    diff = mixed - target
    sq_residual = float(diff @ diff)
    objective = sq_residual + float(lam) * float(np.dot(uncertainty, weights * weights))
    return BridgeSolution(weights, mixed, float(np.sqrt(sq_residual)), objective, rounds)


def bridge_weights(
    gram: ArrayLike,
    g: ArrayLike,
    uncertainty: ArrayLike,
    lam: float,
    method: BridgeMethod = "exact",
    start: np.ndarray | None = None,
) -> tuple[np.ndarray, int]:
    """Simplex weights from the cached Gram matrix.

    gram: (K, K) = A_c^T A_c and g: (K,) = A_c^T (b - m), for A_c = A - m 1^T
    with any fixed shift m (see center_stats; m = 0 is the paper's form).
    uncertainty: (K,). start: (K,) bool, the face exact starts from (default every
    asset; a guess at the support, such as a previous solve's, saves rounds, and the
    answer is the same optimum).
    Returns (weights (K,), closed-form solves used).
    """
    if method not in SOLVED_METHODS:
        raise ValueError(f"bridge_weights solves {SOLVED_METHODS}, not {method!r} (see retrieval_weights)")
    rhs = np.asarray(g, dtype=np.float64)
    k = len(rhs)
    if k == 1:
        return np.ones(1), 0
    u = np.asarray(uncertainty, dtype=np.float64)
    h, rhs, regulariser, tol, floor = _kernels().normalised(np.asarray(gram, dtype=np.float64), rhs, u, float(lam))
    if method == "paper":
        everything = np.arange(k)
        return _clip_to_simplex(equality_minimiser(h, rhs, everything), everything, k), 1
    return _active_set(h, rhs, regulariser, np.ones(k, dtype=bool) if start is None else start, tol, floor)


def _kernels() -> ModuleType:
    """The compiled loops (core.active_set), imported on the first solve: importing numba takes
    most of a second, which a process that never solves (a CLI call, say) should not pay."""
    from . import active_set

    return active_set


def warm_up() -> None:
    """Load (or compile, the first time on a machine) the compiled loops now rather than in the
    first request that needs them: about a second from numba's disk cache."""
    rng = np.random.default_rng(0)
    stats = rng.normal(size=(3, 4))
    gram = stats @ stats.T
    for method in SOLVED_METHODS:
        bridge_weights(gram, stats @ stats[0], np.ones(3), 0.1, method)  # type: ignore[arg-type]
    held = np.zeros((4, 4))  # a working set's Gram matrix is a view into a larger buffer: compile that layout too
    held[:3, :3] = gram
    bridge_weights(held[:3, :3], stats @ stats[0], np.ones(3), 0.1)
    from .screen import warm_up as warm_up_screen  # a large library's checks (core.screen)

    warm_up_screen()


def _clip_to_simplex(w_free: np.ndarray, free: np.ndarray, k: int) -> np.ndarray:
    w = np.zeros(k)
    w[free] = np.maximum(w_free, 0.0)
    total = w.sum()
    if total <= 0:  # cannot happen for a solution of sum 1; kept as a guard
        w[free] = 1.0 / len(free)
        return w
    return w / total


def _active_set(
    h: np.ndarray, g: np.ndarray, regulariser: np.ndarray, start: np.ndarray, tol: float, floor: float
) -> tuple[np.ndarray, int]:
    """Exact simplex minimiser; returns (weights, closed-form solves used).

    The loop (core.active_set.active_set, compiled) ends on a KKT point; among tied
    minimisers the least-norm one is then preferred here. tol and floor: as
    core.active_set.normalised makes them.
    """
    kernels = _kernels()
    k = len(g)
    factor, members, size = np.zeros((k, k)), np.zeros(k, dtype=np.int64), 0
    first = np.flatnonzero(start)
    if len(first) > LAPACK_FACTOR_MIN:  # factor a large first face with LAPACK, faster than bordering
        try:
            chol = np.linalg.cholesky(h if len(first) == k else h[np.ix_(first, first)])
        except np.linalg.LinAlgError:  # not positive definite there: the loop finds its own way
            chol = None
        if chol is not None and np.min(np.diag(chol)) ** 2 > floor:  # the loop's own test of a pivot
            factor[: len(first), : len(first)] = chol
            members[: len(first)], size = first, len(first)
    w, free, multipliers, rounds = kernels.active_set(
        np.ascontiguousarray(h),
        np.ascontiguousarray(g),
        tol,
        floor,
        np.array(start, dtype=np.bool_),
        factor,
        members,
        size,
    )
    return _prefer_least_norm(h, g, regulariser, w, free, multipliers, tol), int(rounds)


def _prefer_least_norm(
    h: np.ndarray,
    g: np.ndarray,
    regulariser: np.ndarray,
    w: np.ndarray,
    free: np.ndarray,
    multipliers: np.ndarray,
    tol: float,
) -> np.ndarray:
    """Among tied minimisers, take the least-norm one.

    Assets outside the support with a zero multiplier (a duplicate of a chosen
    asset, say) can share weight without changing J; re-solve on the enlarged
    set with the least-norm solver and keep it if it stays feasible.

    The least-norm solver treats eigenvalues far below H's scale as flat, which
    they are not when lambda * U is all that separates assets the data cannot
    tell apart (statistics near 1e8 and u near 1, say): J's resolution there is
    the regulariser's, so a candidate that raises sum_j lambda u_j w_j^2 is no tie.
    """
    tied = np.isfinite(multipliers) & (np.abs(multipliers) <= 1e3 * tol)
    if not tied.any():
        return w
    idx = np.flatnonzero(free | tied)
    if float(np.min(regulariser[idx])) > STRICTLY_CONVEX * float(np.trace(h[np.ix_(idx, idx)])):
        # lambda u_j on every asset of the face, far above the flatness the least-norm solver judges by
        # (its eigenvalues are at least that, its largest at most the trace): J has one minimiser there,
        # the KKT point found, so no tie to break (and the eigendecomposition of a face of thousands of
        # assets, near a large library's centre, was most of its bridge: 18 of 22 s at K = 4,096)
        return w
    candidate_free = least_norm_minimiser(h[np.ix_(idx, idx)], g[idx])
    if np.any(candidate_free < -tol):
        return w
    candidate = np.zeros(len(w))
    candidate[idx] = np.maximum(candidate_free, 0.0)
    candidate /= candidate.sum()
    if regulariser @ (candidate * candidate) > regulariser @ (w * w) * (1 + 1e-9):
        return w
    if _objective(h, g, candidate) <= _objective(h, g, w) + 1e3 * tol:
        return candidate
    return w


STRICTLY_CONVEX = 1e-9  # a face whose least lambda u_j exceeds this times its trace has one minimiser


def _objective(h: np.ndarray, g: np.ndarray, w: np.ndarray) -> float:
    """J up to the constant b^T b (normalised units)."""
    return float(w @ h @ w - 2.0 * g @ w)

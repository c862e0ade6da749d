"""Independent solvers for the bridge QP, for tests and benchmarks only.

- quadprog (Goldfarb-Idnani dual active set) for strictly convex problems;
- exhaustive support enumeration with least-squares KKT solves for small K,
  which is exact even when H is singular.
Neither shares code with assetbridge.core.bridge.
"""

from __future__ import annotations

import itertools

import numpy as np
import quadprog


def objective(stats, target, uncertainty, lam, w) -> float:
    r = w @ stats - target
    return float(r @ r + lam * np.dot(uncertainty, w * w))


def shifted(stats, target):
    """On the simplex A w - b = (A - b 1^T) w: shifting by the target keeps J and drops g."""
    return stats - target


def hessian(stats, uncertainty, lam) -> np.ndarray:
    return stats @ stats.T + lam * np.diag(uncertainty)


def quadprog_weights(stats, target, uncertainty, lam) -> np.ndarray:
    """min w^T H w - 2 g^T w, sum w = 1, w >= 0 with quadprog (H must be positive definite)."""
    k = stats.shape[0]
    stats, target = shifted(stats, target), np.zeros_like(target)
    h = hessian(stats, uncertainty, lam)
    scale = max(np.trace(h) / k, 1e-300)
    constraints = np.vstack([np.ones(k), np.eye(k)]).T
    bounds = np.r_[1.0, np.zeros(k)]
    w = quadprog.solve_qp(2 * h / scale, 2 * (stats @ target) / scale, constraints, bounds, meq=1)[0]
    w = np.maximum(w, 0)
    return w / w.sum()


def enumerated_weights(stats, target, uncertainty, lam) -> np.ndarray:
    """Best feasible equality-constrained minimiser over every support (K <= 12)."""
    k = stats.shape[0]
    stats, target = shifted(stats, target), np.zeros_like(target)
    h = hessian(stats, uncertainty, lam)
    scale = max(np.trace(h) / k, 1e-300)
    h, g = h / scale, (stats @ target) / scale
    best, best_j = None, np.inf
    for size in range(1, k + 1):
        for support in itertools.combinations(range(k), size):
            idx = list(support)
            n = len(idx)
            kkt = np.zeros((n + 1, n + 1))
            kkt[:n, :n] = h[np.ix_(idx, idx)]
            kkt[:n, n] = 1
            kkt[n, :n] = 1
            sol = np.linalg.lstsq(kkt, np.r_[g[idx], 1.0], rcond=None)[0]
            if np.any(sol[:n] < -1e-10) or abs(sol[:n].sum() - 1) > 1e-8:
                continue
            w = np.zeros(k)
            w[idx] = np.maximum(sol[:n], 0)
            w /= w.sum()
            j = objective(stats, target, uncertainty, lam, w)
            if j < best_j:
                best, best_j = w, j
    return best


def reference_weights(stats, target, uncertainty, lam) -> np.ndarray:
    """quadprog where H is safely positive definite, exhaustive enumeration otherwise."""
    h = hessian(shifted(stats, target), uncertainty, lam)
    eig = np.linalg.eigvalsh(h)
    if eig[0] > 1e-7 * max(eig[-1], 1e-300):
        return quadprog_weights(stats, target, uncertainty, lam)
    if stats.shape[0] > 12:
        raise ValueError("singular H with K > 12: no exact reference")
    return enumerated_weights(stats, target, uncertainty, lam)

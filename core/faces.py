"""The equality-constrained bridge on one face, in numpy: the closed form (one LU solve of the
bordered KKT system) and, for a singular face, the least-norm minimiser. core.bridge uses them
for the paper's solve and for tied minimisers, core.active_set calls them back for a face its
Cholesky factor cannot take.
"""

from __future__ import annotations

import numpy as np

# Eigenvalues of the reduced Hessian below this fraction of the largest are
# treated as exact zeros (flat directions of J).
RCOND = 1e-12
# A fast KKT solve whose weights exceed this is taken as a singular system.
MAX_WEIGHT = 1e6


def equality_minimiser(h: np.ndarray, g: np.ndarray, idx: np.ndarray) -> np.ndarray:
    """argmin of w^T H w - 2 g^T w over sum(w) = 1 on the index set idx.

    Fast path: one LU solve of the (n+1) x (n+1) KKT system
    [H 1; 1^T 0][w; nu] = [g; 1]. A singular or near-singular system falls back
    to the least-norm null-space solution.
    """
    n = len(idx)
    if n == 1:
        return np.ones(1)
    sub_h = h[idx][:, idx]
    sub_g = g[idx]
    kkt = np.ones((n + 1, n + 1))
    kkt[:n, :n] = sub_h
    kkt[n, n] = 0.0
    rhs = np.empty(n + 1)
    rhs[:n] = sub_g
    rhs[n] = 1.0
    try:
        solution = np.linalg.solve(kkt, rhs)
    except np.linalg.LinAlgError:
        return least_norm_minimiser(sub_h, sub_g)
    w = solution[:n]
    if not np.all(np.isfinite(w)) or np.max(np.abs(w)) > MAX_WEIGHT:
        return least_norm_minimiser(sub_h, sub_g)
    return w


def least_norm_minimiser(h: np.ndarray, g: np.ndarray) -> np.ndarray:
    """Least-norm argmin of w^T H w - 2 g^T w over sum(w) = 1, H PSD, possibly singular.

    Write w = 1/n + Z y with Z an orthonormal basis of {v : sum(v) = 0}. Since
    1/n is orthogonal to Z y, the least-norm y (pseudo-inverse) gives the
    least-norm w among all minimisers.
    """
    n = len(g)
    if n == 1:
        return np.ones(1)
    z = _sum_zero_basis(n)
    w0 = np.full(n, 1.0 / n)
    reduced = z.T @ h @ z
    rhs = z.T @ (g - h @ w0)
    vals, vecs = np.linalg.eigh(0.5 * (reduced + reduced.T))
    # Flat directions are judged against the scale of H itself: the reduced
    # matrix can be pure rounding noise (H = c 11^T for duplicates).
    top = max(float(np.max(vals)), float(np.max(np.abs(np.diag(h)))))
    keep = vals > RCOND * top
    if top <= 0 or not keep.any():
        return w0
    coeff = (vecs[:, keep].T @ rhs) / vals[keep]
    return w0 + z @ (vecs[:, keep] @ coeff)


def _sum_zero_basis(n: int) -> np.ndarray:
    """Orthonormal basis (n, n-1) of the vectors summing to zero.

    The Householder reflection that maps e_1 onto 1/sqrt(n) is orthogonal and
    symmetric; its columns 2..n are orthogonal to the ones vector.
    """
    v = -np.full(n, 1.0 / np.sqrt(n))
    v[0] += 1.0
    reflection = np.eye(n) - 2.0 * np.outer(v, v) / (v @ v)
    return reflection[:, 1:]

"""The bridge at the edges: identical assets, zero uncertainty, lambda = 0, statistics scaled by 1e-8 and 1e8.

Every case: weights finite and on the simplex, J no worse than an independent reference
(the analytic optimum for identical assets; quadprog, or exhaustive support enumeration
where H is singular, otherwise), and the exact method at least as good as the paper's clip.
The full grid runs in the default suite (it takes about a second).
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from assetbridge.core import solve_bridge
from tests.support.reference_qp import objective, reference_weights

C = 16
SCALES = [1e-8, 1.0, 1e8]
LAMS = [0.0, 0.4]
UNCERTAINTY = ["zero", "positive"]


def library(kind: str, scale: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(stats (K, 2C), target (2C,)) of the named kind, times scale."""
    rng = np.random.default_rng(seed)
    one = np.r_[rng.normal(size=C), rng.uniform(0.5, 1.5, size=C)]
    distinct = np.c_[rng.normal(size=(32, C)), rng.uniform(0.5, 1.5, size=(32, C))]
    stats = {
        "1 asset": one[None],
        "2 identical": np.repeat(one[None], 2, axis=0),
        "32 identical": np.repeat(one[None], 32, axis=0),
        "2 identical + 3 others": np.vstack([np.repeat(one[None], 2, axis=0), distinct[:3]]),
        "32 distinct": distinct,
    }[kind]
    target = np.r_[rng.normal(size=C), rng.uniform(0.5, 1.5, size=C)]
    return stats * scale, target * scale


KINDS = ["1 asset", "2 identical", "32 identical", "2 identical + 3 others", "32 distinct"]


def reference(stats: np.ndarray, target: np.ndarray, u: np.ndarray, lam: float) -> np.ndarray:
    if np.all(stats == stats[0]):  # identical assets: the statistics term is the same for every w
        if lam == 0 or np.any(u == 0):
            return np.full(len(u), 1 / len(u))  # any w is optimal; least norm is uniform
        inverse = 1 / u
        return inverse / inverse.sum()  # argmin sum u w^2 on the simplex
    return reference_weights(stats, target, u, lam)


CASES = list(itertools.product(KINDS, UNCERTAINTY, LAMS, SCALES))


@pytest.mark.parametrize(("kind", "uncertainty", "lam", "scale"), CASES, ids=[str(c) for c in CASES])
def test_bridge_stays_finite_on_the_simplex_and_as_good_as_the_reference(kind, uncertainty, lam, scale):
    stats, target = library(kind, scale)
    k = len(stats)
    u = np.zeros(k) if uncertainty == "zero" else np.random.default_rng(1).uniform(0.2, 2.0, size=k)
    ref = reference(stats, target, u, lam)
    j_ref = objective(stats, target, u, lam, ref)
    tol = max(1e-9 * j_ref, 1e-13 * float(np.sum(stats**2, axis=1).mean() + target @ target))
    found = {}
    for method in ("exact", "paper"):
        sol = solve_bridge(stats, target, u, lam, method)
        w = sol.weights
        assert np.all(np.isfinite(w)) and np.all(w >= 0) and abs(w.sum() - 1) < 1e-12, (method, w)
        assert np.isfinite(sol.objective) and np.isfinite(sol.residual)
        assert np.all(np.isfinite(sol.stats))
        found[method] = sol.objective
    assert found["exact"] <= j_ref + tol, (found["exact"], j_ref)
    assert found["exact"] <= found["paper"] + tol
    if kind.endswith("identical") or kind == "1 asset":
        np.testing.assert_allclose(solve_bridge(stats, target, u, lam).weights, ref, atol=1e-9)

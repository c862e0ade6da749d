"""The bridge solver against independent QP solvers, on random and degenerate libraries."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from assetbridge.core import solve_bridge
from tests.support.reference_qp import objective, quadprog_weights, reference_weights

REL = 1e-9


def scale_of(stats, target) -> float:
    return float(np.mean(np.sum(stats**2, axis=1)) + target @ target)


def assert_matches_reference(stats, target, u, lam, method="exact"):
    sol = solve_bridge(stats, target, u, lam, method)
    w = sol.weights
    assert np.all(np.isfinite(w)) and np.all(w >= 0), w
    assert abs(w.sum() - 1) < 1e-12
    ref = reference_weights(stats, target, u, lam)
    j_ref = objective(stats, target, u, lam, ref)
    # 1e-9 relative to J; for targets inside the hull J can sit below what float64
    # statistics resolve at all (~1e-16 of their squared norm), hence the floor.
    tol = max(REL * j_ref, 1e-14 * scale_of(stats, target))
    assert sol.objective <= j_ref + tol, (sol.objective, j_ref)
    if method == "exact":
        assert sol.objective >= j_ref - tol, (sol.objective, j_ref)
    assert sol.objective == pytest.approx(objective(stats, target, u, lam, w), rel=1e-12, abs=1e-300)
    return sol


@st.composite
def libraries(draw, max_k=10, max_c=12):
    """Libraries with clustered, duplicated, rank-deficient and wildly scaled statistics."""
    k = draw(st.integers(1, max_k))
    c = draw(st.integers(1, max_c))
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    base = rng.normal(size=2 * c)
    spread = 10.0 ** draw(st.floats(-6, 1))
    stats = base + spread * rng.normal(size=(k, 2 * c))
    if draw(st.booleans()) and k > 1:  # duplicate assets
        dup = rng.integers(0, k, size=k // 2 + 1)
        stats[rng.integers(0, k, size=len(dup))] = stats[dup]
    if draw(st.booleans()):  # a constant column
        stats[:, rng.integers(0, 2 * c)] = 1.0
    stats[:, c:] = np.abs(stats[:, c:])  # stds are non-negative
    inside = draw(st.booleans())
    if inside:
        mix = rng.dirichlet(np.ones(k))
        target = mix @ stats
    else:
        target = base + spread * 3 * rng.normal(size=2 * c)
        target[c:] = np.abs(target[c:])
    u = rng.uniform(0, 2, size=k) * draw(st.sampled_from([0.0, 1.0]))
    lam = draw(st.sampled_from([0.0, 0.4, 3.0]))
    factor = 10.0 ** draw(st.sampled_from([-8, 0, 0, 8]))
    return stats * factor, target * factor, u, lam


@settings(max_examples=max(300, settings().max_examples))
@given(libraries())
def test_exact_attains_the_qp_optimum(lib):
    assert_matches_reference(*lib, method="exact")


@settings(max_examples=max(200, settings().max_examples))
@given(libraries())
def test_exact_is_never_worse_than_paper(lib):
    exact = solve_bridge(*lib, method="exact")
    paper = solve_bridge(*lib, method="paper")
    w = paper.weights
    assert np.all(np.isfinite(w)) and np.all(w >= 0) and abs(w.sum() - 1) < 1e-12
    # J of targets inside the hull can sit below what float64 statistics resolve (as in
    # assert_matches_reference); ties broken towards least norm then differ by rounding only
    assert exact.objective <= paper.objective * (1 + REL) + 1e-14 * scale_of(lib[0], lib[1])


def realistic_library(k, c, seed):
    rng = np.random.default_rng(seed)
    base_mean, base_std = rng.normal(size=c), rng.uniform(0.5, 1.5, size=c)
    shifts = rng.normal(size=(k, 1)) * rng.normal(size=(1, c)) * 0.3 + 0.2 * rng.normal(size=(k, c))
    stats = np.hstack([base_mean + shifts, base_std * rng.uniform(0.7, 1.3, size=(k, c))])
    target = np.r_[base_mean + 0.25 * rng.normal(size=c), base_std * rng.uniform(0.7, 1.3, size=c)]
    return stats, target, rng.uniform(0.2, 2.0, size=k)


@pytest.mark.parametrize("seed", range(5))
def test_exact_matches_quadprog_at_the_default_shapes(seed):
    stats, target, u = realistic_library(32, 768, seed)
    sol = assert_matches_reference(stats, target, u, 0.4)
    qp = quadprog_weights(stats, target, u, 0.4)
    assert np.abs(sol.weights - qp).max() < 1e-6


def test_paper_clip_is_worse_than_exact_when_weights_clip():
    stats, target, u = realistic_library(32, 768, 0)
    paper = solve_bridge(stats, target, u, 0.4, "paper")
    exact = solve_bridge(stats, target, u, 0.4, "exact")
    assert exact.objective < paper.objective


def test_paper_equals_the_closed_form_when_nothing_clips():
    rng = np.random.default_rng(3)
    stats = rng.normal(size=(3, 40))
    target = np.array([0.3, 0.3, 0.4]) @ stats
    u = np.ones(3)
    h = stats @ stats.T + 0.4 * np.diag(u)
    hinv_g = np.linalg.solve(h, stats @ target)
    hinv_1 = np.linalg.solve(h, np.ones(3))
    nu = (hinv_1.sum() * 0 + np.ones(3) @ hinv_g - 1) / (np.ones(3) @ hinv_1)
    closed = hinv_g - nu * hinv_1
    assert np.all(closed > 0)
    np.testing.assert_allclose(solve_bridge(stats, target, u, 0.4, "paper").weights, closed, rtol=1e-10)
    np.testing.assert_allclose(solve_bridge(stats, target, u, 0.4, "exact").weights, closed, rtol=1e-10)


@pytest.mark.parametrize("method", ["exact", "paper"])
def test_single_asset_gets_all_weight(method):
    stats = np.ones((1, 6))
    sol = solve_bridge(stats, np.zeros(6), np.zeros(1), 0.0, method)
    assert sol.weights.tolist() == [1.0]
    assert sol.residual == pytest.approx(np.sqrt(6))


@pytest.mark.parametrize("n", [2, 3, 32])
@pytest.mark.parametrize("u", [0.0, 1.0])
def test_identical_assets_share_weight_equally(n, u):
    """Ties go to the least-norm minimiser: identical assets split the weight."""
    row = np.random.default_rng(n).normal(size=20)
    stats = np.repeat(row[None], n, axis=0)
    for method in ("exact", "paper"):
        sol = solve_bridge(stats, row + 1.0, np.full(n, u), 0.0 if u == 0 else 0.4, method)
        np.testing.assert_allclose(sol.weights, np.full(n, 1 / n), atol=1e-12)


def test_duplicated_library_splits_each_weight_between_copies():
    rng = np.random.default_rng(7)
    stats = rng.normal(size=(3, 30))
    doubled = np.vstack([stats, stats])
    target = rng.normal(size=30)
    single = solve_bridge(stats, target, np.zeros(3), 0.0)
    double = solve_bridge(doubled, target, np.zeros(6), 0.0)
    np.testing.assert_allclose(double.weights[:3], double.weights[3:], atol=1e-9)
    np.testing.assert_allclose(double.weights[:3] * 2, single.weights, atol=1e-9)


def test_zero_statistics_give_uniform_weights():
    sol = solve_bridge(np.zeros((4, 10)), np.ones(10), np.zeros(4), 0.0)
    np.testing.assert_allclose(sol.weights, 0.25)


@pytest.mark.parametrize("factor", [1e-8, 1.0, 1e8])
def test_bridge_is_scale_invariant(factor):
    stats, target, u = realistic_library(16, 64, 11)
    base = solve_bridge(stats, target, u, 0.4).weights
    scaled = solve_bridge(stats * factor, target * factor, u * factor**2, 0.4).weights
    np.testing.assert_allclose(scaled, base, atol=1e-8)


def test_target_on_an_asset_picks_it_when_unregularised():
    stats, _, _ = realistic_library(8, 32, 5)
    sol = solve_bridge(stats, stats[3], np.zeros(8), 0.0)
    assert sol.weights[3] == pytest.approx(1.0, abs=1e-9)
    assert sol.residual == pytest.approx(0.0, abs=1e-6)


def test_bridge_statistics_and_residual_are_consistent():
    stats, target, u = realistic_library(10, 16, 2)
    sol = solve_bridge(stats, target, u, 0.4)
    np.testing.assert_allclose(sol.stats, sol.weights @ stats)
    assert sol.residual == pytest.approx(np.linalg.norm(sol.stats - target))


@pytest.mark.parametrize(
    "args, message",
    [
        ((np.zeros((0, 4)), np.zeros(4), np.zeros(0), 0.4), "K >= 1"),
        ((np.zeros((2, 4)), np.zeros(3), np.zeros(2), 0.4), "target"),
        ((np.zeros((2, 4)), np.zeros(4), np.zeros(3), 0.4), "uncertainty"),
    ],
)
def test_malformed_inputs_raise_clear_errors(args, message):
    with pytest.raises(ValueError, match=message):
        solve_bridge(*args)


def test_unknown_method_is_refused():
    with pytest.raises(ValueError, match="unknown bridge method"):
        solve_bridge(np.ones((2, 4)), np.ones(4), np.ones(2), 0.4, method="clip")


def test_exact_keeps_the_regulariser_when_the_data_cannot_tell_assets_apart():
    """Statistics near 1e8 with a constant coordinate and a duplicate pair: the target is matched
    exactly along a flat face of the data fit, and only lambda * sum u w^2, 1e-16 of the data's
    scale, chooses the point on it. exact must not trade that optimum for the least-norm point of
    the face (a case hypothesis found in test_exact_is_never_worse_than_paper)."""
    stats = np.array([[1e8, 2.6055519421166134e08], [1e8, 6.0082641300214656e07], [1e8, 2.2568716400200105e08],
                      [1e8, 3.8737645129027098e08], [1e8, 2.6055519421166134e08]])  # fmt: skip
    target = np.array([9.9999999999999985e07, 2.4505408414389628e08])
    u = np.array([0.15242046339858373, 1.9306460541788275, 0.9499045138314708, 1.8618257228444661, 1.5516587072617167])
    exact = solve_bridge(stats, target, u, 0.4, "exact")
    paper = solve_bridge(stats, target, u, 0.4, "paper")
    assert exact.objective <= paper.objective * (1 + 1e-9)
    assert exact.weights[0] > exact.weights[4]  # of the duplicates, the more certain one carries more


@settings(max_examples=max(200, settings().max_examples))
@given(libraries(max_k=24), st.integers(0, 2**32 - 1))
def test_exact_reaches_the_same_optimum_from_any_starting_face(lib, seed):
    """bridge_weights(start=...) is a warm start (a previous support, say), never another answer:
    from a random face, J is the cold solve's, on the degenerate libraries too (where the kept
    Cholesky factor meets a singular face and the loop goes on with whole-face solves)."""
    from assetbridge.core.bridge import bridge_weights, center_stats

    stats, target, u, lam = lib
    centered, b = center_stats(stats, target)
    gram, g = centered @ centered.T, centered @ b
    start = np.random.default_rng(seed).random(len(u)) < 0.5
    start[np.random.default_rng(seed).integers(len(u))] = True  # a face has at least one asset
    cold, _ = bridge_weights(gram, g, u, lam)
    warm, _ = bridge_weights(gram, g, u, lam, start=start)
    assert np.all(warm >= 0) and abs(warm.sum() - 1) < 1e-12
    j_cold, j_warm = (objective(stats, target, u, lam, w) for w in (cold, warm))
    tol = max(REL * j_cold, 1e-14 * scale_of(stats, target))
    assert abs(j_warm - j_cold) <= tol, (j_warm, j_cold)


@pytest.mark.parametrize("layout", ["contiguous", "view"])
def test_the_compiled_normalisation_is_the_documented_one(layout):
    """H = gram + lam diag(u) and g over H's mean diagonal; tolerances 1e-12 and 1e-10 of the
    larger of 1 and the largest entries (core.active_set.normalised), on a working set's view too."""
    from assetbridge.core.active_set import normalised

    rng = np.random.default_rng(3)
    a = rng.normal(size=(7, 5)) * 40.0
    gram, g, u, lam = a @ a.T, a @ rng.normal(size=5), rng.uniform(0, 2, size=7), 0.7
    if layout == "view":
        held = np.zeros((9, 9))
        held[:7, :7] = gram
        gram = held[:7, :7]
    h, rhs, reg, tol, floor = normalised(gram, g, u, lam)
    expected = gram + lam * np.diag(u)
    scale = np.trace(expected) / 7
    np.testing.assert_allclose(h, expected / scale, rtol=1e-14)
    np.testing.assert_allclose(rhs, g / scale, rtol=1e-14)
    np.testing.assert_allclose(reg, lam * u / scale, rtol=1e-14)
    diagonal = max(1.0, np.max(np.abs(np.diag(h))))
    assert tol == pytest.approx(1e-12 * max(diagonal, np.max(np.abs(rhs))), rel=1e-14)
    assert floor == pytest.approx(1e-10 * diagonal, rel=1e-14)
    zero = normalised(np.zeros((3, 3)), np.zeros(3), np.zeros(3), 0.0)  # no scale at all: left as given
    assert np.all(zero[0] == 0) and zero[3] == 1e-12 and zero[4] == 1e-10

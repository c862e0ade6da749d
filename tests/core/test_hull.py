"""Bridges on large libraries: the working-set exact solve finds the whole problem's optimum,
and the hull kept current change by change equals one built from scratch."""

from __future__ import annotations

import numpy as np
import pytest

from assetbridge.core import Hull, Library, LibrarySpec, solve_bridge
from assetbridge.core.bridge import bridge_weights, evaluate_bridge
from assetbridge.core.hull import FULL_SOLVE_MAX_K, GRAM_MAX_K, GROWING, PAPER_MAX_K, WORKING_SET
from assetbridge.core.screen import Screen
from tests.support.reference_qp import objective, quadprog_weights
from tests.support.scale import scaled

REL = 1e-9


def environments(rng, k: int, width: int, clusters: int = 6) -> np.ndarray:
    """Statistics as a fleet makes them: clusters of environments around a source, [mean; std]."""
    centres = rng.normal(size=(clusters, width)) * 0.5
    stats = centres[rng.integers(clusters, size=k)] + 0.1 * rng.normal(size=(k, width))
    stats[:, width // 2 :] = np.abs(stats[:, width // 2 :]) + 0.5
    return stats + 3.0  # far from the origin, as real statistics are


def full_exact(stats, target, u, lam):
    """The whole problem at once: the active set over the full Gram matrix."""
    centered = stats - stats.mean(axis=0)
    weights, _ = bridge_weights(centered @ centered.T, centered @ (target - stats.mean(axis=0)), u, lam, "exact")
    return evaluate_bridge(stats, target, u, lam, weights)


def targets(rng, stats):
    k = len(stats)
    inside = rng.dirichlet(np.ones(5)) @ stats[rng.choice(k, 5, replace=False)]
    outside = stats.mean(axis=0) + 2.0 * rng.normal(size=stats.shape[1])
    near = stats[rng.integers(k)] + 0.01 * rng.normal(size=stats.shape[1])
    return {"inside": inside, "outside": outside, "near-one": near}


@pytest.mark.parametrize("k", [FULL_SOLVE_MAX_K + 1, 400, 1024])
@pytest.mark.parametrize("lam", [0.0, 0.4, 50.0])
def test_the_working_set_finds_the_full_solves_optimum(k, lam):
    rng = np.random.default_rng(k + int(lam))
    stats = environments(rng, k, 24)
    u = rng.uniform(0, 2, size=k)
    hull = Hull.of(stats, u)
    for name, target in targets(rng, stats).items():
        mine = hull.solve(target, lam)
        full = full_exact(stats, target, u, lam)
        assert mine.objective <= full.objective * (1 + REL) + 1e-14, name
        assert mine.objective >= full.objective * (1 - REL) - 1e-14, name
        assert np.all(mine.weights >= 0) and abs(mine.weights.sum() - 1) < 1e-12
        assert mine.objective == pytest.approx(objective(stats, target, u, lam, mine.weights), rel=1e-12)


@pytest.mark.parametrize("lam", [0.4, 5.0])
def test_the_working_set_matches_an_independent_qp_solver(lam):
    rng = np.random.default_rng(7)
    k = 300
    stats = environments(rng, k, 16)
    u = rng.uniform(0.1, 2, size=k)  # quadprog needs a positive definite H
    for target in targets(rng, stats).values():
        mine = solve_bridge(stats, target, u, lam)
        reference = objective(stats, target, u, lam, quadprog_weights(stats, target, u, lam))
        assert mine.objective == pytest.approx(reference, rel=1e-7)


def test_duplicates_share_their_weight_as_in_the_full_solve():
    rng = np.random.default_rng(3)
    base = environments(rng, 100, 12)
    stats = np.vstack([base, base])  # every asset twice: 200 assets, ties everywhere
    u = np.tile(rng.uniform(0.5, 1.5, size=100), 2)
    target = base[:4].mean(axis=0)
    mine = Hull.of(stats, u).solve(target, 0.4)
    np.testing.assert_allclose(mine.weights[:100], mine.weights[100:], atol=1e-9)
    assert mine.objective == pytest.approx(full_exact(stats, target, u, 0.4).objective, rel=REL, abs=1e-14)


@pytest.mark.parametrize("factor", [1e-8, 1e8])
@pytest.mark.parametrize("lam, zero_u", [(0.0, False), (0.4, True)])
def test_degenerate_and_badly_scaled_libraries(factor, lam, zero_u):
    rng = np.random.default_rng(11)
    k = 260
    stats = environments(rng, k, 10) * factor
    u = np.zeros(k) if zero_u else rng.uniform(0, 2, size=k) * factor**2
    for target in targets(rng, stats).values():
        mine = Hull.of(stats, u).solve(target, lam)
        full = full_exact(stats, target, u, lam)
        assert np.isfinite(mine.weights).all() and abs(mine.weights.sum() - 1) < 1e-12
        floor = 1e-14 * float(np.mean(np.sum(stats**2, axis=1)))  # what float64 statistics resolve
        assert abs(mine.objective - full.objective) <= REL * full.objective + floor


def test_a_fleet_scale_library_bridges_exactly():
    """K = 4,096 at C = 768 in the full run (ASSETBRIDGE_RELIABILITY=full), smaller by default."""
    rng = np.random.default_rng(5)
    k, width = scaled(2048, 4096), scaled(64, 1536)
    stats = environments(rng, k, width)
    u = rng.uniform(0, 2, size=k)
    hull = Hull.of(stats, u)
    assert hull.gram is None  # above GRAM_MAX_K the hull keeps rows only
    for target in targets(rng, stats).values():
        mine = hull.solve(target, 0.4)
        full = full_exact(stats, target, u, 0.4)
        assert mine.objective == pytest.approx(full.objective, rel=REL, abs=1e-14)


def test_the_paper_method_is_refused_where_it_would_solve_a_huge_system():
    rng = np.random.default_rng(0)
    stats = environments(rng, PAPER_MAX_K + 1, 4)
    with pytest.raises(ValueError, match="working set"):
        Hull.of(stats, np.ones(len(stats))).solve(stats[0], 0.4, "paper")


# ---- the hull kept current --------------------------------------------------------------


def spec(k_max: int, rule: str = "paper") -> LibrarySpec:
    return LibrarySpec(dim=6, prompt_len=2, k_max=k_max, merge_rule=rule)  # type: ignore[arg-type]


def assert_current(lib: Library) -> None:
    kept = lib.hull()
    fresh = Hull.of(lib.stats_matrix(), [a.uncertainty for a in lib.assets])
    assert kept.size == fresh.size == lib.size
    np.testing.assert_array_equal(kept.stats, fresh.stats)
    np.testing.assert_array_equal(kept.uncertainty, fresh.uncertainty)
    if kept._screen is not None:  # the compressed rows (core.screen) follow every change
        fresh_codes = Screen.of(kept.stats.astype(np.float64) - kept.shift, kept.size)
        for mine, theirs in zip(kept._screen._parts(), fresh_codes._parts(), strict=True):
            np.testing.assert_array_equal(mine[: kept.size], theirs)
    if kept.gram is not None:  # centred on another point: the same Gram up to rounding
        c = kept.stats - kept.shift
        np.testing.assert_allclose(kept.gram, c @ c.T, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("k_max", [5, 300, GRAM_MAX_K + 40])
def test_submissions_merges_and_deletions_update_the_hull_in_place(k_max):
    rng = np.random.default_rng(k_max)
    lib = Library(spec(k_max, "count_weighted"))
    for a in environments(rng, 3, 12):
        lib.submit(rng.normal(size=(2, 6)), a, float(rng.uniform()))
    first = lib.hull()
    target = lib.assets[0].stats.astype(np.float64) + 0.05
    for i, a in enumerate(environments(rng, k_max + 20, 12)):  # past the budget: merges
        lib.submit(rng.normal(size=(2, 6)), a, float(rng.uniform()))
        if i == FULL_SOLVE_MAX_K + 10:
            lib.bridge(target)  # a first working set: from here on the hull keeps a Gram matrix (K <= 512)
    lib.remove(lib.assets[1].id)
    lib.remove(lib.assets[-1].id)
    assert lib.hull() is first  # never rebuilt
    assert (first.gram is not None) == (FULL_SOLVE_MAX_K < k_max <= GRAM_MAX_K)
    assert (first._screen is not None) == (k_max > FULL_SOLVE_MAX_K)
    assert_current(lib)
    direct = solve_bridge(lib.stats_matrix(), target, [a.uncertainty for a in lib.assets], lib.spec.lam)
    assert lib.bridge(target).objective == pytest.approx(direct.objective, rel=REL, abs=1e-14)


def test_the_hull_grows_no_larger_than_the_budget():
    rng = np.random.default_rng(1)
    k_max = 300
    lib = Library(spec(k_max))
    lib.submit(rng.normal(size=(2, 6)), environments(rng, 1, 12)[0], 0.5)
    lib.hull()
    for a in environments(rng, k_max - 1, 12):
        lib.submit(rng.normal(size=(2, 6)), a, 0.5)
    assert lib.hull()._rows.shape[0] == k_max  # doubling stops at k_max


def test_a_lower_budget_rebuilds_the_hull_once():
    rng = np.random.default_rng(2)
    lib = Library(spec(40))
    for a in environments(rng, 40, 12):
        lib.submit(rng.normal(size=(2, 6)), a, 0.5)
    lib.hull()
    lib.set_k_max(10)
    assert_current(lib)
    assert WORKING_SET < FULL_SOLVE_MAX_K < GRAM_MAX_K < PAPER_MAX_K


def test_a_library_of_float32_statistics_bridges_exactly_too():
    """A library's statistics are float32; its hull keeps them so and makes its O(K C)
    products in float32. The answer is still the float64 full solve's optimum."""
    rng = np.random.default_rng(9)
    k, width = scaled(1500, 4096), scaled(96, 1536)
    stats = environments(rng, k, width).astype(np.float32)
    u = rng.uniform(0, 2, size=k)
    hull = Hull.of(stats, u)
    assert hull.stats.dtype == np.float32
    exact = stats.astype(np.float64)
    for target in targets(rng, exact).values():
        mine = hull.solve(target, 0.4)
        full = full_exact(exact, target, u, 0.4)
        assert mine.objective == pytest.approx(full.objective, rel=REL, abs=1e-14)


def test_a_target_near_a_remembered_answer_starts_from_its_support():
    """An agent asking again with statistics that moved a little: the second solve starts from the
    first's support (fewer closed-form solves) and still finds the whole problem's optimum."""
    rng = np.random.default_rng(21)
    k = 1024
    stats = environments(rng, k, 64)
    u = rng.uniform(0, 2, size=k)
    for name, target in targets(rng, stats).items():
        hull = Hull.of(stats, u)
        first = hull.solve(target, 0.4)
        moved = target + 1e-3 * rng.normal(size=target.shape)
        again = hull.solve(moved, 0.4)
        cold = Hull.of(stats, u).solve(moved, 0.4)
        assert len(hull._recent) == 2, name
        assert again.rounds < cold.rounds, name  # (54 -> 4, 6 -> 1, 28 -> 1 closed-form solves when written)
        assert again.objective == pytest.approx(full_exact(stats, moved, u, 0.4).objective, rel=REL, abs=1e-14), name
        assert again.objective == pytest.approx(cold.objective, rel=1e-12, abs=1e-14), name
        assert first.objective == pytest.approx(full_exact(stats, target, u, 0.4).objective, rel=REL, abs=1e-14)


def test_any_remembered_support_gives_the_exact_answer():
    """A remembered support is only a first set: wrong ones (random, too short, naming rows past the
    library) change the work, never the answer."""
    rng = np.random.default_rng(22)
    k = 600
    stats = environments(rng, k, 32)
    u = rng.uniform(0, 2, size=k)
    hull = Hull.of(stats, u)
    for target in targets(rng, stats).values():
        b = target - hull.shift
        for support in (rng.choice(k, 5, replace=False), np.array([0]), rng.choice(k, 300, replace=False)):
            hull._recent = ((b, np.sort(support), np.inf),)
            mine = hull.solve(target, 0.4)
            assert mine.objective == pytest.approx(full_exact(stats, target, u, 0.4).objective, rel=REL, abs=1e-14)
        hull._recent = ((b, np.array([k + 5]), np.inf),)  # a row this library does not have: not used
        assert hull._remembered(b, k) is None


def test_a_deletion_forgets_the_remembered_supports():
    rng = np.random.default_rng(23)
    k = 300
    stats = environments(rng, k, 16)
    u = rng.uniform(0, 2, size=k)
    hull = Hull.of(stats, u)
    target = targets(rng, stats)["outside"]
    hull.solve(target, 0.4)
    assert hull._recent
    hull.delete(7)
    assert hull._recent == ()
    kept = np.delete(stats, 7, axis=0)
    mine = hull.solve(target, 0.4)
    assert mine.objective == pytest.approx(full_exact(kept, target, np.delete(u, 7), 0.4).objective, rel=REL, abs=1e-14)


def test_a_target_at_the_librarys_centre_mixes_nearly_every_asset_exactly():
    """The mean of the library's statistics: the penalty spreads weight over almost every asset, so the
    working set grows past GROWING and takes every violator per round; the answer is still the optimum."""
    rng = np.random.default_rng(24)
    k = 700
    stats = environments(rng, k, 48)
    u = rng.uniform(0.2, 2, size=k)
    mine = Hull.of(stats, u).solve(stats.mean(axis=0), 0.4)
    assert np.count_nonzero(mine.weights) > GROWING
    assert mine.objective == pytest.approx(full_exact(stats, stats.mean(axis=0), u, 0.4).objective, rel=REL, abs=1e-14)

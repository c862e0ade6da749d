"""The compressed statistics of core.screen: every estimate lies within its stated bound of the exact
product, at any scale, so the checks it decides are decided as the exact products would decide them."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from assetbridge.core.screen import Screen, Since


def rows_and_residuals(rng, scale: float, width: int = 300):
    rows = rng.normal(size=(200, width)) * rng.uniform(0.01, 3.0, size=(200, 1))
    rows[:5] *= 1e-6  # rows far shorter than the rest
    rows[5] = 0.0  # a row on the centre itself
    rows[6, :] = 0.0
    rows[6, 7] = 1.0  # one non-zero value
    rows[7] = rng.choice([-1.0, 1.0], size=width)  # every value at the peak: codes at the limits
    residuals = [rng.normal(size=width), rng.normal(size=width) * 1e-30, np.zeros(width), rows[9] * 3.0]
    return rows * scale, [r * scale for r in residuals]


def exact_products(rows, r):
    return np.array([float(np.dot(row.astype(np.longdouble), r.astype(np.longdouble))) for row in rows])


@pytest.mark.parametrize("scale", [1e-8, 1.0, 1e8])
def test_every_estimate_is_within_its_bound(scale):
    rng = np.random.default_rng(0)
    rows, residuals = rows_and_residuals(rng, scale)
    screen = Screen.of(rows, len(rows))
    skip = np.zeros(len(rows), dtype=bool)
    # residuals along a row's own coding error, where the bound's first term is tight
    coarse_codes = screen.scale[:, :1] * screen.high
    fine_codes = coarse_codes + screen.scale[:, 1:] * screen.low
    residuals += [rows[j] - coarse_codes[j] for j in (8, 9, 10)] + [rows[j] - fine_codes[j] for j in (8, 9)]
    for r in residuals:
        exact = exact_products(rows, r)
        # gaps with factor 1 and level 0 are the estimates themselves; with tol = -1e300 no row is "unsure",
        # so the coarse codes decide every row and the bound to test is the one they were decided on
        gap, unsure = screen.gaps(r, len(rows), skip, 1.0, 0.0, -1e300)
        assert len(unsure) == 0
        coarse = screen.rounding[:, 0] * np.linalg.norm(r) + screen.weight[:, 0] * own_error(r, rows.shape[1])
        assert np.all(np.abs(gap - exact) <= coarse), np.max(np.abs(gap - exact) - coarse)
        np.testing.assert_allclose(screen.estimates(r, len(rows)), gap, rtol=0, atol=0)
        # both levels of codes: a threshold that every row is near makes the fine codes run everywhere
        everywhere = float(np.max(np.abs(exact))) + 1.0
        fine_gap, _ = screen.gaps(r, len(rows), skip, 1.0, 0.0, everywhere)
        fine = screen.rounding[:, 1] * np.linalg.norm(r) + screen.weight[:, 1] * own_error(r, rows.shape[1])
        assert np.all(np.abs(fine_gap - exact) <= fine)
        if r is residuals[0]:  # a plain residual: the second level's bound is about 254x tighter
            assert np.median(fine[coarse > 0] / coarse[coarse > 0]) < 1 / 50


def own_error(r: np.ndarray, width: int) -> float:
    low = r.astype(np.float32).astype(np.float64)
    gamma = (width + 1) * 2.0**-24 / (1 - (width + 1) * 2.0**-24)
    return float(np.linalg.norm(r - low)) + gamma * float(np.linalg.norm(low)) + 1e-36 * width


def test_checks_decided_by_the_codes_agree_with_the_exact_products():
    rng = np.random.default_rng(1)
    rows, residuals = rows_and_residuals(rng, 1.0)
    screen = Screen.of(rows, len(rows))
    skip = np.zeros(len(rows), dtype=bool)
    skip[::10] = True
    r = residuals[0]
    exact = 2.0 * exact_products(rows, r)
    for level in np.quantile(exact, [0.0, 0.1, 0.5]):
        tol = 1e-3
        gap, unsure = screen.gaps(r, len(rows), skip, 2.0, float(level), tol)
        truth = exact - level
        decided = ~skip & ~np.isin(np.arange(len(rows)), unsure)
        assert np.array_equal(gap[decided] < -tol, truth[decided] < -tol)
        assert np.array_equal(np.abs(gap[decided]) <= tol, np.abs(truth[decided]) <= tol)
        assert np.all(np.abs(gap[decided]) > tol)  # a tie is never decided by the codes
        assert np.all(gap[skip] > 1e299)


def test_rows_change_in_place_as_a_fresh_coding_would_have_them():
    rng = np.random.default_rng(2)
    rows = rng.normal(size=(6, 40))
    screen = Screen.of(rows[:4], 8)
    screen.set(1, rows[4])
    screen.delete(0, 4)
    grown = screen.grown(16, 3)
    fresh = Screen.of(np.vstack([rows[4], rows[2], rows[3]]), 3)
    for mine, theirs in zip(grown._parts(), fresh._parts(), strict=True):
        np.testing.assert_array_equal(mine[:3], theirs)
    assert grown.nbytes > screen.copy().nbytes / 2 and grown.high.dtype == np.int8


def test_importing_the_core_loads_no_compiler():
    """numba (most of a second to import) loads with the first solve, not with the package: a CLI
    call that never bridges does not pay for it."""
    code = "import sys, assetbridge.core; assert 'numba' not in sys.modules, 'numba imported'"
    subprocess.run([sys.executable, "-c", code], check=True, cwd=Path(__file__).resolve().parents[2])


def test_bounds_handed_from_check_to_check_decide_only_what_they_must():
    """A solve's later checks skip the rows whose previous bound, moved by the most the residual's
    change allows, still clears the tolerance; each of those must clear it exactly too."""
    rng = np.random.default_rng(4)
    rows, residuals = rows_and_residuals(rng, 1.0)
    screen = Screen.of(rows, len(rows))
    skip = np.zeros(len(rows), dtype=bool)
    since = Since(np.linalg.norm(rows, axis=1) * (1 + 1e-12))
    r = residuals[0]
    level = float(np.quantile(2.0 * exact_products(rows, r), 0.05))
    tol = 1e-3
    read = []
    for step, size in enumerate([0.0, 1e-4, 1e-3, 1e-2, 0.3, 1e-5]):
        r = r + size * rng.normal(size=r.shape)
        level += size * 0.1
        skip[step * 7] = True  # members come and go
        skip[(step - 1) * 7] = False
        gap, unsure = screen.gaps(r, len(rows), skip, 2.0, level, tol, since)
        truth = 2.0 * exact_products(rows, r) - level
        decided = ~skip & ~np.isin(np.arange(len(rows)), unsure)
        assert np.array_equal(gap[decided] < -tol, truth[decided] < -tol)
        assert np.all(np.abs(gap[decided]) > tol)
        assert np.all(since.floor[~skip] <= truth[~skip] + 1e-12)  # the bounds handed on hold
        read.append(int(np.sum(~skip & (gap != since.floor))) if step else len(rows))
    assert read[1] < len(rows) / 2 and read[4] > read[1]  # a small move leaves most rows unread, a large one not


def test_a_first_level_pass_refined_decides_as_a_full_check():
    """gaps(resolve=False) leaves the rows its first level cannot decide to refine, which must then
    give the gaps, bounds and undecided rows that one full check gives."""
    rng = np.random.default_rng(5)
    rows, residuals = rows_and_residuals(rng, 1.0)
    screen = Screen.of(rows, len(rows))
    skip = np.zeros(len(rows), dtype=bool)
    skip[3::17] = True
    for r in residuals[:2] + residuals[3:]:
        exact = 2.0 * exact_products(rows, r)
        level, tol = float(np.quantile(exact, 0.2)), 1e-3 * float(np.max(np.abs(exact)) or 1.0)
        full, full_since = Since(np.ones(len(rows))), Since(np.ones(len(rows)))
        gap, unsure = screen.gaps(r, len(rows), skip, 2.0, level, tol, full_since)
        part, first = screen.gaps(r, len(rows), skip, 2.0, level, tol, full, resolve=False)
        assert len(first) > len(unsure)  # the first level leaves more undecided than both
        left = screen.refine(r, first, part, 2.0, level, tol, full)
        np.testing.assert_array_equal(left, unsure)
        np.testing.assert_array_equal(part, gap)
        np.testing.assert_array_equal(full.floor, full_since.floor)

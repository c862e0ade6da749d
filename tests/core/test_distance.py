"""W2 between diagonal Gaussians."""

import numpy as np
import pytest

from assetbridge.core import gaussian_w2, pairwise_w2, split_stats, stack_stats, stats_w2


def test_w2_of_one_dimensional_gaussians_is_the_closed_form():
    # For 1-D Gaussians W2^2 = (m1 - m2)^2 + (s1 - s2)^2.
    assert gaussian_w2([1.0], [2.0], [4.0], [6.0]) == pytest.approx(5.0)


def test_w2_is_a_metric_on_random_gaussians():
    rng = np.random.default_rng(0)
    m = rng.normal(size=(3, 16))
    s = rng.uniform(0.1, 2, size=(3, 16))

    def d(i, j):
        return gaussian_w2(m[i], s[i], m[j], s[j])

    assert d(0, 0) == 0
    assert d(0, 1) == pytest.approx(d(1, 0))
    assert d(0, 2) <= d(0, 1) + d(1, 2) + 1e-12


def test_stacked_and_pairwise_forms_agree():
    rng = np.random.default_rng(1)
    m, s = rng.normal(size=(4, 8)), rng.uniform(0.1, 2, size=(4, 8))
    stats = stack_stats(m, s)
    pw = pairwise_w2(stats)
    for i in range(4):
        for j in range(4):
            assert pw[i, j] == pytest.approx(gaussian_w2(m[i], s[i], m[j], s[j]))
    assert stats_w2(stats[0], stats[1]) == pytest.approx(pw[0, 1])
    mean, std = split_stats(stats)
    np.testing.assert_array_equal(mean, m)
    np.testing.assert_array_equal(std, s)

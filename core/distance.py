"""2-Wasserstein distance between diagonal Gaussians (docs/method.md, "Distance").

Feature statistics are read as N(mean, diag(std^2)). For diagonal Gaussians the
W2 distance is exact and cheap:

    W2^2 = ||mean_a - mean_b||^2 + ||std_a - std_b||^2

so the squared W2 between two stacked statistics vectors [mean; std] is their
squared Euclidean distance. Everything here works on the last axis and
broadcasts over the leading ones.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import ArrayLike


def gaussian_w2(mean_a: ArrayLike, std_a: ArrayLike, mean_b: ArrayLike, std_b: ArrayLike) -> np.ndarray | float:
    """W2 between N(mean_a, diag std_a^2) and N(mean_b, diag std_b^2).

    mean_*, std_*: (..., C). Returns (...) or a float for 1-D inputs.
    """
    mean_a, std_a, mean_b, std_b = (np.asarray(x, dtype=np.float64) for x in (mean_a, std_a, mean_b, std_b))
    sq = np.sum((mean_a - mean_b) ** 2, axis=-1) + np.sum((std_a - std_b) ** 2, axis=-1)
    out = np.sqrt(sq)
    return float(out) if out.ndim == 0 else out


def stats_w2(stats_a: ArrayLike, stats_b: ArrayLike) -> np.ndarray | float:
    """W2 between stacked statistics [mean; std]: (..., 2C) x (..., 2C) -> (...)."""
    diff = np.asarray(stats_a, dtype=np.float64) - np.asarray(stats_b, dtype=np.float64)
    out = np.sqrt(np.sum(diff * diff, axis=-1))
    return float(out) if out.ndim == 0 else out


def pairwise_w2(stats: ArrayLike) -> np.ndarray:
    """All pairwise W2 distances of a library's statistics: (K, 2C) -> (K, K)."""
    stats = np.asarray(stats, dtype=np.float64)
    diff = stats[:, None, :] - stats[None, :, :]
    out: np.ndarray = np.sqrt(np.sum(diff * diff, axis=-1))
    return out


def stack_stats(mean: ArrayLike, std: ArrayLike) -> np.ndarray:
    """[mean; std] along the last axis: (..., C), (..., C) -> (..., 2C)."""
    return np.concatenate([np.asarray(mean), np.asarray(std)], axis=-1)


def split_stats(stats: Any) -> tuple[Any, Any]:
    """Inverse of stack_stats: (..., 2C) -> ((..., C), (..., C)). Views, not copies; an array-like
    with a shape (a torch tensor, say) is sliced as it is, so gradients flow through."""
    if not hasattr(stats, "shape"):
        stats = np.asarray(stats)
    half = stats.shape[-1] // 2
    return stats[..., :half], stats[..., half:]

"""The capacity budget: where a new asset goes when the library is full.

docs/method.md, "The budget" (paper Eq. 13): below K_max a submission is
inserted; at K_max it is averaged into its nearest asset by W2. ``paper``
averages half/half; ``count_weighted`` weights each side by the submissions it
already carries, so an asset merged 40 times is not dragged half-way by the
41st.
"""

from __future__ import annotations

from collections.abc import Iterable
from typing import Literal, Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike

MergeRule = Literal["paper", "count_weighted"]
MERGE_RULES: tuple[str, ...] = ("paper", "count_weighted")


def merge_target(stats: np.ndarray, k_max: int, incoming: ArrayLike) -> int | None:
    """The budget rule for one submission into a library whose statistics are stats (K, 2C).

    None while K < k_max: the submission is inserted. At the budget, the index of
    its nearest asset (W2), into which it is averaged (core.library.merge_into).
    The server and core.Library both decide here.
    """
    if len(stats) < k_max:
        return None
    return nearest_asset(stats, incoming)


def nearest_asset(stats: ArrayLike, query: ArrayLike) -> int:
    """Index of the asset nearest to query in W2. stats: (K, 2C), query: (2C,).

    Exact (float64), in blocks of rows, so a large library needs no K x 2C float64 copy."""
    stats = np.asarray(stats)
    query = np.asarray(query, dtype=np.float64)
    squared = np.empty(len(stats))
    for start in range(0, len(stats), 256):
        diff = stats[start : start + 256].astype(np.float64) - query
        squared[start : start + 256] = np.einsum("ij,ij->i", diff, diff)
    return int(np.argmin(squared))


def closest_pair(stats: ArrayLike) -> tuple[int, int]:
    """(i, j), i < j: the two assets nearest to each other in W2. stats: (K, 2C), K >= 2."""
    return PairDistances(stats).closest()


class PairDistances:
    """Squared W2 distances between a library's assets, kept current while pairs merge (the
    k_max cut): K x K float64, from the Gram matrix of the centred statistics, so no K x K x 2C
    array is ever made; a merge updates one row in O(K C) and the next pair costs O(K^2).

    Slots keep the assets' order; an absorbed slot leaves the search. closest() returns the
    first pair (i, j), i < j, in row-major order among the nearest, as argmin over the upper
    triangle does."""

    def __init__(self, stats: ArrayLike) -> None:
        stats = np.asarray(stats, dtype=np.float64)
        self.shift = stats.mean(axis=0)
        self.centered = stats - self.shift
        norms = np.einsum("ij,ij->i", self.centered, self.centered)
        self.squared = norms[:, None] + norms[None, :] - 2.0 * (self.centered @ self.centered.T)
        np.maximum(self.squared, 0.0, out=self.squared)  # rounding can dip below zero
        self.squared[np.tril_indices(len(stats))] = np.inf
        self.alive = np.ones(len(stats), dtype=bool)

    def closest(self) -> tuple[int, int]:
        flat = int(np.argmin(self.squared))
        i, j = divmod(flat, len(self.squared))
        return i, j

    def merge(self, kept: int, absorbed: int, stats: ArrayLike) -> None:
        """Slot `kept` now holds these statistics; slot `absorbed` is gone."""
        self.alive[absorbed] = False
        self.squared[absorbed, :] = np.inf
        self.squared[:, absorbed] = np.inf
        row = np.asarray(stats, dtype=np.float64) - self.shift
        self.centered[kept] = row
        diff = self.centered - row
        distances = np.einsum("ij,ij->i", diff, diff)
        distances[~self.alive] = np.inf
        distances[kept] = np.inf
        self.squared[kept, kept + 1 :] = distances[kept + 1 :]
        self.squared[:kept, kept] = distances[:kept]


def keep_share(rule: MergeRule, kept_count: int, incoming_count: int) -> float:
    """Weight of the kept asset in the average; the incoming one gets 1 - share."""
    if rule == "paper":
        return 0.5
    if rule == "count_weighted":
        return kept_count / (kept_count + incoming_count)
    raise ValueError(f"unknown merge rule {rule!r}; expected one of {MERGE_RULES}")


def blend(kept: ArrayLike, incoming: ArrayLike, share: float) -> np.ndarray:
    """share * kept + (1 - share) * incoming, computed in float64, returned in kept's dtype."""
    out = share * np.asarray(kept, dtype=np.float64) + (1.0 - share) * np.asarray(incoming, dtype=np.float64)
    return out.astype(np.asarray(kept).dtype, copy=False)


class _Counted(Protocol):
    @property
    def count(self) -> int: ...


Counted = TypeVar("Counted", bound=_Counted)


def heaviest_first(assets: Iterable[Counted]) -> list[Counted]:
    """The order in which a library absorbs another's assets: most submissions first, ties in their order."""
    return sorted(assets, key=lambda a: -a.count)

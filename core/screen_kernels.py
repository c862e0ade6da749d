"""The compiled loops of core.screen (a pass over the int8 codes of every row with a residual) and of
core.hull's working set (moving its rows, its Gram matrix and its projections).

Sums in float32, in any order the compiler likes (reassociation lets it vectorise); core.screen's
error bound allows for any order. Cached on disk by numba like core.active_set, and the GIL is
released while they run.
"""

from __future__ import annotations

import numpy as np
from numba import njit

_SUMS = {"reassoc", "contract"}  # float32 sums in any order (vectorised): what core.screen's gamma allows for
DECIDED = 1e300  # the gap of a row that is not checked


@njit(cache=True, nogil=True, fastmath=_SUMS)
def code_products(codes: np.ndarray, k: int, r: np.ndarray, scale: np.ndarray, out: np.ndarray) -> None:
    """out[j] = scale[j] * (codes[j] . r) for the first k rows, summed in float32."""
    width = codes.shape[1]
    for i in range(k):
        total = np.float32(0.0)
        for j in range(width):
            total += np.float32(codes[i, j]) * r[j]
        out[i] = scale[i] * np.float64(total)


@njit(cache=True, nogil=True, fastmath=_SUMS)
def code_gaps(
    high: np.ndarray,
    low: np.ndarray,
    k: int,
    r: np.ndarray,
    scale: np.ndarray,
    rounding: np.ndarray,
    weight: np.ndarray,
    skip: np.ndarray,
    length: float,
    own: float,
    factor: float,
    level: float,
    tol: float,
    floor: np.ndarray,
    lengths: np.ndarray,
    moved: float,
    rise: float,
    resolve: bool,
    gap: np.ndarray,
    unsure: np.ndarray,
) -> int:
    """gap[j] = factor * (estimate of c_j . r) - level for the rows not skipped (DECIDED for those),
    from the high codes and, where that is not decided and resolve is set, the low codes too; the rows
    that the codes read leave within their bound of [-tol, tol] are listed in unsure; returns how many.

    floor[j] is a lower bound on row j's gap at the previous check, which moved the residual by a
    length of moved / factor and the level by rise: a row whose floor stays above tol after the
    largest change that allows (lengths[j] * moved + rise) is not read, and its gap is that bound.
    floor is updated to the bounds of this check (-DECIDED for the skipped rows)."""
    count = 0
    for i in range(k):
        if skip[i]:
            gap[i] = DECIDED
            floor[i] = -DECIDED
            continue
        kept = floor[i] - lengths[i] * moved - rise
        if kept > tol:
            gap[i] = kept
            floor[i] = kept
            continue
        coarse = _first_level(high, i, r)
        value = factor * scale[i, 0] * np.float64(coarse) - level
        bound = factor * (rounding[i, 0] * length + weight[i, 0] * own)
        if abs(value) <= tol + bound:
            if resolve:
                value, bound = _both_levels(
                    high, low, i, r, coarse, scale, rounding, weight, length, own, factor, level
                )
            if not resolve or abs(value) <= tol + bound:
                unsure[count] = i
                count += 1
        gap[i] = value
        floor[i] = value - bound
    return count


@njit(cache=True, nogil=True, fastmath=_SUMS)
def code_refine(
    high: np.ndarray,
    low: np.ndarray,
    rows: np.ndarray,
    r: np.ndarray,
    scale: np.ndarray,
    rounding: np.ndarray,
    weight: np.ndarray,
    length: float,
    own: float,
    factor: float,
    level: float,
    tol: float,
    floor: np.ndarray,
    gap: np.ndarray,
    unsure: np.ndarray,
) -> int:
    """The second level of code_gaps for the listed rows (those a first-level pass left undecided):
    gap and floor as code_gaps with resolve sets them; the rows still within their bound of [-tol, tol]
    are listed in unsure; returns how many."""
    count = 0
    for a in range(rows.shape[0]):
        i = rows[a]
        coarse = _first_level(high, i, r)
        value, bound = _both_levels(high, low, i, r, coarse, scale, rounding, weight, length, own, factor, level)
        if abs(value) <= tol + bound:
            unsure[count] = i
            count += 1
        gap[i] = value
        floor[i] = value - bound
    return count


@njit(cache=True, nogil=True, fastmath=_SUMS, inline="always")
def _first_level(high: np.ndarray, i: int, r: np.ndarray) -> np.float32:
    """Row i's first-level codes . r, summed in float32."""
    total = np.float32(0.0)
    for j in range(high.shape[1]):
        total += np.float32(high[i, j]) * r[j]
    return total


@njit(cache=True, nogil=True, fastmath=_SUMS, inline="always")
def _both_levels(
    high: np.ndarray,
    low: np.ndarray,
    i: int,
    r: np.ndarray,
    coarse: np.float32,
    scale: np.ndarray,
    rounding: np.ndarray,
    weight: np.ndarray,
    length: float,
    own: float,
    factor: float,
    level: float,
) -> tuple[float, float]:
    """Row i's gap from both levels of codes (coarse: its first level's float32 sum), and its bound."""
    fine = np.float32(0.0)
    for j in range(high.shape[1]):
        fine += np.float32(low[i, j]) * r[j]
    value = factor * (scale[i, 0] * np.float64(coarse) + scale[i, 1] * np.float64(fine)) - level
    return value, factor * (rounding[i, 1] * length + weight[i, 1] * own)


# ---- the working set's own bookkeeping (core.hull._WorkingSet), compiled: as numpy calls these were
# a fifth of a large bridge (a few dozen microseconds each, several per round)


@njit(cache=True, nogil=True)
def compact(rows: np.ndarray, gram: np.ndarray, projections: np.ndarray, idx: np.ndarray, kept: np.ndarray) -> int:
    """Keep the members where kept (n,) is True, in their order, moving rows, Gram entries,
    projections and indices up in place; returns how many are kept. (Reading position where[a] >= a
    never reads an entry already overwritten.)"""
    where = np.flatnonzero(kept)
    m = where.shape[0]
    for a in range(m):
        source = where[a]
        if source != a:
            rows[a, :] = rows[source, :]
        for b in range(m):
            gram[a, b] = gram[source, where[b]]
        projections[a] = projections[source]
        idx[a] = idx[source]
    return m


@njit(cache=True, nogil=True, fastmath=_SUMS)
def gather_centred(
    stats: np.ndarray, entering: np.ndarray, shift: np.ndarray, b: np.ndarray, rows: np.ndarray, projections: np.ndarray
) -> None:
    """rows[i] = stats[entering[i]] - shift in float64 and projections[i] = rows[i] . b, summed in any
    order (vectorised: a third of the time of the sum in order; float64, as accurate)."""
    width = stats.shape[1]
    for i in range(entering.shape[0]):
        source = entering[i]
        total = 0.0
        for j in range(width):
            value = np.float64(stats[source, j]) - shift[j]
            rows[i, j] = value
            total += value * b[j]
        projections[i] = total


@njit(cache=True, nogil=True)
def support_level(
    gram: np.ndarray, w: np.ndarray, projections: np.ndarray, u: np.ndarray, lam: float, factor: float
) -> tuple[float, float]:
    """On the working set, gradient_i = factor (G w - p + lam u w)_i: (its mean over the support
    (w > 0), its largest magnitude over the set)."""
    n = w.shape[0]
    level, count, largest = 0.0, 0, 0.0
    for i in range(n):
        total = 0.0
        for j in range(n):
            total += gram[i, j] * w[j]
        value = factor * (total - projections[i] + lam * u[i] * w[i])
        largest = max(largest, abs(value))
        if w[i] > 0:
            level += value
            count += 1
    return level / max(count, 1), largest

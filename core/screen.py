"""A compressed copy of a large library's centred statistics, for the working set's optimality checks
(core.hull; docs/method.md, "The checks, on compressed statistics with a guarantee").

Each centred row c_j = a_j - m is kept as int8 codes q_j with a scale s_j (c_j ~ s_j q_j) and int8
codes of what those leave, 254 times finer: two bytes a value, half the float32 statistics, and a
pass over the first level moves a quarter of their bytes. The products are not rounded guesses:
each comes with a bound on its error that holds for any data,

    |c_j . r - s_j (q_j . r')|  <=  e_j ||r|| + s_j ||q_j|| (||r - r'|| + gamma ||r'||) + tiny,

with e_j = ||c_j - s_j q_j|| (the codes' rounding, computed once per row), r' = r in float32 and
gamma = (D + 1) u / (1 - (D + 1) u) for D terms summed in float32 (u = 2^-24) in any order, which
covers the compiled loop's reordering; the same with both levels. A check that is decided beyond
the bound is decided as the exact product would decide it; only rows within the bound of the
threshold are recomputed from the statistics themselves.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

LEVELS = 127  # int8 codes in [-LEVELS, LEVELS]
_UNIT = 2.0**-24  # float32's unit roundoff
_TINY = 1e-36  # an absolute allowance per term for products that underflow in float32


def _kernels() -> ModuleType:
    """The compiled loops (core.screen_kernels), imported on first use: importing numba takes most of
    a second, which a process that never bridges a large library should not pay."""
    from . import screen_kernels

    return screen_kernels


class Since:
    """What one check of a solve tells the next: each row's lower bound on its gap, and the residual and
    level they were taken at. lengths: (k,) an upper bound on each ||c_j||."""

    def __init__(self, lengths: np.ndarray) -> None:
        self.lengths = lengths
        self.floor = np.full(len(lengths), -1e300)
        self.residual: np.ndarray | None = None
        self.level = 0.0


class Screen:
    """Two bytes per value of each centred row: int8 codes q_j with a scale s_j, and int8 codes q'_j of
    what they leave (c_j - s_j q_j, at most s_j / 2 a value) with the scale s_j / 254, so that
    s_j q_j + s_j / 254 q'_j is as close as 16-bit codes; and each level's two error coefficients (the
    codes' rounding e_j, and the length that multiplies the residual's own errors). A check reads the
    first level of every row, half the bytes of a 16-bit copy, and the second only where the first
    leaves it undecided (about a tenth of the rows). Buffers of the hull's capacity; a row changes in
    O(C)."""

    def __init__(self, capacity: int, width: int) -> None:
        self.width = width
        self.high = np.zeros((capacity, width), dtype=np.int8)
        self.low = np.zeros((capacity, width), dtype=np.int8)
        self.scale = np.zeros((capacity, 2))
        self.rounding = np.zeros((capacity, 2))  # e_j of each level, with an allowance for computing it
        self.weight = np.zeros((capacity, 2))  # the coded row's length bound, which multiplies r's own errors

    @classmethod
    def of(cls, centred: np.ndarray, capacity: int) -> Screen:
        screen = cls(capacity, centred.shape[1])
        screen.set(slice(0, len(centred)), centred)
        return screen

    def set(self, index: int | slice, centred: np.ndarray) -> None:
        """Code the centred row(s) (float64) at index."""
        rows = np.atleast_2d(centred)
        peak = np.max(np.abs(rows), axis=1)
        scale = np.where(peak > 0, peak / LEVELS, 0.0)
        fine = scale / (2 * LEVELS)
        high = np.clip(np.rint(rows / np.where(scale > 0, scale, 1.0)[:, None]), -LEVELS, LEVELS)
        left = rows - scale[:, None] * high
        low = np.clip(np.rint(left / np.where(fine > 0, fine, 1.0)[:, None]), -LEVELS, LEVELS)
        length = np.linalg.norm(rows, axis=1)
        coarse_error = np.linalg.norm(left, axis=1)
        fine_error = np.linalg.norm(left - fine[:, None] * low, axis=1)
        coarse_length = scale * np.linalg.norm(high, axis=1)
        shape = self.scale[index].shape
        self.high[index] = high.astype(np.int8).reshape(self.high[index].shape)
        self.low[index] = low.astype(np.int8).reshape(self.low[index].shape)
        self.scale[index] = np.stack([scale, fine], axis=1).reshape(shape)
        slack = 1e-13 * length
        self.rounding[index] = (np.stack([coarse_error, fine_error], axis=1) * (1 + 1e-9) + slack[:, None]).reshape(
            shape
        )
        both = coarse_length + fine * np.linalg.norm(low, axis=1)
        self.weight[index] = (np.stack([coarse_length, both], axis=1) * (1 + 1e-9)).reshape(shape)

    def delete(self, index: int, size: int) -> None:
        """Remove row index of size rows, the later ones moving up."""
        for part in self._parts():
            part[index : size - 1] = part[index + 1 : size]

    def grown(self, capacity: int, size: int) -> Screen:
        other = Screen(capacity, self.width)
        for mine, theirs in zip(self._parts(), other._parts()):  # noqa: B905 - Python 3.9 (the same parts)
            theirs[:size] = mine[:size]
        return other

    def copy(self) -> Screen:
        other = Screen(0, self.width)
        other.high, other.low, other.scale, other.rounding, other.weight = (part.copy() for part in self._parts())
        return other

    def _parts(self) -> tuple[np.ndarray, ...]:
        return self.high, self.low, self.scale, self.rounding, self.weight

    @property
    def nbytes(self) -> int:
        return sum(part.nbytes for part in self._parts())

    def estimates(self, r: np.ndarray, k: int) -> np.ndarray:
        """Estimates of c_j . r for the first k rows (no bound: for rankings); r float64 (C,)."""
        out = np.empty(k)
        _kernels().code_products(self.high, k, r.astype(np.float32), self.scale[:, 0], out)
        return out

    def gaps(
        self,
        r: np.ndarray,
        k: int,
        skip: np.ndarray,
        factor: float,
        level: float,
        tol: float,
        since: Since | None = None,
        resolve: bool = True,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The optimality check's gaps factor * c_j . r - level of the first k rows, those in skip
        (k,) bool left out (a huge gap), from the codes; and the rows whose estimate is within its
        bound of [-tol, tol], whose gaps the caller must compute exactly. Any other row's gap has
        the sign and the side of tol of its exact value (for a row that since's bounds decide, the
        gap is that bound). since: what the previous check of the same solve left, updated here.
        resolve=False reads the first level only: the rows it leaves undecided are listed (their gaps
        are estimates), for refine to decide if the caller needs them decided."""
        low, length, own = self._residual_terms(r)
        if since is None:
            since = Since(np.ones(k))
        moved = factor * float(np.linalg.norm(r - since.residual)) * (1 + 1e-9) if since.residual is not None else 0.0
        rise = level - since.level
        gap, unsure = np.empty(k), np.empty(k, dtype=np.int64)
        count = _kernels().code_gaps(
            self.high, self.low, k, low, self.scale, self.rounding, self.weight, skip, length, own,
            factor, level, tol, since.floor, since.lengths, moved, rise, resolve, gap, unsure,
        )  # fmt: skip
        since.residual, since.level = r.copy(), level
        return gap, unsure[:count]

    def refine(
        self, r: np.ndarray, rows: np.ndarray, gap: np.ndarray, factor: float, level: float, tol: float, since: Since
    ) -> np.ndarray:
        """Decide the rows a gaps(..., resolve=False) of the same r, factor, level and tol left undecided,
        from both levels of codes: their gaps and since's bounds as gaps with resolve would have made them;
        returns the rows still undecided, for the caller to compute exactly."""
        low, length, own = self._residual_terms(r)
        unsure = np.empty(len(rows), dtype=np.int64)
        count = _kernels().code_refine(
            self.high, self.low, rows, low, self.scale, self.rounding, self.weight, length, own, factor, level, tol,
            since.floor, gap, unsure,
        )  # fmt: skip
        return unsure[:count]

    def _residual_terms(self, r: np.ndarray) -> tuple[np.ndarray, float, float]:
        """r in float32, ||r||, and the bound on r's own errors in a product: its float32 rounding and
        float32 sums of width terms in any order (gamma), with an allowance for underflow."""
        low = r.astype(np.float32)
        low64 = low.astype(np.float64)
        gamma = (self.width + 1) * _UNIT / (1 - (self.width + 1) * _UNIT)
        own = float(np.linalg.norm(r - low64)) + gamma * float(np.linalg.norm(low64)) + _TINY * self.width
        return low, float(np.linalg.norm(r)), own


def warm_up() -> None:
    """Load (or compile) the products' loop."""
    screen = Screen.of(np.ones((2, 3)), 2)
    screen.estimates(np.ones(3), 2)
    since = Since(np.ones(2))
    _, unsure = screen.gaps(np.ones(3), 2, np.zeros(2, dtype=np.bool_), 1.0, 0.0, 0.0, since, resolve=False)
    screen.refine(np.ones(3), unsure, np.zeros(2), 1.0, 0.0, 0.0, since)
    loops = _kernels()  # and the working set's bookkeeping (core.hull)
    rows, gram, ones = np.ones((2, 3)), np.eye(2), np.ones(2)
    loops.gather_centred(np.ones((2, 3), dtype=np.float32), np.arange(2), np.zeros(3), np.ones(3), rows, ones)
    loops.gather_centred(np.ones((2, 3)), np.arange(2), np.zeros(3), np.ones(3), rows, ones)
    loops.support_level(gram[:2, :2], ones, ones, ones, 0.4, 1.0)
    loops.compact(rows, gram, ones, np.arange(2), np.array([True, False]))

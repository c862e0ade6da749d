"""A library's statistics prepared for bridges, kept current change by change, and the one
place that answers a bridge (``Hull.solve``; docs/method.md, "The bridge").

The statistics are held centred on a fixed point m (the library's mean when the hull was
built): on the simplex A w - b = (A - m 1^T) w - (b - m), so J is unchanged, and the Gram
matrix loses the large common component of statistics that all sit near the source's.
Submissions, merges and deletions update the rows (and, for libraries up to GRAM_MAX_K
assets, the Gram matrix) in O(K C) each; nothing is rebuilt.

``exact`` solves small libraries whole (the active set of core.bridge over the cached Gram
matrix). A larger library is solved on a working set: the WORKING_SET assets nearest the
target in W2, then the optimality (KKT) conditions are checked on every asset, one
product of the statistics with the residual, O(K C), made on their compressed copy with a
guaranteed error bound (core.screen); violators join the set and it is solved again until none
remains. The answer is the whole problem's optimum, ties broken towards the least-norm point as
the full solve does (docs/method.md, "Large libraries").
"""

from __future__ import annotations

from types import ModuleType

import numpy as np
from numpy.typing import ArrayLike

from .bridge import (
    SOLVED_METHODS,
    BridgeMethod,
    BridgeSolution,
    bridge_weights,
    check_finite_target,
    retrieval_weights,
)
from .screen import Screen, Since

WORKING_SET = 64  # assets in a first working set
ENTERING = WORKING_SET // 2  # the most violating assets that join the set per round
GROWING = 256  # a working set of this size or more takes up to its own size in entering assets per round
FULL_SOLVE_MAX_K = 128  # up to this size exact solves the whole library at once
GRAM_MAX_K = 512  # up to this size the hull keeps the K x K Gram matrix
PAPER_MAX_K = 1024  # the paper's closed form is a K x K solve over every asset; refused above this
RECENT = 16  # answers a hull remembers as first sets for targets near theirs (an agent asking again)
TOLERANCE = 1e-10  # a KKT gap below this (in units of H's mean diagonal, relative to the gradients) is a tie


def solve_bridge(
    stats: ArrayLike, target: ArrayLike, uncertainty: ArrayLike, lam: float, method: BridgeMethod = "exact"
) -> BridgeSolution:
    """Bridge weights of a library for one target.

    stats: (K, 2C) rows [mean; std]; target: (2C,); uncertainty: (K,) >= 0;
    lam >= 0. K must be at least 1 (an empty library has no bridge).
    """
    stats = np.asarray(stats, dtype=np.float64)
    target = np.asarray(target, dtype=np.float64)
    uncertainty = np.asarray(uncertainty, dtype=np.float64)
    if stats.ndim != 2 or stats.shape[0] == 0:
        raise ValueError(f"stats must be (K, 2C) with K >= 1, got shape {stats.shape}")
    if target.shape != (stats.shape[1],):
        raise ValueError(f"target must have shape ({stats.shape[1]},), got {target.shape}")
    if uncertainty.shape != (stats.shape[0],):
        raise ValueError(f"uncertainty must have shape ({stats.shape[0]},), got {uncertainty.shape}")
    return Hull.of(stats, uncertainty).solve(target, lam, method)


class Hull:
    """The statistics (K, 2C) as given, a fixed centre m, the squared norms of the centred rows, the
    uncertainties and, for a working set on up to GRAM_MAX_K assets, the Gram matrix of the centred
    rows (A - m): made the first time such a solve needs it, then kept current."""

    def __init__(
        self, width: int, shift: np.ndarray | None = None, capacity: int = 8, dtype: type = np.float64
    ) -> None:
        self.width = width
        self.shift = np.zeros(width) if shift is None else np.asarray(shift, dtype=np.float64).copy()
        self.size = 0
        # float32 statistics (a library's) are kept as float32: exact, and half the memory traffic of
        # the two O(K C) products a large bridge makes; everything else is float64
        self._rows: np.ndarray = np.empty((capacity, width), dtype=dtype)
        self._norms = np.empty(capacity)
        self._u = np.empty(capacity)
        self._gram: np.ndarray | None = None
        # the whole library centred on its current mean, for solves over every asset: made on
        # demand after a change, so a library and a fresh copy of it answer bit for bit alike
        # (and the rows as float64, which the evaluation of its answer reuses)
        self._whole: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray] | None = None
        # int8 codes of the centred rows for the working set's checks (core.screen): made by the first
        # working-set solve, then kept current
        self._screen: Screen | None = None
        # the last RECENT working-set answers, (centred target, support, residual norm), newest last: a
        # target near one of them starts from its support (any first set gives the same answer; a near
        # one saves the ranking pass and most rounds). A tuple, replaced whole: solves in threads read it.
        self._recent: tuple[tuple[np.ndarray, np.ndarray, float], ...] = ()

    @classmethod
    def of(cls, stats: ArrayLike, uncertainty: ArrayLike) -> Hull:
        """A hull of these statistics (K, 2C), centred on their mean; float32 statistics stay float32."""
        given = np.asarray(stats)
        dtype = np.float32 if given.dtype == np.float32 else np.float64
        stats = given.astype(np.float64)
        k = len(stats)
        hull = cls(stats.shape[1], stats.mean(axis=0) if k else None, max(8, k), dtype)
        hull.size = k
        hull._rows[:k] = stats
        centered = stats - hull.shift
        hull._norms[:k] = np.einsum("ij,ij->i", centered, centered)
        hull._u[:k] = np.asarray(uncertainty, dtype=np.float64)
        return hull

    # ---- views -----------------------------------------------------------------------

    @property
    def stats(self) -> np.ndarray:
        """(K, 2C) in the dtype kept."""
        return self._rows[: self.size]

    def _exact_rows(self, idx: np.ndarray | slice = slice(None)) -> np.ndarray:
        return self._rows[: self.size][idx].astype(np.float64, copy=False)  # float64 rows: a view, never written

    @property
    def uncertainty(self) -> np.ndarray:
        return self._u[: self.size]

    @property
    def gram(self) -> np.ndarray | None:
        """(K, K) of the centred rows, when kept."""
        return None if self._gram is None else self._gram[: self.size, : self.size]

    def nbytes(self) -> int:
        """Memory held, in bytes (the whole-library tuple of a small library's solves included)."""
        held = self._rows.nbytes + self._norms.nbytes + self._u.nbytes
        held += 0 if self._whole is None else sum(part.nbytes for part in self._whole)
        held += 0 if self._screen is None else self._screen.nbytes
        return held + (0 if self._gram is None else self._gram.nbytes)

    def copy(self) -> Hull:
        """An independent copy: one may change while bridges run on the other."""
        other = Hull(self.width, self.shift, 0, self._rows.dtype.type)
        other.size = self.size
        other._rows, other._norms, other._u = self._rows.copy(), self._norms.copy(), self._u.copy()
        other._gram = None if self._gram is None else self._gram.copy()
        other._whole = self._whole  # replaced after a change, never written in place
        other._screen = None if self._screen is None else self._screen.copy()
        other._recent = self._recent  # never written in place; indices stay valid until a delete
        return other

    # ---- changes: O(K C) each ------------------------------------------------------------

    def append(self, stats: ArrayLike, uncertainty: float, limit: int | None = None) -> None:
        """Add a row at the end; the buffers grow by doubling, never beyond limit (the library's k_max)."""
        if self.size == 0:
            self.shift = np.asarray(stats, dtype=np.float64).copy()  # a first asset: centre on it
        if self.size == self._rows.shape[0]:
            grown = 2 * self.size
            self._grow(max(self.size + 1, min(grown, limit) if limit else grown))
        self.size += 1
        if self._gram is not None and self.size > self._gram.shape[0]:
            self._gram = None  # beyond GRAM_MAX_K: the working set computes what it needs
        self._set(self.size - 1, stats, uncertainty)

    def replace(self, index: int, stats: ArrayLike, uncertainty: float) -> None:
        self._set(index, stats, uncertainty)

    def delete(self, index: int) -> None:
        self._whole = None
        self._recent = ()  # the rows after index move up: the remembered supports no longer name them
        k = self.size
        self._rows[index : k - 1] = self._rows[index + 1 : k]
        self._norms[index : k - 1] = self._norms[index + 1 : k]
        self._u[index : k - 1] = self._u[index + 1 : k]
        if self._screen is not None:
            self._screen.delete(index, k)
        if self._gram is not None:
            kept = np.r_[0:index, index + 1 : k]
            self._gram[: k - 1, : k - 1] = self._gram[np.ix_(kept, kept)]
        self.size -= 1

    def _set(self, index: int, stats: ArrayLike, uncertainty: float) -> None:
        self._whole = None
        self._rows[index] = np.asarray(stats, dtype=np.float64)
        row = self._rows[index].astype(np.float64)  # as kept (float32 statistics stay float32)
        self._norms[index] = (row - self.shift) @ (row - self.shift)
        self._u[index] = uncertainty
        if self._screen is not None:
            self._screen.set(index, row - self.shift)
        if self._gram is not None:
            products = (self._exact_rows() - self.shift) @ (row - self.shift)
            self._gram[index, : self.size] = products
            self._gram[: self.size, index] = products

    def _rebuild_gram(self) -> None:
        gram = np.empty((min(self._rows.shape[0], GRAM_MAX_K),) * 2)
        centered = self._exact_rows() - self.shift
        gram[: self.size, : self.size] = centered @ centered.T
        self._gram = gram

    def _grow(self, capacity: int) -> None:
        k = self.size
        rows, norms, u = np.empty((capacity, self.width), self._rows.dtype), np.empty(capacity), np.empty(capacity)
        rows[:k], norms[:k], u[:k] = self._rows[:k], self._norms[:k], self._u[:k]
        self._rows, self._norms, self._u = rows, norms, u
        if self._screen is not None:
            self._screen = self._screen.grown(capacity, k)
        side = min(capacity, GRAM_MAX_K)
        if self._gram is not None and side > self._gram.shape[0]:
            gram = np.empty((side, side))
            gram[:k, :k] = self._gram[:k, :k]
            self._gram = gram

    # ---- the bridge --------------------------------------------------------------------

    def solve(self, target: ArrayLike, lam: float, method: BridgeMethod = "exact") -> BridgeSolution:
        """The bridge for target statistics (2C,); a non-finite target is a ValueError."""
        target = np.asarray(target, dtype=np.float64)
        check_finite_target(target)
        k = self.size
        if method not in SOLVED_METHODS:
            distances = np.linalg.norm(self._exact_rows() - target, axis=1)
            return self._evaluate(target, lam, retrieval_weights(distances, method), 0)
        if method == "paper" and k > PAPER_MAX_K:
            raise ValueError(
                f"the paper's closed form solves all {k} assets at once; it is offered up to {PAPER_MAX_K} "
                "(use exact, which solves any size on a working set)"
            )
        if method == "paper" or k <= FULL_SOLVE_MAX_K:
            shift, centered, gram, _ = self._whole_library()
            weights, rounds = bridge_weights(gram, centered @ (target - shift), self.uncertainty, lam, method)
            return self._evaluate(target, lam, weights, rounds)
        if self._gram is None and k <= GRAM_MAX_K:  # the first working set of this size: O(K^2 C) once
            self._rebuild_gram()
        weights, rounds, residual = self._working_set(target, lam)
        return self._evaluate(target, lam, weights, rounds, residual)

    def _whole_library(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        whole = self._whole
        if whole is None or len(whole[1]) != self.size:
            exact = np.array(self.stats, dtype=np.float64)  # a copy: copies of this hull share the tuple
            shift = exact.mean(axis=0)
            centered = exact - shift
            whole = self._whole = (shift, centered, centered @ centered.T, exact)
        return whole

    def _screened(self) -> Screen:
        if self._screen is None:  # the first working set: O(K C) once, then kept current
            self._screen = Screen.of(self._exact_rows() - self.shift, self._rows.shape[0])
        return self._screen

    def _working_set(self, target: np.ndarray, lam: float) -> tuple[np.ndarray, int, np.ndarray]:
        """(weights, closed-form solves used, the residual A w - b formed from the set's centred rows)."""
        rows, u, k = self.stats, self.uncertainty, self.size
        screen = self._screened()
        b = target - self.shift
        # the nearest assets in W2 first: ||c_j - b||^2 = ||c_j||^2 - 2 c_j.b + ||b||^2 for the centred c_j and
        # b; any first set gives the same answer, so the screen's estimates of c_j.b rank them (ranking by
        # c_j.b / ||c_j|| instead was 4% faster for far targets and 4% slower for near ones: a tie)
        first = self._remembered(b, k)
        if first is None:
            estimate = screen.estimates(b, k)
            first = np.sort(np.argpartition(self._norms[:k] - 2.0 * estimate, WORKING_SET)[:WORKING_SET])
        ws = _WorkingSet(self, first, b)
        # J's gradient, compared in units of the mean diagonal of H (as bridge_weights normalises)
        scale = float(np.mean(self._norms[:k] + lam * u)) or 1.0
        since = Since(np.sqrt(self._norms[:k]) * (1 + 1e-12))  # ||c_j||, for the bounds checks hand on
        rounds, ties_added, pruning = 0, False, True
        dropped = np.zeros(k, dtype=bool)
        while True:
            n, idx = ws.n, ws.idx[: ws.n]
            sub_w, used = bridge_weights(ws.gram[:n, :n], ws.projections[:n], u[idx], lam)
            rounds += used
            residual = sub_w @ ws.rows[:n] - b  # A w - b, centred
            # The KKT conditions on every asset: each gradient's gap to the level of the support. On the
            # working set the centred products are G w - p (exact, float64); off it, the screen's estimates,
            # each within a bound of the exact product: an asset whose estimate is decided beyond its bound
            # is decided, the others (within the bound of the tolerance) are computed from their rows.
            level, largest = _loops().support_level(
                ws.gram[:n, :n], sub_w, ws.projections[:n], u[idx], lam, 2.0 / scale
            )
            tol = TOLERANCE * max(1.0, largest)
            # The first level of codes alone, first: while it finds violators beyond doubt, the rows it leaves
            # undecided need not be decided (any violators may enter; only the last check must decide all)
            gap, unsure = screen.gaps(residual, k, ws.chosen, 2.0 / scale, level, tol, since, resolve=False)
            if len(unsure):
                certain = gap < -tol
                certain[unsure] = False
                if certain.any():  # violators beyond doubt: the undecided rows may stay so
                    unsure = unsure[:0]
                else:
                    unsure = screen.refine(residual, unsure, gap, 2.0 / scale, level, tol, since)
            if len(unsure):
                exact = (rows[unsure].astype(np.float64) - self.shift) @ residual
                gap[unsure] = 2.0 * exact / scale - level
            violating = np.flatnonzero(gap < -tol)
            if len(violating):
                # a set past GROWING members doubles per round at most: a target that mixes a large share of
                # the library (near its centre) would otherwise take K / ENTERING rounds
                size = ENTERING if ws.n < GROWING else len(violating)
                entering = violating[np.argsort(gap[violating])[:size]]
            elif not ties_added:  # let assets that tie share weight, as the full solve does
                entering = np.flatnonzero(np.abs(gap) <= tol)
                ties_added = True
            else:
                entering = violating
            if not len(entering):
                weights = np.zeros(k)
                weights[idx] = sub_w
                self._remember(b, idx[sub_w > 0], float(np.sqrt(residual @ residual)))
                return weights, rounds, residual
            # the set keeps its support and takes the entering assets, and the next solve starts from all of
            # them; once an asset dropped comes back, the set only grows from there (so the loop ends even
            # where a violation is too small for the sub-solve to act on)
            pruning = pruning and not dropped[entering].any()
            if pruning:
                dropped[idx[sub_w <= 0]] = True
                ws.keep(sub_w > 0)
            ws.add(entering)

    def _remembered(self, b: np.ndarray, k: int) -> np.ndarray | None:
        """The support of the remembered answer whose target is nearest b, if b lies within that answer's
        residual of its target (an agent whose statistics moved a little); else None."""
        best, nearest = None, np.inf
        for target, support, residual in self._recent:
            distance = float(np.linalg.norm(target - b))
            if distance <= residual and distance < nearest and len(support) and support[-1] < k:
                best, nearest = support, distance
        return best

    def _remember(self, b: np.ndarray, support: np.ndarray, residual: float) -> None:
        self._recent = (*self._recent[-(RECENT - 1) :], (b.copy(), np.sort(support), residual))

    def _evaluate(
        self, target: np.ndarray, lam: float, weights: np.ndarray, rounds: int, residual: np.ndarray | None = None
    ) -> BridgeSolution:
        """J, residual and induced statistics, the residual formed directly (A w - b), or given: a working
        set's, formed from its centred float64 rows (as accurate, and no gathering of the support's rows)."""
        whole = self._whole
        if residual is not None:
            mixed = residual + target
        elif whole is not None and len(whole[3]) == self.size:  # a whole-library solve's float64 rows
            mixed = weights @ whole[3]
        elif self.size <= FULL_SOLVE_MAX_K:
            mixed = weights @ self._exact_rows()
        else:  # the support only: O(support x C)
            support = np.flatnonzero(weights)
            mixed = weights[support] @ self._exact_rows(support)
        diff = mixed - target if residual is None else residual
        sq_residual = float(diff @ diff)
        objective = sq_residual + float(lam) * float(np.dot(self.uncertainty, weights * weights))
        return BridgeSolution(weights, mixed, float(np.sqrt(sq_residual)), objective, rounds)


def _loops() -> ModuleType:
    """The working set's compiled bookkeeping (core.screen_kernels), imported with the first solve."""
    from . import screen_kernels

    return screen_kernels


class _WorkingSet:
    """The assets of a working set, their centred float64 rows, Gram matrix and projections on the
    target, in buffers that grow by doubling: a round adds its entering rows in place."""

    def __init__(self, hull: Hull, idx: np.ndarray, b: np.ndarray) -> None:
        self.hull, self.b, self.n = hull, b, 0
        capacity = min(hull.size, 4 * len(idx))
        self.idx = np.empty(capacity, dtype=np.int64)
        self.rows = np.empty((capacity, hull.width))
        self.gram = np.empty((capacity, capacity))
        self.projections = np.empty(capacity)
        self.chosen = np.zeros(hull.size, dtype=bool)
        self.add(idx)

    def add(self, entering: np.ndarray) -> None:
        n, m = self.n, len(entering)
        if n + m > len(self.idx):
            self._grow(max(n + m, 2 * len(self.idx)))
        new = self.rows[n : n + m]
        _loops().gather_centred(self.hull._rows, entering, self.hull.shift, self.b, new, self.projections[n : n + m])
        if self.hull._gram is not None:
            self.gram[: n + m, n : n + m] = self.hull._gram[np.ix_(np.r_[self.idx[:n], entering], entering)]
        else:
            self.gram[: n + m, n : n + m] = self.rows[: n + m] @ new.T
        self.gram[n : n + m, :n] = self.gram[:n, n : n + m].T
        self.idx[n : n + m] = entering
        self.chosen[entering] = True
        self.n = n + m

    def keep(self, kept: np.ndarray) -> None:
        """Keep only the members where kept (n,) is True, in their order; the others may enter again."""
        n = self.n
        self.chosen[self.idx[:n][~kept]] = False
        self.n = _loops().compact(self.rows, self.gram, self.projections, self.idx, kept)

    def _grow(self, capacity: int) -> None:
        n = self.n
        idx, rows, gram, projections = (
            np.empty(capacity, dtype=np.int64),
            np.empty((capacity, self.hull.width)),
            np.empty((capacity, capacity)),
            np.empty(capacity),
        )
        idx[:n], rows[:n], gram[:n, :n], projections[:n] = (
            self.idx[:n],
            self.rows[:n],
            self.gram[:n, :n],
            self.projections[:n],
        )
        self.idx, self.rows, self.gram, self.projections = idx, rows, gram, projections

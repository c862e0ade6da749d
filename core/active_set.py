"""The exact bridge's active-set loop, compiled (numba).

The loop makes many small dense solves (one per face it visits, a few to a few dozen per
bridge); at numpy's per-call overhead they were most of a small library's bridge and a
quarter of the server's CPU per bridge request (BENCHMARKS.md). Here the face's Hessian is
kept as a Cholesky factor that changes by one asset at a time (a bordering to add one, Givens
rotations to drop one), so a face solve costs O(m^2) in compiled code.

A face on which H is (nearly) singular (duplicate assets, u = 0 with lam = 0) or whose
weights blow up turns the factor off for the rest of that solve: each face is then solved
whole by core.faces.equality_minimiser (LU, or the least-norm solution), called back in
object mode. The kernels are plain loops over scalars, which numba compiles quickly.

Compiled the first time on a machine and cached on disk (numba's cache: next to this file
when it is writable, else the user's cache directory); a new process loads them in about a
second (core.bridge.warm_up, which the server runs at start-up). The kernels release the GIL
(nogil; the object-mode fallback takes it back), so a solve in a worker thread leaves the
event loop and the other threads free while it runs.
"""

from __future__ import annotations

import warnings

import numpy as np
from numba import njit, objmode
from numba.core.errors import NumbaWarning

from .faces import MAX_WEIGHT, equality_minimiser

# said once, at compile time, of the fallback's object-mode block: that block takes the GIL back
# while it runs (as it must, to call numpy), the rest of the loop runs without it
warnings.filterwarnings("ignore", message="Code running in object mode won't allow parallel", category=NumbaWarning)


@njit(cache=True, nogil=True)
def normalised(
    gram: np.ndarray, g: np.ndarray, u: np.ndarray, lam: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray, float, float]:
    """H = gram + lam diag(u) and g, both divided by H's mean diagonal so that the tolerances mean
    the same at any data scale, with diag(lam u) in the same units; and the tolerances: the
    multipliers' (1e-12 of the larger of 1, max |g| and max |diag H|) and the Cholesky pivot
    floor: a pivot at or below 1e-10 of the larger of 1 and max |diag H| is taken as singular
    (nearly singular is singular). One pass in compiled code: as a dozen numpy calls it was a
    third of a small library's solve."""
    k = g.shape[0]
    h = np.empty((k, k))
    trace = 0.0
    for i in range(k):
        for j in range(k):
            h[i, j] = gram[i, j]
        h[i, i] += lam * u[i]
        trace += h[i, i]
    scale = trace / k
    if not np.isfinite(scale) or scale <= 0.0:
        scale = 1.0
    rhs = np.empty(k)
    regulariser = np.empty(k)
    diagonal, largest = 1.0, 1.0
    for i in range(k):
        for j in range(k):
            h[i, j] /= scale
        rhs[i] = g[i] / scale
        regulariser[i] = lam * u[i] / scale
        diagonal = max(diagonal, abs(h[i, i]))
        largest = max(largest, abs(rhs[i]))
    return h, rhs, regulariser, 1e-12 * max(largest, diagonal), 1e-10 * diagonal


@njit(cache=True, nogil=True)
def _factor_add(factor: np.ndarray, members: np.ndarray, m: int, h: np.ndarray, j: int, floor: float) -> bool:
    """Border the factor L of H on members[:m] with asset j (O(m^2)); False when H would be
    (nearly) singular there, which leaves the factor as it was."""
    for r in range(m):
        total = h[members[r], j]
        for c in range(r):
            total -= factor[r, c] * factor[m, c]
        factor[m, r] = total / factor[r, r]
    pivot = h[j, j]
    for c in range(m):
        pivot -= factor[m, c] * factor[m, c]
    if not pivot > floor:
        return False
    factor[m, m] = np.sqrt(pivot)
    members[m] = j
    return True


@njit(cache=True, nogil=True)
def _factor_remove(factor: np.ndarray, members: np.ndarray, m: int, position: int) -> None:
    """Drop members[position] from the factor of size m (O(m^2)): shift the rows below it up,
    then rotate each column pair back to lower-triangular form (Givens)."""
    for r in range(position, m - 1):
        members[r] = members[r + 1]
        for c in range(m):
            factor[r, c] = factor[r + 1, c]
    for r in range(position, m - 1):
        a, b = factor[r, r], factor[r, r + 1]
        radius = np.hypot(a, b)
        cos, sin = a / radius, b / radius
        for i in range(r, m - 1):
            x, y = factor[i, r], factor[i, r + 1]
            factor[i, r] = cos * x + sin * y
            factor[i, r + 1] = cos * y - sin * x
    for r in range(m):
        factor[r, m - 1] = 0.0
        factor[m - 1, r] = 0.0


@njit(cache=True, nogil=True)
def _factor_solve(factor: np.ndarray, m: int, rhs: np.ndarray) -> np.ndarray:
    """(L L^T)^-1 rhs on the first m members."""
    y = np.empty(m)
    for r in range(m):
        total = rhs[r]
        for c in range(r):
            total -= factor[r, c] * y[c]
        y[r] = total / factor[r, r]
    for r in range(m - 1, -1, -1):
        total = y[r]
        for c in range(r + 1, m):
            total -= factor[c, r] * y[c]
        y[r] = total / factor[r, r]
    return y


@njit(cache=True, nogil=True)
def _face_by_factor(
    h: np.ndarray, g: np.ndarray, free: np.ndarray, factor: np.ndarray, members: np.ndarray, size: int, floor: float
) -> tuple[np.ndarray, int, bool]:
    """The equality minimiser on the face `free` from the factor, brought in line with the face
    by removals and borderings; (weights (K,), the factor's new size, ok)."""
    k = len(g)
    out = np.zeros(k)
    m = size
    leaving = 0
    for r in range(m):
        leaving += not free[members[r]]
    staying = m - leaving
    if leaving * m * m > staying * staying * staying // 6:  # cheaper to factor the rest afresh
        m = 0
    position = 0
    while position < m:  # members that left the face
        if free[members[position]]:
            position += 1
        else:
            _factor_remove(factor, members, m, position)
            m -= 1
    inside = np.zeros(k, dtype=np.bool_)
    for r in range(m):
        inside[members[r]] = True
    for j in range(k):  # members that joined it
        if free[j] and not inside[j]:
            if not _factor_add(factor, members, m, h, j, floor):
                return out, m, False
            m += 1
    rhs = np.empty(m)
    ones = np.ones(m)
    for r in range(m):
        rhs[r] = g[members[r]]
    a = _factor_solve(factor, m, rhs)
    c = _factor_solve(factor, m, ones)
    sum_a, sum_c = 0.0, 0.0
    for r in range(m):
        sum_a += a[r]
        sum_c += c[r]
    shift = (1.0 - sum_a) / sum_c
    for r in range(m):
        value = a[r] + shift * c[r]
        if not np.isfinite(value) or abs(value) > MAX_WEIGHT:
            return out, m, False
        out[members[r]] = value
    return out, m, True


@njit(cache=True, nogil=True)
def _face(
    h: np.ndarray,
    g: np.ndarray,
    free: np.ndarray,
    factor: np.ndarray,
    members: np.ndarray,
    state: np.ndarray,
    floor: float,
) -> np.ndarray:
    """The equality minimiser on the face `free`, as a (K,) vector (zero off the face).

    state[0] is the factor's size, state[1] is 1 while the factor is in use; a face it cannot
    solve turns it off for the rest of the solve, and faces are then solved whole.
    """
    if state[1] == 1:
        out, state[0], ok = _face_by_factor(h, g, free, factor, members, state[0], floor)
        if ok:
            return out
        state[1] = 0
    count = 0
    for j in range(len(g)):
        count += free[j]
    idx = np.empty(count, dtype=np.int64)
    count = 0
    for j in range(len(g)):
        if free[j]:
            idx[count] = j
            count += 1
    with objmode(values="float64[:]"):
        values = equality_minimiser(h, g, idx)
    out = np.zeros(len(g))
    for r in range(count):
        out[idx[r]] = values[r]
    return out


@njit(cache=True, nogil=True)
def _multipliers(h: np.ndarray, g: np.ndarray, w: np.ndarray, free: np.ndarray) -> np.ndarray:
    """KKT multipliers of w >= 0; +inf on the free set. Negative means: enter."""
    k = len(g)
    out = np.empty(k)
    level, count = 0.0, 0
    for i in range(k):
        total = -g[i]
        for j in range(k):
            if w[j] != 0.0:
                total += h[i, j] * w[j]
        out[i] = total
        if free[i]:
            level += total
            count += 1
    level /= count
    for i in range(k):
        out[i] = np.inf if free[i] else out[i] - level
    return out


@njit(cache=True, nogil=True)
def _on_simplex(values: np.ndarray, free: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(weights: the face's values clipped at zero and renormalised, their support)."""
    k = len(values)
    w = np.zeros(k)
    total = 0.0
    for j in range(k):
        if free[j] and values[j] > 0.0:
            w[j] = values[j]
            total += values[j]
    support = np.zeros(k, dtype=np.bool_)
    for j in range(k):
        w[j] /= total
        support[j] = w[j] > 0.0
    return w, support


@njit(cache=True, nogil=True)
def active_set(
    h: np.ndarray,
    g: np.ndarray,
    tol: float,
    floor: float,
    start: np.ndarray,
    factor: np.ndarray,
    members: np.ndarray,
    size: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
    """Exact simplex minimiser of w^T H w - 2 g^T w (H and g normalised by the caller).

    floor: a Cholesky pivot at or below it is taken as singular (normalised above).
    start: (K,) bool, the first face (every asset for a cold solve); factor (K, K), members
    (K,) and size: a Cholesky factor of H on members[:size] to begin with (size 0: none; the
    caller factors a large first face with LAPACK, faster than bordering). Returns (weights,
    support mask, final multipliers, face solves used). Phase 1 drops every negative weight
    at once and re-solves on the rest (from every asset, its first round is the paper's
    solve); it usually lands on the optimal support in two or three solves. Whatever it ends
    on is a feasible face minimiser, from which phase 2, a textbook primal active-set loop,
    finishes with a guarantee: add the most violated multiplier, or step to the first
    blocking weight, until the KKT conditions hold.
    """
    k = len(g)
    free = start.copy()
    state = np.zeros(2, dtype=np.int64)
    state[0] = size
    state[1] = 1
    rounds = 0
    while True:
        target = _face(h, g, free, factor, members, state, floor)
        rounds += 1
        dropped = False
        for j in range(k):
            if free[j] and target[j] < -tol:
                free[j] = False
                dropped = True
        if not dropped:
            break
    w, free = _on_simplex(target, free)
    multipliers = _multipliers(h, g, w, free)
    for _ in range(4 * k + 8):
        worst = 0
        for j in range(k):
            if multipliers[j] < multipliers[worst]:
                worst = j
        if multipliers[worst] >= -tol:
            return w, free, multipliers, rounds
        free[worst] = True
        while True:  # re-solve on the enlarged face; step back to feasibility if needed
            target = _face(h, g, free, factor, members, state, floor)
            rounds += 1
            feasible = True
            for j in range(k):
                if free[j] and target[j] < -tol:
                    feasible = False
            if feasible:
                w, free = _on_simplex(target, free)
                break
            ratio, first = np.inf, 0
            for j in range(k):  # the first weight to reach zero on the way to the face's minimiser
                if free[j] and w[j] - target[j] > 0 and w[j] / (w[j] - target[j]) < ratio:
                    ratio, first = w[j] / (w[j] - target[j]), j
            moved = w + min(1.0, ratio) * (target - w)
            moved[first] = 0.0
            w, free = _on_simplex(moved, free)
        multipliers = _multipliers(h, g, w, free)
    return w, free, multipliers, rounds  # iteration cap: still a feasible point; not reached in tests

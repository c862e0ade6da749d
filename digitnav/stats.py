"""Both benchmarks' numbers: episode summaries, and 95% bootstrap intervals over environment
visits, paired by episode; the gate choice and the gate probes' verdicts.

Episodes of one visit share a house and a domain, so they are not independent;
resampling whole visits keeps that correlation inside the interval.
"""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np

Row = dict[str, Any]  # one episode's metrics (keyed visit, episode, success, ...), or one benchmark task's result
Main = dict[tuple[str, str], list[Row]]  # (method, split): a benchmark's episode rows


def _by_visit(values: dict[tuple[Any, Any], float]) -> tuple[np.ndarray, np.ndarray]:
    sums: defaultdict[Any, float] = defaultdict(float)
    counts: defaultdict[Any, int] = defaultdict(int)
    for (visit, _episode), v in values.items():
        sums[visit] += v
        counts[visit] += 1
    keys = sorted(sums)
    return np.array([sums[k] for k in keys]), np.array([counts[k] for k in keys], dtype=float)


def bootstrap_mean(
    values: dict[tuple[Any, Any], float], resamples: int = 2000, seed: int = 0, level: float = 0.95
) -> tuple[float, float, float]:
    """Mean of per-episode values keyed (visit, episode), and a percentile interval over visits."""
    if not values:
        return float("nan"), float("nan"), float("nan")
    sums, counts = _by_visit(values)
    mean = float(sums.sum() / counts.sum())
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(sums), size=(resamples, len(sums)))
    draws = sums[idx].sum(1) / counts[idx].sum(1)
    tail = (1 - level) / 2
    return mean, float(np.quantile(draws, tail)), float(np.quantile(draws, 1 - tail))


def paired_difference(
    rows_a: list[Row],
    rows_b: list[Row],
    metric: str = "success",
    scale: float = 100.0,
    **kw: Any,
) -> tuple[float, float, float, int]:
    """Mean of a - b over the episodes both walked, its bootstrap interval, and the episode count."""
    a = {(r["visit"], r["episode"]): float(r[metric]) for r in rows_a}
    b = {(r["visit"], r["episode"]): float(r[metric]) for r in rows_b}
    common = {k: scale * (a[k] - b[k]) for k in a.keys() & b.keys()}
    mean, lo, hi = bootstrap_mean(common, **kw)
    return mean, lo, hi, len(common)


def gain_ratio(
    rows_method: list[Row],
    rows_oracle: list[Row],
    rows_source: list[Row],
    resamples: int = 2000,
    seed: int = 0,
) -> tuple[float, float, float]:
    """(method - source) / (oracle - source) in SR over shared episodes, interval by resampling visits."""

    def key(r: Row) -> tuple[Any, Any]:
        return r["visit"], r["episode"]

    m, o, s = ({key(r): float(r["success"]) for r in rows} for rows in (rows_method, rows_oracle, rows_source))
    common = sorted(m.keys() & o.keys() & s.keys())
    if not common:
        return float("nan"), float("nan"), float("nan")
    visits = sorted({k[0] for k in common})
    index = {v: i for i, v in enumerate(visits)}
    num, den = np.zeros(len(visits)), np.zeros(len(visits))
    for k in common:
        num[index[k[0]]] += m[k] - s[k]
        den[index[k[0]]] += o[k] - s[k]
    rng = np.random.default_rng(seed)
    idx = rng.integers(0, len(visits), size=(resamples, len(visits)))
    with np.errstate(divide="ignore", invalid="ignore"):
        draws = num[idx].sum(1) / den[idx].sum(1)
    draws = draws[np.isfinite(draws)]
    ratio = float(num.sum() / den.sum()) if den.sum() != 0 else float("nan")
    if not len(draws):
        return ratio, float("nan"), float("nan")
    return ratio, float(np.quantile(draws, 0.025)), float(np.quantile(draws, 0.975))


def success_interval(rows: list[Row]) -> tuple[float, float, float]:
    """SR in % with its 95% interval over visits: the cell both reports print most."""
    return bootstrap_mean({(r["visit"], r["episode"]): 100.0 * r["success"] for r in rows})


def interval_text(ci: Sequence[float], signed: bool = False, digits: int = 1) -> str:
    """ "m [lo, hi]" of (mean, low, high, ...)."""
    m, lo, hi = ci[:3]
    f = f"{{:+.{digits}f}}" if signed else f"{{:.{digits}f}}"
    return f"{f.format(m)} [{f.format(lo)}, {f.format(hi)}]"


def difference_text(a: list[Row], b: list[Row]) -> str:
    """The paired SR difference a - b with its interval, "-" when either side has no episodes."""
    return interval_text(paired_difference(a, b), signed=True) if a and b else "-"


Metric = tuple[str, str, str]  # (name in the summary, the row's field, "%" | "mean" | "sum" | "% of steps")
ROW_METRICS: tuple[Metric, ...] = (  # DigitNav-C's episode rows (digitnav/bench.py)
    ("SR", "success", "%"),
    ("SPL", "spl", "%"),
    ("NE", "ne", "mean"),
    ("OSR", "oracle", "%"),
    ("TL", "tl", "mean"),
    ("ms", "ms", "mean"),
    ("coverage", "covered", "% of steps"),
    ("optimised", "optimised", "sum"),
)


def summarise(rows: Sequence[Mapping[str, Any]], metrics: Sequence[Metric]) -> dict[str, float]:
    """The metrics of episode rows (each has `steps` for the per-step ones), and how many episodes:
    the one summary both benchmarks' tables are made of."""
    n = max(len(rows), 1)
    steps = max(sum(r["steps"] for r in rows), 1)
    out: dict[str, float] = {}
    for name, field, how in metrics:
        total = sum(r[field] for r in rows)
        per = {"%": 100 * total / n, "mean": total / n, "% of steps": 100 * total / steps}
        out[name] = total if how == "sum" else per[how]
    out["episodes"] = len(rows)
    return out


def summarise_rows(rows: list[Row]) -> dict[str, float]:
    """The navigation metrics (SR, SPL, NE, OSR, TL in %, or per episode) and the adaptation counts of episode rows."""
    return summarise(rows, ROW_METRICS)


def best_gate(results: list[Row], gates: Sequence[float | None], chosen: Callable[[Row], bool]) -> float | None:
    """The gate whose shared-library rows (of the `shared` results `chosen` picks: validation splits
    only) have the best mean success; the first such gate on a tie, a gate with no rows never."""
    scores: dict[float | None, float] = {}
    for g in gates:
        rows = [r for x in results if x["kind"] == "shared" and x["gate"] == g and chosen(x) for r in x["rows"]]
        scores[g] = float(np.mean([r["success"] for r in rows])) if rows else -1.0
    return max(gates, key=lambda g: scores[g])


def grade_candidate(r: Row, clean: float, best: float) -> Row:
    """A gate probe's verdict on a candidate family (benchmarks/*_gate_probe.py): (a) the frozen
    policy's SR is 40-65%, (b) the best oracle recovers at least half of the gap to clean."""
    gap = clean - r["source"]
    r["share"] = (best - r["source"]) / gap if gap > 0 else float("nan")
    r["gate_a"], r["gate_b"] = 40 <= r["source"] <= 65, r["share"] >= 0.5
    return r


def verdict(passed: bool) -> str:
    return "yes" if passed else "NO"

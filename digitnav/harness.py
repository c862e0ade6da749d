"""What both benchmarks' protocols share, whatever the world: the rows their reports read, the
library of labelled assets, the oracle's assets, and the fleet's live server.

A benchmark (digitnav/bench.py, babyai/bench.py) supplies its world (how a split's stream is
walked), its policy and its shifts; everything here is the same for both. The task runner is
digitnav/pools.py `TaskRunner`, the summaries, intervals and the gate choice digitnav/stats.py.
"""

from __future__ import annotations

import json
import tempfile
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from .pools import worker_pool
from .stats import Row, grade_candidate, verdict

if TYPE_CHECKING:
    from assetbridge.client import AssetBridgeClient, LocalLibrary
    from assetbridge.client.fitted import FittedAsset
    from assetbridge.core import LibrarySpec


# ---- the rows a report reads (one task's result each) ------------------------------------------


def main_row(method: str, split: str, rows: list[Row], **extra: Any) -> Row:
    """A method walked on a split's stream: its episode rows."""
    return {"kind": "main", "method": method, "split": split, "rows": rows, **extra}


def fit_row(split: str, domain: str, asset: str, fitted: FittedAsset, seconds: float, **extra: Any) -> Row:
    """One domain's labelled asset (client.fitted.fit_labelled_asset) and its held-out check."""
    return {
        "kind": "fit",
        "split": split,
        "domain": domain,
        **extra,
        "asset": asset,
        **fitted.record(),
        "seconds": seconds,
    }


def shared_row(protocol: str, split: str, gate: float | None, rows: list[Row], **extra: Any) -> Row:
    """A sharing protocol: a fresh agent walks the split's stream bridging from a library."""
    return {"kind": "shared", "protocol": protocol, "split": split, "gate": gate, "rows": rows, **extra}


def row_identity(row: Row) -> tuple[Any, ...]:
    """Which task a result row came from, read off the row (a benchmark's --resume-from matches an earlier
    run's rows to its tasks by this)."""
    kind = row["kind"]
    if kind == "fit":
        return kind, row["split"], row["domain"], row["asset"]
    if kind == "main":
        return kind, row["method"], row["split"]
    if kind == "shared":
        return kind, row["protocol"], row["split"], row["gate"]
    if kind in ("fleet", "cost"):
        return kind, row["split"]
    return (kind,)


def same_settings(earlier: list[dict[str, Any]] | None, now: list[dict[str, Any]]) -> bool:
    """Whether agent settings recorded by an earlier run are those of now: equal, where a setting the earlier
    run did not have yet counts as its default (what that run did implicitly)."""
    from assetbridge.client import AgentConfig

    defaults = json.loads(json.dumps(asdict(AgentConfig())))
    if earlier is None or len(earlier) != len(now):
        return False
    return all(
        not set(old) - set(new) and all(old.get(k, defaults[k]) == v for k, v in new.items())
        for old, new in zip(earlier, now, strict=True)
    )


# ---- labelled assets ---------------------------------------------------------------------------


def oracle_assets(fits: list[Row], split: str, asset: str) -> dict[str, np.ndarray]:
    """Each domain's own labelled asset of this kind: what the oracle applies, by domain."""
    return {f["domain"]: np.array(f["prompt"]) for f in fits if f["split"] == split and f["asset"] == asset}


def add_labelled(
    library: LocalLibrary,
    fits: Iterable[Row],
    split: str,
    family: Callable[[str], str],
    leave_out: str | None = None,
    keep: Callable[[Row], bool] = lambda f: bool(f["shareable"]),
) -> LocalLibrary:
    """Submit the split's labelled token maps that `keep` passes (by default those their held-out
    check called shareable) to library, leaving out one family's (family: a domain name's family)."""
    for f in fits:
        if f["asset"] != "token_map" or f["split"] != split or not keep(f):
            continue
        if leave_out is not None and family(f["domain"]) == leave_out:
            continue
        library.submit(
            np.array(f["prompt"], np.float32), np.array(f["stats"], np.float32), f["uncertainty"], "labelled"
        )
    return library


# ---- the fleet ------------------------------------------------------------------------------------


@contextmanager
def fleet_server(
    spec: LibrarySpec,
    source_stats: np.ndarray,
    neutral_prompt: np.ndarray,
    neutral_stats: np.ndarray,
    neutral_uncertainty: float = 0.0,
    source_actions: np.ndarray | None = None,
) -> Iterator[AssetBridgeClient]:
    """A live server on loopback (SQLite in a temporary folder) holding the library "fleet": the
    spec, its source statistics (and the source's action prior, where given) and the neutral asset, as a
    deployment would start one, so that a member needs no source data of its own. Yields an admin client."""
    from assetbridge.client import AssetBridgeClient
    from assetbridge.core import split_stats
    from assetbridge.server.embedded import thread_server
    from assetbridge.server.settings import Settings

    with (
        tempfile.TemporaryDirectory() as tmp,
        thread_server(Settings(database_url=f"sqlite:///{tmp}/fleet.db", admin_key="bench")) as url,
        AssetBridgeClient(url, api_key="bench") as client,
    ):
        client.create_library("fleet", spec.feature_space, spec.dim, spec.prompt_len, k_max=spec.k_max, lam=spec.lam)
        client.put_source_stats("fleet", source_stats, source_actions)
        client.submit_asset(
            "fleet", neutral_prompt, *split_stats(neutral_stats), neutral_uncertainty, agent_id="neutral"
        )
        yield client


# ---- gate probes (benchmarks/*_gate_probe.py) ------------------------------------------------------


def candidates(specs: Iterable[str]) -> list[tuple[str, str, int]]:
    """(split, family, severity) of each "split:family:severity" a gate probe is asked about."""
    out = []
    for spec in specs:
        split, family, severity = spec.split(":")
        out.append((split, family, int(severity)))
    return out


def run_gate_probe(
    probe: Callable[[Any], Row],
    tasks: list[Any],
    workers: int,
    out: Path,
    clean: float,
    best: Callable[[Row], float],
    line: Callable[[Row], str],
) -> None:
    """Probe each candidate family in a pool, grade it (stats.grade_candidate: the best oracle's
    share of the gap to clean), append its row to out as it finishes and print one line."""
    with worker_pool(workers) as pool, out.open("a") as f:
        for r in pool.imap_unordered(probe, tasks):
            r["clean"] = clean
            grade_candidate(r, clean, best(r))
            f.write(json.dumps(r) + "\n")
            f.flush()
            print(
                f"{line(r)} share {r['share']:+.2f} (a) {verdict(r['gate_a'])} (b) {verdict(r['gate_b'])} "
                f"[{r['episodes']} eps, {r['seconds']:.0f} s]",
                flush=True,
            )

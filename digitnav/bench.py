"""Run DigitNav-C: every method on every split over several seeds, the asset-transfer
protocols, and the component ablation; write reports/digitnav.md and its plots.

    python -m assetbridge.digitnav.bench [--seeds 3] [--workers 2] [--quick]

A run is one method on one split's stream with one seed: a fresh agent (and an
empty library) walks the stream's episodes in order, environments recurring.
"""

from __future__ import annotations

import argparse
import base64
import json
import math
import os
import statistics
import sys
import tempfile
import time
from collections import defaultdict
from concurrent.futures import ProcessPoolExecutor
from dataclasses import asdict, dataclass, replace
from functools import lru_cache
from pathlib import Path

import numpy as np

from assetbridge.client.adapt import source_stats

from .images import split_pools
from .methods import ABLATION, MAIN_METHODS, SPEC, method
from .navigate import run_episode, summarise
from .policy import observe
from .train import load_policy
from .world import StreamConfig, make_stream, training_episodes

SPLITS = ("val_seen", "val_unseen", "test_unseen")


@dataclass(frozen=True)
class BenchConfig:
    seeds: int = 3
    stream: StreamConfig = StreamConfig(environments=6, rounds=2, episodes_per_visit=3)
    tau: float | None = None  # None: the method's (SPEC's 0.7)


@lru_cache(maxsize=1)
def source_statistics() -> np.ndarray:
    """Gamma_S per layer from 128 clean training trajectories (all their steps)."""
    policy = load_policy()
    episodes = training_episodes(split_pools(0), 128, seed=99)
    return source_stats(policy, [[observe(e, n, t) for t, n in enumerate(e.path)] for e in episodes])


def _stream(split: str, seed: int, config: BenchConfig):
    return make_stream(split, split_pools(0), seed, config.stream)


def run(
    method_name: str, split: str, seed: int, config: BenchConfig, library=None, adapt: bool | None = None, keep=False
) -> dict:
    """One method on one split's stream; returns its summary, per-episode rows and, with keep, step traces."""
    import torch

    torch.set_num_threads(1)
    torch.manual_seed(seed)
    m = method(method_name)
    if adapt is not None and m.config is not None:
        m = replace(m, config=replace(m.config, adapt=adapt))
    agent = m.make(source_statistics(), library=library, seed=seed, tau=config.tau)
    results = []
    sizes = []
    reference = load_policy() if m.config is not None else None
    start = time.perf_counter()
    for episode in _stream(split, seed, config):
        results.append(run_episode(agent, episode, keep_traces=keep, reference=reference))
        lib = getattr(getattr(agent, "library", None), "library", None)
        sizes.append(lib.size if lib is not None else 0)
    out = {
        "method": method_name,
        "split": split,
        "seed": seed,
        "summary": summarise(results),
        "seconds": time.perf_counter() - start,
        "episodes": [
            {"domain": r.domain, "success": r.success, "covered": r.covered, "steps": r.steps} for r in results
        ],
        "library_sizes": sizes,
        "audit": [a for r in results for a in r.audit],
    }
    if keep:
        out["steps"] = [
            {"d0": t.d0, "dp": t.dp, "covered": t.covered, "optimised": t.optimised}
            for r in results
            for t in r.traces
            if t.d0 is not None
        ]
    lib = getattr(getattr(agent, "library", None), "library", None)
    if lib is not None:
        out["library_file"] = _library_bytes(agent.library)
        out["alpha"] = agent.alpha.tolist()
        out["prompt_norm"] = float(np.mean([np.linalg.norm(a.prompt) for a in lib.assets])) if lib.assets else 0.0
    return out


def _library_bytes(library) -> bytes:
    from assetbridge.schemas.library_file import LibraryFile

    return LibraryFile.from_library(library.library).encode()


# ---- the protocols -----------------------------------------------------------------


def _task(args):
    name, split, seed, config, keep = args
    return run(name, split, seed, config, keep=keep)


class RunCache:
    """Finished runs on disk (one JSON line each), so an interrupted benchmark resumes where it stopped."""

    def __init__(self, path: Path | None, config: BenchConfig) -> None:
        self.path = path
        self.tag = json.dumps(asdict(config), sort_keys=True)
        self.rows: dict[tuple, dict] = {}
        if path is not None and path.exists():
            for line in path.read_text().splitlines():
                row = json.loads(line)
                if row.pop("config_tag", None) == self.tag:
                    if "library_file" in row:
                        row["library_file"] = base64.b64decode(row["library_file"])
                    self.rows[(row["method"], row["split"], row["seed"])] = row

    def get(self, key: tuple) -> dict | None:
        return self.rows.get(key)

    def put(self, row: dict) -> None:
        self.rows[(row["method"], row["split"], row["seed"])] = row
        if self.path is not None:
            stored = {**row, "config_tag": self.tag}
            if "library_file" in stored:
                stored["library_file"] = base64.b64encode(stored["library_file"]).decode()
            with self.path.open("a") as f:
                f.write(json.dumps(stored) + "\n")


def run_grid(
    names, splits, config: BenchConfig, workers: int, keep_for=("idea",), progress=None, cache: RunCache | None = None
) -> list[dict]:
    cache = cache or RunCache(None, config)
    every = [(n, s, seed, config, n in keep_for) for seed in range(config.seeds) for s in splits for n in names]
    done = [cache.get(t[:3]) for t in every if cache.get(t[:3]) is not None]
    for row in done:
        progress and progress(row)
    tasks = [t for t in every if cache.get(t[:3]) is None]
    # slow methods first so the pool drains evenly
    tasks.sort(key=lambda t: t[0] in ("source", "tent"))
    out = list(done)
    if workers <= 1:
        results = map(_task, tasks)
    else:
        pool = ProcessPoolExecutor(max_workers=workers)
        results = pool.map(_task, tasks)
    for result in results:
        cache.put(result)
        out.append(result)
        progress and progress(result)
    if workers > 1:
        pool.shutdown()
    return out


def transfer(config: BenchConfig, grid: list[dict], progress=None) -> list[dict]:
    """Paper Table 4 shape: a library built on one split, shared to a fresh agent on test unseen,
    with and without online adaptation; and two libraries merged on a live server (multi-source)."""
    from assetbridge.client import LocalLibrary
    from assetbridge.schemas.library_file import LibraryFile

    def built(split, seed):
        row = next(r for r in grid if r["method"] == "idea" and r["split"] == split and r["seed"] == seed)
        return row["library_file"]

    rows = []
    for seed in range(config.seeds):
        for source_split in ("val_seen", "val_unseen"):
            for adapt in (False, True):
                library = LocalLibrary(LibraryFile.decode(built(source_split, seed)).to_library())
                result = run("idea", "test_unseen", seed, config, library=library, adapt=adapt)
                result["protocol"] = (
                    f"{source_split} -> test_unseen, {'with' if adapt else 'without'} online adaptation"
                )
                rows.append(result)
                progress and progress(result)
        merged = merge_on_server([built("val_seen", seed), built("val_unseen", seed)])
        for adapt in (False, True):
            library = LocalLibrary(LibraryFile.decode(merged).to_library())
            result = run("idea", "test_unseen", seed, config, library=library, adapt=adapt)
            result["protocol"] = (
                f"val_seen + val_unseen merged on the server -> test_unseen, {'with' if adapt else 'without'} online adaptation"
            )
            rows.append(result)
            progress and progress(result)
    return rows


def merge_on_server(files: list[bytes]) -> bytes:
    """Import each library into a live server, merge them there (POST /merge), export the result."""
    from assetbridge.client import AssetBridgeClient
    from assetbridge.server.embedded import thread_server
    from assetbridge.server.settings import Settings

    with (
        tempfile.TemporaryDirectory() as tmp,
        thread_server(Settings(database_url=f"sqlite:///{tmp}/merge.db", admin_key="bench")) as url,
    ):
        with AssetBridgeClient(url, api_key="bench") as client:
            names = []
            for i, data in enumerate(files):
                name = f"source-{i}"
                client.create_library(name, SPEC.feature_space, SPEC.dim, SPEC.prompt_len, k_max=SPEC.k_max)
                client.import_library(name, data)
                names.append(name)
            client.create_library("merged", SPEC.feature_space, SPEC.dim, SPEC.prompt_len, k_max=SPEC.k_max)
            client.merge_libraries("merged", names)
            return client.export_library("merged")


# ---- aggregation ---------------------------------------------------------------------


def mean_ci(values: list[float]) -> tuple[float, float]:
    """Mean and the half-width of a 95% t-interval over seeds."""
    n = len(values)
    mean = statistics.fmean(values)
    if n < 2:
        return mean, 0.0
    t = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776, 6: 2.571, 7: 2.447, 8: 2.365, 9: 2.306, 10: 2.262}.get(n, 1.96)
    return mean, t * statistics.stdev(values) / math.sqrt(n)


def aggregate(rows: list[dict], key=("method", "split")) -> dict:
    groups = defaultdict(list)
    for r in rows:
        groups[tuple(r.get(k) for k in key)].append(r)
    out = {}
    for k, rs in groups.items():
        metrics = {}
        for name in ("TL", "NE", "SR", "OSR", "SPL", "ms", "coverage"):
            metrics[name] = mean_ci([r["summary"][name] for r in rs])
        metrics["seconds"] = statistics.fmean(r["seconds"] for r in rs)
        metrics["library"] = statistics.fmean(r["library_sizes"][-1] for r in rs) if rs[0]["library_sizes"] else 0
        out[k] = metrics
    return out


def fmt(value: tuple[float, float], digits: int = 1) -> str:
    mean, half = value
    return f"{mean:.{digits}f} ± {half:.{digits}f}"


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    parser.add_argument("--quick", action="store_true", help="1 seed, a short stream: a smoke run in seconds")
    parser.add_argument("--out", type=Path, default=Path("reports"))
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--fresh", action="store_true", help="ignore finished runs kept in OUT/.runs.jsonl")
    parser.add_argument(
        "--tau", type=float, default=None, help="coverage ratio for every IDEA variant (default: SPEC's 0.7)"
    )
    parser.add_argument("--render-only", type=Path, default=None, help="rewrite the report from a saved digitnav.json")
    args = parser.parse_args(argv)
    from .report import write_report

    if args.render_only:
        print(f"wrote {render_only(args.render_only, args.out)}")
        return 0

    config = BenchConfig(seeds=args.seeds, tau=args.tau)
    if args.quick:
        config = BenchConfig(seeds=1, stream=StreamConfig(environments=2, rounds=1, episodes_per_visit=1), tau=args.tau)
    from tqdm import tqdm

    total = config.seeds * (len(SPLITS) * len(MAIN_METHODS) + len(ABLATION) + 6)
    bar = tqdm(total=total, desc="DigitNav-C", unit="run", disable=args.quiet)

    def tick(result):
        bar.set_postfix_str(f"{result['method']} {result['split']} s{result['seed']}")
        bar.update(1)

    started = time.perf_counter()
    args.out.mkdir(parents=True, exist_ok=True)
    cache = RunCache(None if args.fresh else args.out / ".runs.jsonl", config)
    grid = run_grid(MAIN_METHODS, SPLITS, config, args.workers, progress=tick, cache=cache)
    ablation = run_grid(list(ABLATION), ["val_unseen"], config, args.workers, keep_for=(), progress=tick, cache=cache)
    protocols = transfer(config, grid, progress=tick)
    bar.close()
    seconds, command = time.perf_counter() - started, argv if argv is not None else sys.argv[1:]
    path = write_report(args.out, config, grid, ablation, protocols, seconds, command)
    payload = {
        "config": asdict(config),
        "grid": _strip(grid),
        "ablation": _strip(ablation),
        "transfer": _strip(protocols),
    }
    (args.out / "digitnav.json").write_text(json.dumps({**payload, "seconds": seconds, "argv": command}))
    print(f"wrote {path} and its plots")
    return 0


def _strip(rows):
    return [{k: v for k, v in r.items() if k != "library_file"} for r in rows]


def render_only(raw: Path, out: Path) -> Path:
    """Rewrite the report and plots from a saved digitnav.json (no runs)."""
    from .report import write_report

    data = json.loads(raw.read_text())
    c = data["config"]
    config = BenchConfig(seeds=c["seeds"], stream=StreamConfig(**c["stream"]), tau=c["tau"])
    return write_report(
        out, config, data["grid"], data["ablation"], data["transfer"], data.get("seconds", 0.0), data.get("argv", [])
    )


if __name__ == "__main__":
    raise SystemExit(main())

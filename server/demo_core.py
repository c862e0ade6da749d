"""A short, self-contained look at the method on synthetic statistics.

Environments are corruptions of one source: each shifts the feature mean along
a few directions and scales the std. Their assets fill a library under its
budget; unseen environments that mix known shifts are then bridged, and the
exact simplex solve is compared with the paper's clip-and-renormalise.
(The DigitNav-C fleet demo over HTTP replaces this as the main job.)
"""

from __future__ import annotations

import time

import numpy as np

from assetbridge.core import Library, LibrarySpec, solve_bridge, stack_stats


def run_core_demo(*, dim: int, prompt_len: int, k_max: int, environments: int, targets: int, seed: int) -> int:
    rng = np.random.default_rng(seed)
    source_mean, source_std = rng.normal(size=dim), rng.uniform(0.5, 1.5, size=dim)
    directions = rng.normal(size=(6, dim)) / np.sqrt(dim) * 4

    def environment(mix):
        mean = source_mean + mix @ directions + 0.05 * rng.normal(size=dim)
        std = source_std * np.exp(0.2 * (mix @ rng.normal(size=(6, dim))) / 6)
        return stack_stats(mean, std)

    library = Library(LibrarySpec(dim=dim, prompt_len=prompt_len, k_max=k_max, feature_space="synthetic-demo"))
    for _ in range(environments):
        mix = rng.dirichlet(np.full(6, 0.3))
        stats = environment(mix)
        prompt = rng.normal(scale=0.02, size=(prompt_len, dim))
        library.submit(prompt, stats, uncertainty=float(rng.uniform(0.2, 1.5)))
    print(
        f"library: {library.size} assets (budget {k_max}) carrying {library.submissions} submissions, version {library.version}"
    )
    print(f"footprint: {footprint_kb(library):.1f} KB as float32\n")

    stats = library.stats_matrix().astype(np.float64)
    u = np.array([a.uncertainty for a in library.assets])
    print(
        f"{'target':>6} {'W2 to nearest':>14} {'bridge W2':>10} {'J exact':>10} {'J paper':>10} {'paper/exact':>11} {'support':>8}"
    )
    for t in range(targets):
        target = environment(rng.dirichlet(np.full(6, 0.5)))
        nearest = float(np.min(np.linalg.norm(stats - target, axis=1)))
        exact = solve_bridge(stats, target, u, library.spec.lam, "exact")
        paper = solve_bridge(stats, target, u, library.spec.lam, "paper")
        print(
            f"{t:>6} {nearest:>14.3f} {exact.residual:>10.3f} {exact.objective:>10.4f} {paper.objective:>10.4f}"
            f" {paper.objective / exact.objective:>11.4f} {int((exact.weights > 0).sum()):>8}"
        )
    start = time.perf_counter()
    n = 2000
    for _ in range(n):
        library.bridge(target)
    print(f"\ncached bridge: {1e6 * (time.perf_counter() - start) / n:.0f} us per request (K={library.size}, C={dim})")
    return 0


def footprint_kb(library: Library) -> float:
    """float32 numbers per asset: L*C + 2C + 2 (u, count), plus the source statistics."""
    spec = library.spec
    per_asset = spec.prompt_len * spec.dim + 2 * spec.dim + 2
    source = 0 if library.source_stats is None else library.source_stats.size
    return 4 * (library.size * per_asset + source) / 1024

"""Labelled-asset fits and the entropy+KL window optimisation: a batch as one padded forward against
one call per step.

    ./dev bench labelled_fit          # writes the "Labelled fits" section of BENCHMARKS.md

The benchmarks' own fits (digitnav.bench.fit_domain, babyai.bench.fit_domain: the labelled
episodes of one domain, the benchmark's epochs, minibatches of 16, the held-out check), one torch
thread, with the shipped policy (which answers batch_logits, client.policy) and with the same
policy seen through a wrapper without it, as a third-party policy is fitted. Both must learn the
same asset to rounding: their held-out checks are printed side by side. Then an agent's window
optimisation with our earlier default's settings (digitnav.methods.ENTROPY_KL: W = 8 steps, 10 AdamW steps of
the entropy + KL objective, which needs the decisions only), the median of 20, both ways.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from benchmarks.solver import write_section  # noqa: E402


class OneAtATime:
    """A policy without batch_logits: the fit calls it once per labelled step."""

    def __init__(self, policy: Any) -> None:
        self.policy, self.num_layers, self.dim = policy, policy.num_layers, policy.dim

    def __call__(self, observation: Any, prompt: torch.Tensor | None = None) -> Any:
        return self.policy(observation, prompt)


def digitnav(batched: bool) -> dict[str, Any]:
    from assetbridge.digitnav.bench import BenchConfig, fit_domain
    from assetbridge.digitnav.train import load_policy

    policy = load_policy(asset="token_map")
    return fit_domain("val_seen", 0, BenchConfig(), "token_map", policy if batched else OneAtATime(policy))


def babyai(batched: bool) -> dict[str, Any]:
    from assetbridge.babyai.bench import BenchConfig, domains, fit_domain
    from assetbridge.babyai.env import LEVEL
    from assetbridge.babyai.train import load_policy

    config = BenchConfig.for_level(LEVEL)
    name = next(iter(domains("val", config)))
    policy = load_policy(config.level, "token_map")
    return fit_domain("val", name, config, "token_map", policy if batched else OneAtATime(policy))


def window_optimisation(batched: bool, repeats: int = 20) -> float:
    """Median seconds of one window optimisation (the entropy+KL settings, our earlier default) on DigitNav-C steps."""
    import numpy as np

    from assetbridge.client.adapt import optimise_window
    from assetbridge.digitnav.bench import BenchConfig, split_pools
    from assetbridge.digitnav.methods import ENTROPY_KL
    from assetbridge.digitnav.policy import observe
    from assetbridge.digitnav.train import load_policy
    from assetbridge.digitnav.world import SPLIT_POOLS, episodes_in, make_house, split_domains

    domain, _ = split_domains("val_seen", BenchConfig().stream, 0)[0]
    rng = np.random.default_rng(5)
    house = make_house(split_pools(0)[SPLIT_POOLS["val_seen"]], domain, rng, "window")
    steps = [observe(e, n, t, list(e.path[: t + 1])) for e in episodes_in(house, 4, rng) for t, n in enumerate(e.path)]
    window = steps[: ENTROPY_KL.window]
    policy = load_policy(asset="token_map")
    runner = policy if batched else OneAtATime(policy)
    init = torch.zeros(4, policy.dim, dtype=torch.float64)
    source, alpha = torch.zeros(4, 2 * policy.dim, dtype=torch.float64), torch.full((4,), 0.25, dtype=torch.float64)
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        optimise_window(
            runner,
            window,
            init,
            source,
            alpha,
            ENTROPY_KL.objective,
            ENTROPY_KL.steps,
            ENTROPY_KL.lr,
            ENTROPY_KL.weight_decay,
        )
        times.append(time.perf_counter() - start)
    return statistics.median(times)


BENCHES = {"DigitNav-C (val_seen, first domain)": digitnav, "BabyAI (val, first domain)": babyai}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--no-write", action="store_true", help="print only")
    args = parser.parse_args()
    torch.set_num_threads(1)
    lines = [
        "## Labelled fits",
        "",
        f"Command: `./dev bench labelled_fit`; one run on {platform.machine()} / {platform.python_version()}, "
        f"torch {torch.__version__}, one torch thread. A fit of the benchmark's labelled asset (token map) for one "
        "domain, its held-out check included: the shipped policy runs each minibatch of 16 steps (and the check, "
        "64 at a time) as one padded forward (`batch_logits`); `one call per step` is the same policy through a "
        "wrapper without it. Both learn the same asset to rounding (the held-out columns).",
        "",
        "| benchmark | one call per step (s) | batched (s) | speed-up | held-out accuracy one / batched "
        "| held-out loss one / batched |",
        "|---|---|---|---|---|---|",
    ]
    for label, bench in BENCHES.items():
        timed = {}
        for batched in (False, True):
            start = time.perf_counter()
            row = bench(batched)
            timed[batched] = (time.perf_counter() - start, row)
            print(label, "batched" if batched else "one call per step", f"{timed[batched][0]:.1f} s", flush=True)
        (slow, one), (fast, many) = timed[False], timed[True]
        lines.append(
            f"| {label} | {slow:.1f} | {fast:.1f} | {slow / fast:.1f}x "
            f"| {one['heldout']['accuracy']:.3f} / {many['heldout']['accuracy']:.3f} "
            f"| {one['heldout']['loss']:.6f} / {many['heldout']['loss']:.6f} |"
        )
    slow, fast = window_optimisation(False), window_optimisation(True)
    lines += [
        "",
        "| an agent's window optimisation (entropy + KL, our earlier default: W = 8, 10 AdamW steps, entropy + KL) "
        "| one call per step (ms) | batched (ms) | speed-up |",
        "|---|---|---|---|",
        f"| DigitNav-C, one window, median of 20 | {1e3 * slow:.1f} | {1e3 * fast:.1f} | {slow / fast:.1f}x |",
    ]
    text = "\n".join(lines) + "\n\n"
    print(text)
    if not args.no_write:
        write_section(text, "labelled_fit")
        print("wrote BENCHMARKS.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())

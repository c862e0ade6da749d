"""Does the headline sharing result survive a fresh stream seed? DigitNav-C v2, test_unseen only:
new domains (camera maps, motion directions), new houses, new episodes, new labelled fits;
the gate fixed at the value the main run chose on val. Writes reports/digitnav_seed_check.md.

    python benchmarks/digitnav_seed_check.py [--seed 1] [--gate 0.5]
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from assetbridge.digitnav.pools import worker_pool


def _call(task):
    from assetbridge.digitnav import bench

    fn, args = task
    return getattr(bench, fn)(*args)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--gate", type=float, default=0.5)
    parser.add_argument("--out", type=Path, default=Path("reports/digitnav_seed_check.md"))
    args = parser.parse_args()
    from assetbridge.digitnav import bench
    from assetbridge.digitnav.stats import gain_ratio, paired_difference
    from assetbridge.digitnav.world import split_domains

    start = time.perf_counter()
    config = bench.BenchConfig(seed=args.seed)
    split = "test_unseen"
    with worker_pool(2) as pool:
        n = len(split_domains(split, config.stream, config.seed))
        fits = list(pool.map(_call, [("fit_domain", (split, i, config, "token_map")) for i in range(n)]))
        tasks = [
            ("run_method", ("source", split, config)),
            ("run_oracle", (split, fits, config, "token_map")),
            ("run_shared", (split, fits, config, args.gate, "labelled")),
            ("run_shared", (split, fits, config, args.gate, "leave-one-out")),
        ]
        source, oracle, shared, loo = pool.map(_call, tasks)

    def headline(r):
        return [x for x in r["rows"] if not x["control"]]

    src = headline(source)
    d_shared = paired_difference(headline(shared), src)
    d_oracle = paired_difference(headline(oracle), src)
    d_loo = paired_difference(headline(loo), src)
    ratio = gain_ratio(headline(shared), headline(oracle), src)
    lines = [
        f"# Fresh-seed check of the sharing result (DigitNav-C v2, test_unseen, stream seed {args.seed})",
        "",
        f"Command: `python benchmarks/digitnav_seed_check.py --seed {args.seed} --gate {args.gate}` "
        f"({(time.perf_counter() - start) / 60:.1f} min, 2 cores). Paired SR differences against the frozen policy, "
        "95% bootstrap over visits, headline families only; the gate is the one the main run chose on val.",
        "",
        "| protocol | Δ SR vs frozen | episodes |",
        "|---|---|---|",
        f"| oracle token map per domain | {d_oracle[0]:+.1f} [{d_oracle[1]:+.1f}, {d_oracle[2]:+.1f}] | {d_oracle[3]} |",
        f"| fresh agent, no optimisation, labelled library | {d_shared[0]:+.1f} [{d_shared[1]:+.1f}, {d_shared[2]:+.1f}] "
        f"| {d_shared[3]} |",
        f"| the same, leaving the test family out | {d_loo[0]:+.1f} [{d_loo[1]:+.1f}, {d_loo[2]:+.1f}] | {d_loo[3]} |",
        "",
        f"Share of the oracle's gain: {ratio[0]:.2f} [{ratio[1]:.2f}, {ratio[2]:.2f}]. Labelled token maps shared: "
        f"{sum(f['shareable'] for f in fits if not f['control'])} of {sum(not f['control'] for f in fits)}.",
    ]
    args.out.write_text("\n".join(lines) + "\n")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

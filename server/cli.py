"""The `assetbridge` command.

Subcommands import what they need lazily, so `assetbridge --help` works with
only the core installed.
"""

from __future__ import annotations

import argparse
import sys


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="assetbridge", description="Shared test-time-adaptation assets for embodied agents.")
    commands = parser.add_subparsers(dest="command", required=True)

    demo = commands.add_parser(
        "demo",
        help="run the demo",
        description="Build an in-memory asset library from synthetic environments and bridge unseen ones "
        "(exact simplex solve vs the paper's clip-and-renormalise).",
    )
    demo.add_argument("--dim", type=int, default=64, help="feature width C (default 64)")
    demo.add_argument("--prompt-len", type=int, default=4, help="prompt length L (default 4)")
    demo.add_argument("--k-max", type=int, default=8, help="library capacity budget (default 8)")
    demo.add_argument("--environments", type=int, default=24, help="environments that submit assets (default 24)")
    demo.add_argument("--targets", type=int, default=6, help="unseen environments to bridge (default 6)")
    demo.add_argument("--seed", type=int, default=0)
    demo.set_defaults(run=_run_demo)

    args = parser.parse_args(argv)
    return int(args.run(args) or 0)


def _run_demo(args: argparse.Namespace) -> int:
    from .demo_core import run_core_demo

    return run_core_demo(
        dim=args.dim,
        prompt_len=args.prompt_len,
        k_max=args.k_max,
        environments=args.environments,
        targets=args.targets,
        seed=args.seed,
    )


if __name__ == "__main__":
    sys.exit(main())

"""Shifts in none of BabyAI-C's families, through the public `corrupt(image, rng)` contract: does our
unsupervised default help, or harm, where its settings were never looked at?

    .venv/bin/python benchmarks/babyai_novel_shifts.py [--level GoToLocal] [--variants ours ...]

An independent check of a user's kind: ten shifts written here as plain callables (none is a
severity of blur, noise, contrast, brightness, dark, colour_cast, hue_rotation, pixelate, warp or
haze), each with a ladder of four severities of which the frozen policy alone picks one (the level
whose SR on calibration episodes is nearest 50%, as the benchmark's gate picks by the frozen policy),
then one stream that visits them in turn, the frozen policy, Tent and `make_agent("ours",
BenchConfig())` walking identical episodes via `babyai.run.run_domains`. The shifts were fixed, and split into two
halves, before anything was run on them: "choose" may inform a setting of our default, "held out" only
reports (reports/babyai_novel_shifts*.md says which half each row is in). Paired differences, 95%
bootstrap over visits (a visit's episodes resampled together).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np

from assetbridge.digitnav.pools import worker_pool

Corrupt = Callable[[np.ndarray, np.random.Generator], np.ndarray]
VISITS, EPISODES = 6, 10


def _u8(x: np.ndarray) -> np.ndarray:
    return np.clip(np.rint(x), 0, 255).astype(np.uint8)


LEVELS = (1, 2, 3, 4)  # each shift's severity ladder, mildest first


def gamma(seed: int, level: int) -> Corrupt:
    """A camera's tone curve: mid-tones pushed down (gamma 1.3 / 1.6 / 2.0 / 2.5), black and white kept."""
    g = (1.3, 1.6, 2.0, 2.5)[level - 1] * (1 + 0.05 * np.random.default_rng(seed).random())
    return lambda img, rng: _u8(255.0 * (img / 255.0) ** g)


def posterize(seed: int, level: int) -> Corrupt:
    """Every channel quantised to 8 / 6 / 4 / 3 levels (a cheap codec's banding)."""
    step = 255.0 / ((8, 6, 4, 3)[level - 1] - 1)
    return lambda img, rng: _u8(np.round(img / step) * step)


def salt_pepper(seed: int, level: int) -> Corrupt:
    """8 / 15 / 25 / 35% of the pixels, fresh per view, stuck at black or white (dead and hot cells)."""
    share = (0.08, 0.15, 0.25, 0.35)[level - 1]

    def run(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        out = img.copy()
        hit = rng.random(img.shape[:2]) < share
        out[hit] = np.where(rng.random(int(hit.sum())) < 0.5, 0, 255)[:, None]
        return out

    return run


def scanlines(seed: int, level: int) -> Corrupt:
    """Rows of pixels dropped to black, one in 4 / 3 / 2, or two in 3 (an interlacing fault)."""
    period, dropped = ((4, 1), (3, 1), (2, 1), (3, 2))[level - 1]
    start = int(np.random.default_rng(seed).integers(period))

    def run(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        out = img.copy()
        rows = (np.arange(img.shape[0]) - start) % period < dropped
        out[rows] = 0
        return out

    return run


def desaturate(seed: int, level: int) -> Corrupt:
    """Colours mixed 70 / 85 / 95 / 100% towards their grey (a faded sensor): colour names get harder."""
    share = (0.7, 0.85, 0.95, 1.0)[level - 1]

    def run(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        grey = img.astype(np.float64) @ np.array([0.299, 0.587, 0.114])
        return _u8((1 - share) * img + share * grey[..., None])

    return run


def channel_swap(seed: int, level: int) -> Corrupt:
    """The colour channels in another fixed order (a miswired camera): semantic, colours are renamed.
    One severity: the ladder's levels are the same shift."""
    orders = ((1, 2, 0), (2, 0, 1), (0, 2, 1), (2, 1, 0), (1, 0, 2))
    order = list(orders[int(np.random.default_rng(seed).integers(len(orders)))])
    return lambda img, rng: np.ascontiguousarray(img[..., order])


def invert(seed: int, level: int) -> Corrupt:
    """Mixed 20 / 35 / 65 / 100% towards the negative image (at 50% everything would be grey)."""
    share = (0.2, 0.35, 0.65, 1.0)[level - 1]
    return lambda img, rng: _u8((1 - share) * img + share * (255.0 - img))


def vignette(seed: int, level: int) -> Corrupt:
    """Corners darkened radially, to 25 / 10 / 3 / 0% of their brightness (a cheap wide lens)."""
    strength, power = ((0.75, 2.0), (0.9, 1.5), (0.97, 1.0), (1.0, 0.7))[level - 1]
    cache: dict[tuple[int, int], np.ndarray] = {}

    def run(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        h, w = img.shape[:2]
        if (h, w) not in cache:
            y, x = np.mgrid[0:h, 0:w]
            r = np.hypot((y - (h - 1) / 2) / (h / 2), (x - (w - 1) / 2) / (w / 2)) / np.sqrt(2)
            cache[(h, w)] = (1.0 - strength * r**power)[..., None]
        return _u8(img * cache[(h, w)])

    return run


def occlusion(seed: int, level: int) -> Corrupt:
    """A fixed dark smudge over a 14 / 21 / 28 / 35 px square of the 56 px view (a dirty lens)."""
    size = (14, 21, 28, 35)[level - 1]
    rng0 = np.random.default_rng(seed)
    top, left = int(rng0.integers(0, 56 - size)), int(rng0.integers(0, 56 - size))

    def run(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        out = img.copy()
        out[top : top + size, left : left + size] = 20
        return out

    return run


def motion_blur(seed: int, level: int) -> Corrupt:
    """A horizontal box blur 5 / 9 / 15 / 21 px wide (the camera panning during exposure)."""
    width = (5, 9, 15, 21)[level - 1]

    def run(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        padded = np.pad(img.astype(np.float64), ((0, 0), (width // 2, width // 2), (0, 0)), mode="edge")
        return _u8(sum(padded[:, i : i + img.shape[1]] for i in range(width)) / width)

    return run


# fixed, with their halves, before the first run
CHOOSE = {"gamma": gamma, "posterize": posterize, "salt_pepper": salt_pepper, "scanlines": scanlines,
          "desaturate": desaturate}  # fmt: skip
HELD_OUT = {"channel_swap": channel_swap, "invert": invert, "vignette": vignette, "occlusion": occlusion,
            "motion_blur": motion_blur}  # fmt: skip
SHIFTS = {**CHOOSE, **HELD_OUT}


CALIBRATION = 20  # the frozen policy's episodes per shift and ladder level that pick its severity
CALIBRATION_SEED = 7919  # added to the stream seed: calibration episodes are never the stream's


def shift(level: str, seed: int, name: str, severity: int) -> Corrupt:
    return SHIFTS[name](zlib.crc32(f"novel/{level}/{name}/{seed}".encode()), severity)


def stream(level: str, seed: int, severities: dict[str, int]) -> dict[str, Corrupt]:
    return {name: shift(level, seed, name, severities[name]) for name in SHIFTS}


def calibrate(task: tuple[str, str, int]) -> tuple[str, dict[int, float]]:
    """The frozen policy's SR on one shift at every ladder level, on calibration episodes only: as the
    benchmark's gate, the severity is picked by the frozen policy alone (never by an adapting agent)."""
    import torch

    from assetbridge.babyai import bench
    from assetbridge.babyai.run import run_domains

    torch.set_num_threads(1)
    level, name, seed = task
    agent = bench.make_agent("source", bench.BenchConfig.for_level(level))
    ladder = {f"{name}@{k}": shift(level, seed, name, k) for k in LEVELS}
    rows = run_domains(agent, ladder, level, 2, CALIBRATION // 2, seed + CALIBRATION_SEED)
    return name, {
        k: 100.0 * float(np.mean([r["success"] for r in rows if r["domain"] == f"{name}@{k}"])) for k in LEVELS
    }


def pick(srs: dict[int, float]) -> int:
    """The ladder level whose calibration SR is nearest 50% (the milder one on a tie)."""
    return min(LEVELS, key=lambda k: (abs(srs[k] - 50.0), k))


PLAIN = ("source", "tent", "align", "align+test")  # make_agent's own methods: align+test is ours without a library


def variants() -> dict[str, Any]:
    """Named changes of our default (AgentConfig fields) a run may put beside it."""
    return {
        "ours": None,
        **{f"ours-z{z:g}": {"accept_z": z} for z in (1.0, 2.0)},
        "ours-prior": {"accept": "prior"},  # our default since 2026-12-25: now the same as "ours"
        "ours-entropy": {"accept": "entropy"},  # our default from 2026-12-18 to 2026-12-25
    }


def walk(task: tuple[str, str, int, dict[str, Any] | None]) -> tuple[str, list[dict[str, Any]]]:
    import torch

    from assetbridge.babyai import bench
    from assetbridge.babyai.run import run_domains

    torch.set_num_threads(1)
    name, level, seed, changes, visits, severities = task
    config = bench.BenchConfig.for_level(level)
    if name in PLAIN:
        agent: Any = bench.make_agent(name, config)
    else:
        agent_config = None if changes is None else replace(bench.ALIGNED, **changes)
        agent = bench.make_agent("ours", config, agent_config=agent_config)
    rows = run_domains(agent, stream(level, seed, severities), level, visits, EPISODES, seed)
    return name, rows


def render(
    level: str,
    seed: int,
    visits: int,
    rows: dict[str, list[dict[str, Any]]],
    minutes: float,
    argv: list[str],
    calibration: dict[str, dict[int, float]],
) -> str:
    from assetbridge.babyai.report import made_worse
    from assetbridge.digitnav.stats import interval_text, paired_difference

    names = [n for n in rows if n != "source"]
    mapped = [n for n in names if n != "tent"]  # agents whose steps act with an asset or the identity
    lines = [
        f"# Shifts in none of BabyAI-C's families ({level})",
        "",
        f"Command: `python benchmarks/babyai_novel_shifts.py {' '.join(argv)}` ({minutes:.1f} min). Ten shifts written "
        "as plain `corrupt(image, rng)` callables (benchmarks/babyai_novel_shifts.py says what each does), none a "
        "severity of a BabyAI-C family, each with a ladder of four severities. As the benchmark's gate does, the "
        f"frozen policy alone picks each shift's severity: the level whose SR on {CALIBRATION} calibration episodes "
        "(their own layouts) is nearest 50%. One stream then visits the shifts in turn "
        f"({visits} visits of {EPISODES} episodes each, stream seed {seed}); every agent walks identical episodes "
        "from a fresh start (`make_agent(..., BenchConfig())`, a fresh library). The halves were fixed before any "
        "run: *choose* may inform a setting of our default, *held out* only reports. Paired differences against the "
        "frozen policy, 95% bootstrap over visits.",
        "",
        "| shift | half | severity (calibration SR at levels 1-4) | frozen SR | "
        + " | ".join(f"{n} SR | {n} - frozen" for n in names)
        + "".join(f" | {n}: steps on a map (%)" for n in mapped)
        + " |",
        "|---|---|---|---|" + "---|---|" * len(names) + "---|" * len(mapped),
    ]

    def of(name: str, group: Any) -> list[dict[str, Any]]:
        return [r for r in rows[name] if r["domain"] in group]

    def sr(name: str, group: Any) -> float:
        return 100.0 * float(np.mean([r["success"] for r in of(name, group)]))

    def cells(group: Any) -> str:
        out = " | ".join(
            f"{sr(n, group):.1f} | {interval_text(paired_difference(of(n, group), of('source', group)), True)}"
            for n in names
        )
        for n in mapped:
            picked = of(n, group)
            out += f" | {100 * sum(r['covered'] for r in picked) / max(1, sum(r['steps'] for r in picked)):.0f}"
        return out

    for name in SHIFTS:
        half = "choose" if name in CHOOSE else "held out"
        ladder = " / ".join(f"{calibration[name][k]:.0f}" for k in LEVELS)
        chosen = pick(calibration[name])
        lines.append(f"| {name} | {half} | {chosen} ({ladder}) | {sr('source', {name}):.1f} | {cells({name})} |")
    for label, group in (("choose", CHOOSE), ("held out", HELD_OUT), ("all", SHIFTS)):
        lines.append(f"| **pooled** | {label} | | {sr('source', group):.1f} | {cells(group)} |")
    harmed = {n: [s for s in SHIFTS if made_worse(paired_difference(of(n, {s}), of("source", {s})))] for n in names}
    lines += ["", "Shifts made worse (a paired difference below -3 with its interval below zero):"]
    lines += [f"- {n}: {', '.join(h) if h else 'none'}" for n, h in harmed.items()]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--level", default="GoToLocal")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--visits", type=int, default=VISITS, help="visits of each shift")
    parser.add_argument(
        "--methods",
        nargs="*",
        default=["ours", "tent"],
        help="of: tent, align, align+test, ours, ours-z1, ours-z2, ours-prior",
    )
    parser.add_argument("--out", type=Path, default=None)
    args = parser.parse_args(argv)
    given = sys.argv[1:] if argv is None else argv
    known = variants()
    for m in args.methods:
        if m not in PLAIN and m not in known:
            parser.error(f"--methods: unknown {m!r}; known: {', '.join([*PLAIN[1:], *known])}")
    start = time.perf_counter()
    with worker_pool(args.workers) as pool:
        calibration = dict(pool.imap_unordered(calibrate, [(args.level, name, args.seed) for name in SHIFTS]))
        severities = {name: pick(calibration[name]) for name in SHIFTS}
        print("severities:", severities, flush=True)
        tasks = [
            (m, args.level, args.seed, None if m in PLAIN else known[m], args.visits, severities)
            for m in dict.fromkeys(["source", *args.methods])
        ]
        rows: dict[str, list[dict[str, Any]]] = {}
        for name, walked in pool.imap_unordered(walk, tasks):  # a line per finished walk (each a few minutes)
            rows[name] = walked
            print(f"walked {name}: {len(walked)} episodes, {(time.perf_counter() - start) / 60:.1f} min", flush=True)
    rows = {m: rows[m] for m, *_ in tasks}
    minutes = (time.perf_counter() - start) / 60
    suffix = "" if args.level == "GoToLocal" else f"-{args.level.lower()}"
    out = args.out or Path(f"reports/babyai_novel_shifts{suffix}.md")
    text = render(args.level, args.seed, args.visits, rows, minutes, given, calibration)
    out.write_text(text)
    out.with_suffix(".json").write_text(json.dumps({"calibration": calibration, "rows": rows}))
    print(text)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Alignment probe for BabyAI-C: every shift family at two severities, the frozen policy against the
closed-form alignment with and without a label-free acceptance test (reports/babyai_align_probe.md).

The settings of our unsupervised default (the test, its margin, the shrinkage) are chosen on the
"val" domains here: their own domain seeds and episodes, never the benchmark's test ones. The "test"
rows are the robustness table's: run once, with the settings chosen on val.

    .venv/bin/python benchmarks/babyai_align_probe.py --split val [--level GoToLocal] [--workers 2]
    .venv/bin/python benchmarks/babyai_align_probe.py --render
    .venv/bin/python benchmarks/babyai_align_probe.py --null ours-prior   # how often noise alone fails the rule
    .venv/bin/python benchmarks/babyai_align_probe.py --judge ours-prior --against ours-entropy  # paired

"ours" is our default as make_agent builds it now; "ours-entropy" is the default before 2026-12-25 (the
entropy test), built the same way. Rows stored before that date under "ours" were renamed "ours-entropy",
which is what they ran: every variant judged in docs/method.md up to then was judged against it.
"ours-d8" is the prior test's default deciding every 8 steps (bench.ALIGNED_EVERY_8), the default until
decisions every 16 steps replaced it later on 2026-12-25; its stored rows were renamed the same way.
"""

from __future__ import annotations

import argparse
import json
import time
import zlib
from dataclasses import replace
from pathlib import Path
from typing import Any

from assetbridge.digitnav.pools import worker_pool

OUT = Path("reports")
SEVERITIES = (2, 4)
VISITS, EPISODES = 2, 10


def variants() -> dict[str, Any]:
    from assetbridge.babyai.bench import ALIGNED as aligned
    from assetbridge.client import UNSUPERVISED, AgentConfig

    base = AgentConfig(candidates=("align",), share=False)
    return {
        # our default with the paired test (AgentConfig.accept_z): a gain must stand out of the window's noise
        **{f"ours-z{z:g}": replace(UNSUPERVISED, accept_z=z) for z in (1.0, 2.0)},
        # our default weighing each candidate's mean gap over its last n decisions (AgentConfig.accept_memory)
        **{f"ours-mem{n}": replace(UNSUPERVISED, accept_memory=n) for n in (4, 16)},
        # the alignment raising channels' std, never lowering it (AgentConfig.align_attenuate)
        "ours-raise": replace(UNSUPERVISED, align_attenuate=False),
        # the prior test: the mean entropy plus the window's mean decision's KL from the source's (accept="prior")
        "ours-prior": replace(UNSUPERVISED, accept="prior"),
        # and weighing each candidate over its last 4 decisions (the signal is right over a domain's steps,
        # noisy over one window's)
        **{f"ours-prior-mem{n}": replace(UNSUPERVISED, accept="prior", accept_memory=n) for n in (4, 16)},
        # each candidate judged on the steps it acted (AgentConfig.accept_onpolicy), by the prior test
        "ours-prior-onpolicy": replace(UNSUPERVISED, accept="prior", accept_onpolicy=True),
        "align-half-raise-untested": replace(base, accept="off", align_shrink=0.5, align_attenuate=False),
        # BabyAI-C's default (bench.ALIGNED: the prior test, decisions every 16 steps) with the map only
        # raising channels' std, and with the map a quarter of the way (the maze's heavy noise, 2026-12-25)
        "aligned-raise": replace(aligned, align_attenuate=False),
        "aligned-quarter": replace(aligned, align_shrink=0.25),
        "align-untested": replace(base, accept="off"),
        "align-half-untested": replace(base, accept="off", align_shrink=0.5),
        "align+entropy": base,
        "align+entropy-m0.1": replace(base, accept_margin=0.1),
        "align+confidence": replace(base, accept="confidence"),
        "align-3q-untested": replace(base, accept="off", align_shrink=0.75),
        "align-half+entropy": replace(base, align_shrink=0.5),
        "align-half+confidence": replace(base, accept="confidence", align_shrink=0.5),
        # moments since the start (one domain per probe walk) rather than over the last 32 steps
        "align-half-running-untested": replace(base, accept="off", align_shrink=0.5, align_moments="running"),
        "align-half-running+entropy": replace(base, align_shrink=0.5, align_moments="running"),
    }


def built(variant: str) -> Any:
    """The AgentConfig make_agent is given for a variant built as a user gets it ("ours": None, the
    default), or False for a variant of variants() built on a bare library."""
    from assetbridge.babyai.bench import ALIGNED_EVERY_8
    from assetbridge.client import UNSUPERVISED

    return {"ours": None, "ours-entropy": UNSUPERVISED, "ours-d8": ALIGNED_EVERY_8}.get(variant, False)


def domain_seed(level: str, split: str, family: str, severity: int, stream: int = 0) -> int:
    """A domain's seed; stream > 0 draws a fresh domain of the same family and severity (--seed)."""
    fresh = f"/seed{stream}" if stream else ""
    return zlib.crc32(f"babyai/robust/{level}/{split}/{family}/{severity}{fresh}".encode()) % 100_000


def episode_seed(split: str, name: str, stream: int = 0) -> int:
    """The seed of a domain's episodes (their layouts and missions); stream > 0 draws fresh ones."""
    fresh = f"/seed{stream}" if stream else ""
    return zlib.crc32(f"{split}/{name}{fresh}".encode()) % 10_000


def probe_path(stream: int = 0) -> Path:
    """Where a stream's rows go: seed 0's (the rows that chose the default and the reports' robustness
    tables) in babyai_align_probe.jsonl, fresh seeds' beside it, never mixed with them."""
    return OUT / ("babyai_align_probe.jsonl" if not stream else f"babyai_align_probe-seed{stream}.jsonl")


def probe(task: tuple[str, str, str, int, tuple[str, ...], int, int]) -> dict[str, Any]:
    import numpy as np
    import torch

    from assetbridge.babyai import bench
    from assetbridge.babyai.run import run_domains
    from assetbridge.babyai.shifts import Domain
    from assetbridge.babyai.train import load_policy
    from assetbridge.client import IdeaAgent, LocalLibrary, SourceAgent

    level, split, family, severity, names, visits, stream = task
    torch.set_num_threads(1)
    name = f"{family}-{severity}"
    domain = {name: Domain(family, severity, domain_seed(level, split, family, severity, stream))}
    seed = episode_seed(split, name, stream)
    start = time.perf_counter()

    def walk(agent: Any) -> list[dict[str, Any]]:
        traces: list[Any] = []
        step = agent.step

        def traced(o: Any) -> Any:
            r = step(o)
            traces.append(r.trace)
            return r

        agent.step = traced
        rows = run_domains(agent, domain, level, visits, EPISODES, seed)
        decided = [t for t in traces if t.scores]
        return [
            {"success": [bool(r["success"]) for r in rows], "ms": float(np.mean([r["ms"] for r in rows]))},
            {"decisions": len(decided), "accepted": sum(t.chosen != "identity" for t in decided)},
        ]

    out: dict[str, Any] = {"level": level, "split": split, "domain": name, "methods": {}}
    if stream:
        out["seed"] = stream
    rows, _ = walk(SourceAgent(load_policy(level)))
    out["methods"]["source"] = rows
    source = bench.source_statistics_with_inputs(level)
    every = variants()
    for v in names:
        config = built(v)
        agent = (
            bench.make_agent("ours", bench.BenchConfig.for_level(level), agent_config=config)  # as a user gets it
            if config is not False
            else IdeaAgent(
                load_policy(level, "input_map"),
                LocalLibrary(bench.spec(level, "input_map")),
                source,
                every[v],
                source_actions=bench.source_action_prior(level),
            )
        )
        rows, tally = walk(agent)
        out["methods"][v] = {**rows, **tally}
    out["visits"], out["seconds"] = visits, time.perf_counter() - start
    return out


def merged_runs(path: Path) -> list[dict[str, Any]]:
    """The probe's runs, one per (level, split, domain): several invocations add variants to the same
    domains (each on the same episodes), so their methods are merged."""
    merged: dict[tuple[str, str, str], dict[str, Any]] = {}
    for line in path.read_text().splitlines():
        r = json.loads(line)
        key = (r["level"], r["split"], r["domain"])
        merged.setdefault(key, {**r, "methods": {}})["methods"].update(r["methods"])
    return list(merged.values())


def paired_domains(path: Path, variant: str, split: str = "val", against: str = "ours") -> dict[str, list[list[float]]]:
    """Per level, each domain's per-episode differences (variant minus `against`, our default unless
    named, 0/1 successes) where both ran on the same episodes."""
    out: dict[str, list[list[float]]] = {}
    for r in sorted(merged_runs(path), key=lambda r: (r["level"], r["domain"])):
        methods = r["methods"]
        if r["split"] == split and variant in methods and against in methods:
            a, b = methods[variant]["success"], methods[against]["success"]
            out.setdefault(r["level"], []).append([float(x) - float(y) for x, y in zip(a, b, strict=True)])
    return out


def judge(
    path: Path, variant: str, split: str = "val", harm: float = 3.0, against: str = "ours"
) -> list[dict[str, Any]]:
    """A variant against our default (or `against`) on the probe's domains, per level, paired on the same episodes: both
    mean gains over the frozen policy, the pooled difference with a 95% interval that resamples whole
    domains, and the domains it harms (a paired difference below -harm whose own interval, resampling
    episodes, lies below zero). The calibrated form of the probe's adoption rules (docs/method.md)."""
    import numpy as np

    from assetbridge.digitnav.stats import bootstrap_mean

    runs = [r for r in merged_runs(path) if r["split"] == split]
    out = []
    for level in sorted({r["level"] for r in runs}):
        rows = {
            r["domain"]: r["methods"] for r in runs if r["level"] == level and {variant, against} <= set(r["methods"])
        }
        if not rows:
            continue
        pooled: dict[tuple[str, int], float] = {}
        harmed, gains = [], {against: [], variant: []}
        for domain, m in sorted(rows.items()):
            frozen = 100 * float(np.mean(m["source"]["success"]))
            for name in gains:
                gains[name].append(100 * float(np.mean(m[name]["success"])) - frozen)
            per = {
                (e, 0): 100.0 * (float(a) - float(b))
                for e, (a, b) in enumerate(zip(m[variant]["success"], m[against]["success"], strict=True))
            }
            pooled.update({(domain, e): v for (e, _), v in per.items()})
            mean, lo, hi = bootstrap_mean(per)
            if mean < -harm and hi < 0:
                harmed.append(f"{domain} {mean:+.1f} [{lo:+.1f}, {hi:+.1f}]")
        mean, lo, hi = bootstrap_mean(pooled)
        out.append(
            {
                "level": level,
                "variant": variant,
                "against": against,
                "domains": len(rows),
                "ours": float(np.mean(gains[against])),
                "gain": float(np.mean(gains[variant])),
                "difference": (mean, lo, hi),
                "harmed": harmed,
            }
        )
    return out


def judged_line(j: dict[str, Any]) -> str:
    mean, lo, hi = j["difference"]
    return (
        f"{j['level']}, {j['domains']} domains: gain over frozen {j['ours']:+.1f} ({j['against']}), {j['gain']:+.1f} "
        f"({j['variant']}); {j['variant']} - {j['against']} {mean:+.1f} [{lo:+.1f}, {hi:+.1f}] (domains resampled); "
        f"harmed: {', '.join(j['harmed']) or 'none'}"
    )


def _judged(path: Path) -> list[str]:
    """Every variant run beside our default on val, judged (judge): the probe's summary table."""
    rows = [j for v in variants() for j in judge(path, v)]
    if not rows:
        return []
    lines = [
        "## Every variant against our default (val, paired)",
        "",
        "`--judge VARIANT`: the mean gain over the frozen policy of each, the variant minus our default on "
        "the same episodes with a 95% interval that resamples whole domains, and the domains it harms (more "
        "than 3 SR below our default's, with the domain's own interval, resampling episodes, below zero). "
        "`--null VARIANT` gives how often the older rules' per-domain clause fails from noise alone "
        '(docs/method.md, "How much these rules can tell").',
        "",
        "| variant | level | domains | ours: gain | variant: gain | variant - ours | harmed |",
        "|---|---|---|---|---|---|---|",
    ]
    for j in rows:
        mean, lo, hi = j["difference"]
        lines.append(
            f"| {j['variant']} | {j['level']} | {j['domains']} | {j['ours']:+.1f} | {j['gain']:+.1f} "
            f"| {mean:+.1f} [{lo:+.1f}, {hi:+.1f}] | {', '.join(j['harmed']) or 'none'} |"
        )
    return [*lines, ""]


def null_trip_rate(
    per_level: dict[str, list[list[float]]], bar: float = 10.0, draws: int = 4000, seed: int = 0
) -> float:
    """How often the per-domain clause of the probe's adoption rules ("no domain more than `bar` SR below
    the default's") fails for a variant no different from the default: each episode's paired difference's
    sign flipped at random (the null of exchangeable outcomes), the share of draws in which some domain's
    mean falls below -bar. A rule that fails this often from noise alone cannot tell a good variant from
    the default."""
    import numpy as np

    rng = np.random.default_rng(seed)
    domains = [np.asarray(d, np.float64) for per in per_level.values() for d in per if len(d)]
    if not domains:
        raise ValueError("no domain with paired episodes")
    tripped = 0
    for _ in range(draws):
        tripped += any(100 * float((d * rng.choice([-1.0, 1.0], len(d))).mean()) < -bar for d in domains)
    return tripped / draws


def robust_seeds(level: str, seeds: list[int], method: str = "ours") -> tuple[str, dict[str, Any]]:
    """The robustness table (every family at severities 2 and 4, test domains, `method` against the frozen
    policy) per seed and pooled over the seeds: each seed its own domain seeds and episodes; an episode is
    its own bootstrap unit, as in the reports' table (each has its own layout). Made worse: the reports' bar."""
    from assetbridge.babyai.report import flagged_by_seed, made_worse
    from assetbridge.digitnav.stats import interval_text, paired_difference

    runs: dict[int, dict[str, dict[str, Any]]] = {}
    for s in seeds:
        picked = [r for r in merged_runs(probe_path(s)) if r["level"] == level and r["split"] == "test"]
        runs[s] = {r["domain"]: r["methods"] for r in picked if method in r["methods"]}
    domains = sorted(set.intersection(*(set(v) for v in runs.values())))

    def episodes(s: int, domain: str, who: str) -> list[dict[str, Any]]:
        return as_episodes(runs[s][domain][who]["success"], f"{s}/{domain}")

    def diff(among: list[int], names: list[str]) -> tuple[float, float, float, int]:
        return paired_difference(
            [e for s in among for d in names for e in episodes(s, d, method)],
            [e for s in among for d in names for e in episodes(s, d, "source")],
        )

    lines = [
        f"# Robustness over {len(seeds)} seeds ({level}, test)",
        "",
        f"Command: `python benchmarks/babyai_align_probe.py --robust-seeds {' '.join(map(str, seeds))}`, from the "
        "probe's test rows (`--split test --variants ours`; seed 0's are the reports' robustness table, the others "
        "`--seed N`: fresh domain seeds and episodes of the same families and severities). Per domain, "
        f"`{method}` against the frozen policy on the same episodes per seed and pooled over the seeds; 95% "
        "bootstrap resampling episodes. Made worse: below -3 with the interval below zero.",
        "",
        "| domain | " + " | ".join(f"seed {s}" for s in seeds) + " | pooled | made worse, pooled |",
        "|---|" + "---|" * len(seeds) + "---|---|",
    ]
    per_seed = {(s, d): diff([s], [d]) for s in seeds for d in domains}
    pooled = {d: diff(seeds, [d]) for d in domains}
    harmed = [d for d in domains if made_worse(pooled[d])]
    for d in domains:
        cells = " | ".join(interval_text(per_seed[(s, d)], True) for s in seeds)
        lines.append(f"| {d} | {cells} | {interval_text(pooled[d], True)} | {'yes' if d in harmed else 'no'} |")
    total = diff(seeds, domains)
    cells = " | ".join(interval_text(diff([s], domains), True) for s in seeds)
    lines.append(f"| **pooled** | {cells} | {interval_text(total, True)} | |")
    flagged = {s: [d for d in domains if made_worse(per_seed[(s, d)])] for s in seeds}
    lines += ["", flagged_by_seed(flagged, harmed), ""]
    summary = {
        "seeds": seeds,
        "domains": len(domains),
        "pooled": list(total),
        "made_worse": harmed,
        "differences": {d: list(pooled[d]) for d in domains},  # each domain's, pooled over the seeds
    }
    return "\n".join(lines), summary


def as_episodes(successes: list[Any], unit: str) -> list[dict[str, Any]]:
    """A walk's outcomes as rows of digitnav.stats.paired_difference, each episode its own resampling unit
    (named `unit`/i, so that the episodes of several seeds and domains pooled keep apart)."""
    return [{"visit": f"{unit}/{i}", "episode": 0, "success": x} for i, x in enumerate(successes)]


def stored_seeds() -> list[int]:
    """The stream seeds that have probe rows: 0 and every babyai_align_probe-seedN.jsonl."""
    fresh = [int(p.stem.rsplit("-seed", 1)[1]) for p in OUT.glob("babyai_align_probe-seed*.jsonl")]
    return [0, *sorted(fresh)] if probe_path(0).exists() else sorted(fresh)


def domain_seeds(level: str, split: str, domains: list[str]) -> tuple[str, dict[str, Any]]:
    """Each variant against the frozen policy on a few domains, pooled over every stored seed that ran
    it there (each seed its own domain and episodes; an episode is one bootstrap unit, as in
    robust_seeds), with how often its test passed a candidate: a closer look at one domain than the
    robustness table's 20 episodes a seed."""
    import numpy as np

    from assetbridge.digitnav.stats import interval_text, paired_difference

    runs = {
        s: {r["domain"]: r["methods"] for r in merged_runs(probe_path(s)) if (r["level"], r["split"]) == (level, split)}
        for s in stored_seeds()
    }
    lines = [
        f"# {', '.join(domains)} over stream seeds ({level}, {split})",
        "",
        f"Command: `python benchmarks/babyai_align_probe.py --domain-seeds {' '.join(domains)} --split {split} "
        f"--level {level}`, from the probe's stored rows (`--seed N --domains ...`). Each variant against the "
        "frozen policy on the same episodes, pooled over the seeds where it ran; 95% bootstrap resampling "
        "episodes. Accepted: the share of the test's decisions that acted with a candidate (untested variants: all).",
        "",
        "| domain | variant | seeds | episodes | SR frozen | SR variant | variant - frozen | accepted |",
        "|---|---|---|---|---|---|---|---|",
    ]
    summary: dict[str, Any] = {"level": level, "split": split, "rows": []}
    for domain in domains:
        names = sorted({v for r in runs.values() for v in r.get(domain, {})} - {"source"})
        for v in names:
            seeds = [s for s, r in runs.items() if v in r.get(domain, {})]
            ours = [e for s in seeds for e in as_episodes(runs[s][domain][v]["success"], str(s))]
            frozen = [e for s in seeds for e in as_episodes(runs[s][domain]["source"]["success"], str(s))]
            d = paired_difference(ours, frozen)
            decided = sum(runs[s][domain][v].get("decisions", 0) for s in seeds)
            passed = sum(runs[s][domain][v].get("accepted", 0) for s in seeds)
            share = f"{100 * passed / decided:.0f}%" if decided else "-"
            sr = [100 * float(np.mean([e["success"] for e in x])) for x in (frozen, ours)]
            lines.append(
                f"| {domain} | {v} | {', '.join(map(str, seeds))} | {len(ours)} | {sr[0]:.1f} | {sr[1]:.1f} "
                f"| {interval_text(d, True)} | {share} |"
            )
            summary["rows"].append({"domain": domain, "variant": v, "seeds": seeds, "difference": list(d)})
    return "\n".join(lines) + "\n", summary


def render(path: Path) -> str:
    import numpy as np

    rows = merged_runs(path)
    lines = [
        "# BabyAI-C alignment probe",
        "",
        "From `benchmarks/babyai_align_probe.py`: each domain's episodes paired with the frozen policy's (the "
        "count is in each section's title). SR in %; for the tested variants, in brackets, the share of "
        "decisions that accepted the alignment. The val rows chose our default; the test rows are the "
        "robustness tables of the BabyAI reports, run once with it.",
        "",
    ]
    fresh = [
        f"[{p.name}]({p.name})"
        for p in sorted(OUT.glob("babyai_robust_seeds*.md")) + sorted(OUT.glob("babyai_domain_seeds-*.md"))
    ]
    if fresh:
        lines += [f"These are seed 0's rows. Fresh seeds (`--seed N`), pooled: {', '.join(fresh)}.", ""]
    for level in sorted({r["level"] for r in rows}):
        for split in ("val", "test"):
            picked = [r for r in rows if r["level"] == level and r["split"] == split]
            if not picked:
                continue
            names = [
                n for n in ["ours", "ours-d8", "ours-entropy", *variants()] if all(n in r["methods"] for r in picked)
            ]
            count = len(picked[0]["methods"]["source"]["success"])
            lines += [
                f"## {level}, {split} ({count} episodes per domain)",
                "",
                "| domain | source | " + " | ".join(names) + " |",
                "|---|---|" + "---|" * len(names),
            ]
            pooled: dict[str, list[float]] = {n: [] for n in names}
            for r in sorted(picked, key=lambda r: r["domain"]):
                base = np.mean(r["methods"]["source"]["success"]) * 100
                cells = []
                for n in names:
                    m = r["methods"][n]
                    sr = np.mean(m["success"]) * 100
                    pooled[n].append(sr - base)
                    rate = f" ({100 * m['accepted'] / m['decisions']:.0f}%)" if m.get("decisions") else ""
                    cells.append(f"{sr:.0f}{rate}")
                lines.append(f"| {r['domain']} | {base:.0f} | " + " | ".join(cells) + " |")
            lines.append("| mean difference | | " + " | ".join(f"{np.mean(pooled[n]):+.1f}" for n in names) + " |")
            lines.append("")
            lines += _record(picked)
    lines += _judged(path)
    return "\n".join(lines)


RECORD = ("align-half-untested", "align-half+entropy")  # the default's alignment, used blindly and under its test


def _record(picked: list[dict[str, Any]]) -> list[str]:
    """The acceptance test's record per family: how often it accepted the half-way alignment, and whether
    that alignment helps when used unconditionally (the call the test should make)."""
    import numpy as np

    blind, tested = RECORD
    if not all(blind in r["methods"] and tested in r["methods"] for r in picked):
        return []
    lines = [
        "### The acceptance test's record (half-way alignment, entropy test)",
        "",
        "| domain | alignment used blindly: Δ SR | accepted | tested: Δ SR |",
        "|---|---|---|---|",
    ]
    for r in sorted(picked, key=lambda r: r["domain"]):
        base = np.mean(r["methods"]["source"]["success"]) * 100
        b, t = r["methods"][blind], r["methods"][tested]
        lines.append(
            f"| {r['domain']} | {np.mean(b['success']) * 100 - base:+.0f} | {100 * t['accepted'] / max(t['decisions'], 1):.0f}% "
            f"| {np.mean(t['success']) * 100 - base:+.0f} |"
        )
    return [*lines, ""]


def main() -> int:
    from assetbridge.babyai.report import write_companion

    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--split", default="val", choices=("val", "test"))
    parser.add_argument("--level", default="GoToLocal")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument(
        "--variants", nargs="*", default=None, help="of variants(), 'ours' (the default), 'ours-d8' and 'ours-entropy'"
    )
    parser.add_argument("--visits", type=int, default=VISITS)
    parser.add_argument(
        "--seed",
        type=int,
        default=0,
        help="fresh domains and episodes of the same families (rows to babyai_align_probe-seedN.jsonl; 0: the stored ones)",
    )
    parser.add_argument(
        "--robust-seeds",
        nargs="+",
        type=int,
        metavar="SEED",
        help="write the robustness table (test, ours) over these seeds, seed 0's rows included: reports/babyai_robust_seeds*.md",
    )
    parser.add_argument(
        "--domains", nargs="+", metavar="FAMILY-SEVERITY", help="only these domains (e.g. noise-4; default every one)"
    )
    parser.add_argument(
        "--domain-seeds",
        nargs="+",
        metavar="FAMILY-SEVERITY",
        help="these domains over every stored seed, each variant pooled: reports/babyai_domain_seeds-LEVEL-SPLIT.md",
    )
    parser.add_argument("--render", action="store_true")
    parser.add_argument("--judge", metavar="VARIANT", help="a variant against our default on val, paired")
    parser.add_argument("--null", metavar="VARIANT", help="the per-domain clause's trip rate under no difference")
    parser.add_argument("--against", default="ours", help="--judge and --null: the baseline (default ours)")
    args = parser.parse_args()
    if args.seed < 0:
        parser.error("--seed must be >= 0")
    path = probe_path(args.seed)
    if args.robust_seeds:
        missing = [str(probe_path(s)) for s in args.robust_seeds if not probe_path(s).exists()]
        if missing:
            parser.error(f"--robust-seeds: no rows at {', '.join(missing)} (run --split test --seed N first)")
        tested = [{r["level"] for r in merged_runs(probe_path(s)) if r["split"] == "test"} for s in args.robust_seeds]
        for level in sorted(set.intersection(*tested)):
            suffix = "" if level == "GoToLocal" else f"-{level.lower()}"
            out = OUT / f"babyai_robust_seeds{suffix}.md"
            text, summary = robust_seeds(level, args.robust_seeds)
            seeds = ", ".join(map(str, args.robust_seeds))
            intervals = {d: {"ours": v} for d, v in summary["differences"].items()}
            title = f"{level}: every family at severities 2 and 4, seeds {seeds} pooled"
            print(write_companion(out, text, summary, (intervals, title, "each domain pooled over the seeds")))
        return 0
    if args.domain_seeds:
        text, summary = domain_seeds(args.level, args.split, args.domain_seeds)
        print(write_companion(OUT / f"babyai_domain_seeds-{args.level.lower()}-{args.split}.md", text, summary))
        return 0
    if args.judge:
        print("\n".join(judged_line(j) for j in judge(path, args.judge, against=args.against)))
        return 0
    if args.null:
        per_level = paired_domains(path, args.null, against=args.against)
        count = sum(len(v) for v in per_level.values())
        print(
            f"{args.null}: {count} val domains on {', '.join(per_level)}; the clause fails from noise alone in "
            f"{100 * null_trip_rate(per_level):.0f}% of sign-flip draws"
        )
        return 0
    if not args.render:
        from assetbridge.babyai.shifts import FAMILIES

        known = {f"{f}-{s}" for f in FAMILIES if f != "clean" for s in SEVERITIES}
        if args.domains and not set(args.domains) <= known:
            parser.error(f"--domains: unknown {sorted(set(args.domains) - known)} (known: {', '.join(sorted(known))})")

        names = tuple(args.variants or variants())
        tasks = [
            (args.level, args.split, f, s, names, args.visits, args.seed)
            for f in FAMILIES
            if f != "clean"
            for s in SEVERITIES
            if not args.domains or f"{f}-{s}" in args.domains
        ]
        with worker_pool(args.workers) as pool, path.open("a") as f:
            for result in pool.imap_unordered(probe, tasks):
                f.write(json.dumps(result) + "\n")
                f.flush()
                print(result["domain"], f"{result['seconds']:.0f} s", flush=True)
    if args.seed:  # a fresh seed's rows are read by --robust-seeds; the probe's report is seed 0's
        print(f"wrote {path}; `--robust-seeds 0 {args.seed}` tables them beside seed 0's")
        return 0
    (OUT / "babyai_align_probe.md").write_text(render(path))
    print((OUT / "babyai_align_probe.md").read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

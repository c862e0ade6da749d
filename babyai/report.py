"""reports/babyai.md from a benchmark payload: the gate table, the main table, the sharing table, a plot."""

from __future__ import annotations

from collections import defaultdict
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from assetbridge.digitnav.methods import GATES, WINDOW
from assetbridge.digitnav.report import resumed_note, walked_in_turn
from assetbridge.digitnav.stats import (
    Main,
    Row,
    best_gate,
    gain_ratio,
    interval_text,
    paired_difference,
    success_interval,
)

from .protocol import METHODS, SPLITS, split_domains


def _mean(rows: list[Row], key: str) -> float:
    return sum(r[key] for r in rows) / max(len(rows), 1)


def choose_gate(results: list[Row]) -> float | None:
    """The gate with the best SR of the training-free labelled library on the val split."""
    return best_gate(results, GATES, lambda r: r["protocol"] == "labelled" and r["split"] == "val")


LEVEL_TEXT = {
    "GoToLocal": "one room (6 x 6 floor), a mission naming a colour and a type among 7 distractors",
    "GoToObjMazeS4R2": "four small rooms (2 x 2 floors) joined by closed doors, a mission naming the colour and type "
    "of one of two objects; the agent opens doors (toggle) and often starts out of sight of the target",
}
LEVEL_NOTES = {
    "GoToLocal": "The issue's level. The policy sees the current view and its last 4 actions, no more.",
    "GoToObjMazeS4R2": "The multi-room level: longer horizons, doors to open, the target mostly out of view at the "
    "start. Its policy has the same shape and memory as GoToLocal's (the last 4 actions).",
}


def _training(level: str) -> str:
    """What the shipped checkpoint's metadata says about its training."""
    from safetensors import safe_open

    from .train import checkpoint_path

    path = checkpoint_path(level)
    if not path.exists():
        return ""
    with safe_open(str(path), "np") as f:
        meta = f.metadata() or {}
    return (
        f"The shipped policy (`python -m assetbridge.babyai.train`, seeded) trained in {float(meta.get('seconds', 'nan')) / 60:.0f} min "
        f"on {meta.get('threads', 'one')} CPU thread(s) and scored {meta.get('clean_sr', '?')}% clean on 500 evaluation layouts; the phase kept by "
        f"validation SR: {meta.get('selected', '?')}."
    )


def _goals(
    results: list[Row],
    main: Main,
    config: dict[str, Any],
    clean_sr: float,
    seconds: float,
    path: Path,
    resumed: bool = False,
) -> list[str]:
    def verdict(ok: bool) -> str:
        return "met" if ok else "**NOT met**"

    out = []
    ours, source, tent = (main.get((m, "test"), []) for m in ("ours", "source", "tent"))
    if ours and source:
        d = paired_difference(ours, source)
        t = paired_difference(ours, tent) if tent else (float("nan"),) * 3
        want = GOAL_SR.get(config["level"], 8.0)
        ok = d[0] >= want and d[1] > 0 and t[1] > 0
        val_ours, val_source = main.get(("ours", "val")), main.get(("source", "val"))
        caveat = ""
        if val_ours and val_source:
            caveat = f" (val: {interval_text(paired_difference(val_ours, val_source), True)})"
        seeds = _companion(path, "babyai_seed_check")
        if seeds:
            caveat += f"; fresh seeds, Tent beside: [{seeds}]({seeds})"
        if spread := _companion(path, "babyai_tent_spread"):
            caveat += f"; the same rows under other CPUs' kernel paths: [{spread}]({spread})"
        out.append(
            f"- Unsupervised online adaptation, our default, on the test families: {interval_text(d, True)} SR against the frozen "
            f"policy and {interval_text(t, True)} against Tent (goal: at least +{want:.0f} and above Tent, intervals excluding "
            f"zero): {verdict(ok)}{caveat}."
        )
        out.append(_cost_goal(results, ours, source, verdict))
    out += _robustness_goals(config["level"], path)
    gate = choose_gate(results)
    for r in results:
        if r["kind"] != "shared" or r["split"] != "test" or (r["protocol"] == "labelled" and r["gate"] != gate):
            continue
        if r["protocol"] == "labelled" and main.get(("oracle-token_map", "test")):
            ratio = gain_ratio(r["rows"], main[("oracle-token_map", "test")], source)
            out.append(
                f"- Sharing, training-free, labelled library: {interval_text(paired_difference(r['rows'], source), True)} SR, "
                f"{interval_text(ratio, digits=2)} of the oracle's gain (goal: at least half, the gain's interval excluding zero): "
                f"{verdict(ratio[0] >= 0.5 and paired_difference(r['rows'], source)[1] > 0)}."
            )
        elif r["protocol"] == "unsupervised":
            d = paired_difference(r["rows"], source)
            seeds = _companion(path, "babyai_seed_check")
            out.append(
                f"- Sharing from a library built by unsupervised agents on other layouts (a fresh agent that only bridges): "
                f"{interval_text(d, True)} SR (goal: at least +5, the interval excluding zero): {verdict(d[0] >= 5 and d[1] > 0)}"
                + (f" (fresh seeds: [{seeds}]({seeds}))." if seeds else ".")
            )
    fleet = next((r for r in results if r["kind"] == "fleet"), None)
    if fleet is not None:
        d = paired_difference(fleet["fleet"], fleet["alone"])
        seeds = _companion(path, "babyai_fleet_check")
        out.append(
            f"- A fleet sharing one library on a live server against each robot alone: {interval_text(d, True)} SR, paired "
            f"(goal: at least as well as alone): "
            f"{verdict(d[0] >= 0)}" + (f" (fresh seeds and val: [{seeds}]({seeds}))." if seeds else ".")
        )
    out.append(
        f"- The frozen policy clean: {clean_sr:.1f}% on {config['level']} (goal: at least 85%): {verdict(clean_sr >= 85)}."
    )
    out.append(
        f"- This run took {seconds / 60:.1f} min (goal: at most 60 min on 2 cores, resumable): {verdict(seconds <= 3600)}."
        if not resumed
        else f"- Run time (goal: at most 60 min on 2 cores, resumable): not measured by this invocation, which "
        f"resumed from the cache ({seconds / 60:.1f} min for what it ran)."
    )
    return out


GOAL_SR = {"GoToLocal": 15.0, "GoToObjMazeS4R2": 8.0}  # issue: our default's SR gain on the test families


def _cost_goal(results: list[Row], ours: list[Row], source: list[Row], verdict: Callable[[bool], str]) -> str:
    """The cost goal's line: from the in-turn walk (run_cost: both timed episode by episode side by side)
    where the run has one, else from the main rows (timed in different tasks, whatever the load was then)."""
    cost = next((r for r in results if r["kind"] == "cost" and r["split"] == "test"), None)
    if cost is None:
        plain_ms, ours_ms = _per_step(source), _per_step(ours)
        how = "on the same episodes (the main rows, timed in separate tasks)"
    else:
        plain_ms, ours_ms = _per_step(cost["source"]), _per_step(cost["ours"])

        per_episode = [sum(r["ms"] for r in cost[k]) / max(len(cost[k]), 1) for k in ("ours", "source")]
        timings = f"{per_episode[0]:.0f} against {per_episode[1]:.0f} ms per episode"
        how = walked_in_turn(cost, {"source": source, "ours": ours}, timings)
    return (
        f"- Cost: {ours_ms:.2f} ms per step for our default against {plain_ms:.2f} for the frozen policy's plain "
        f"forward {how}, {ours_ms / plain_ms:.2f}x (goal: at most 3x): {verdict(ours_ms <= 3 * plain_ms)}."
    )


def _per_step(rows: list[Row]) -> float:
    return sum(r["ms"] for r in rows) / max(sum(r["steps"] for r in rows), 1)


def robustness_rows(level: str, path: Path) -> list[dict[str, Any]]:
    """The alignment probe's test rows for `level` (benchmarks/babyai_align_probe.py --split test), one
    per domain, its methods merged over the probe's runs."""
    import json

    probe = path.parent / "babyai_align_probe.jsonl"
    if not probe.exists():
        return []
    merged: dict[str, dict[str, Any]] = {}
    for line in probe.read_text().splitlines():
        r = json.loads(line)
        if r["level"] == level and r["split"] == "test":
            merged.setdefault(r["domain"], {**r, "methods": {}})["methods"].update(r["methods"])
    return [r for r in merged.values() if "ours" in r["methods"]]


def _episodes(domain: str, success: list[bool]) -> list[Row]:
    """Probe outcomes as episode rows: each episode its own bootstrap cluster (its own layout)."""
    return [{"visit": f"{domain}/{i}", "episode": 0, "success": s} for i, s in enumerate(success)]


HARM = -3.0  # a domain is made worse when its paired SR difference is below this and its interval below zero


def made_worse(difference: Sequence[float]) -> bool:
    """Whether a paired difference (mean, low, high, ...) says the domain was made worse: the robustness bar."""
    return difference[0] < HARM and difference[2] < 0


def flagged_by_seed(flagged: dict[int, list[str]], pooled: list[str]) -> str:
    """The sentence under a table over seeds: what each seed alone made worse, and what the pooled episodes did."""
    return (
        "Made worse in one seed alone: "
        + "; ".join(f"seed {s}: {', '.join(f) if f else 'none'}" for s, f in flagged.items())
        + f". On the pooled episodes: {', '.join(pooled) if pooled else 'none'}."
    )


def _robustness_goals(level: str, path: Path) -> list[str]:
    rows = robustness_rows(level, path)
    if not rows:
        return []
    ours = [e for r in rows for e in _episodes(r["domain"], r["methods"]["ours"]["success"])]
    source = [e for r in rows for e in _episodes(r["domain"], r["methods"]["source"]["success"])]
    pooled = paired_difference(ours, source)
    harmed = []
    for r in rows:
        d = paired_difference(
            _episodes(r["domain"], r["methods"]["ours"]["success"]),
            _episodes(r["domain"], r["methods"]["source"]["success"]),
        )
        if made_worse(d):
            harmed.append(f"{r['domain']} {interval_text(d, True)}")
    verdict = "met" if pooled[0] >= 8 and not harmed else "**NOT met**"
    return [
        f"- Robustness over every shift family at severities 2 and 4 ({len(rows)} domains, test seeds): pooled "
        f"{interval_text(pooled, True)} SR; domains made worse with an interval excluding zero: "
        f"{', '.join(harmed) if harmed else 'none'} (goal: pooled at least +8 and none harmed): {verdict}.",
        *_robust_seeds_line(path),
        *_novel_goal(path),
    ]


def _robust_seeds_line(path: Path) -> list[str]:
    """The line of the same table over fresh seeds (benchmarks/babyai_align_probe.py --robust-seeds), if run."""
    companion = _companion_json(path, "babyai_robust_seeds")
    if companion is None:
        return []
    found, summary = companion
    met = summary["pooled"][0] >= 8 and not summary["made_worse"]
    harmed = [f"{d} {interval_text(summary['differences'][d], True)}" for d in summary["made_worse"]]
    return [
        f"- The same families over seeds {', '.join(map(str, summary['seeds']))}, each seed its own domains and "
        f"episodes ([{found}]({found})): pooled {interval_text(summary['pooled'], True)} SR over "
        f"{summary['pooled'][3]} paired episodes; domains made worse on the pooled episodes: "
        f"{', '.join(harmed) or 'none'} (the same bar): {'met' if met else '**NOT met**'}."
    ]


def _novel_goal(path: Path) -> list[str]:
    """The line of the companion check on shifts in no family (benchmarks/babyai_novel_shifts.py), if run."""
    companion = _companion_json(path, "babyai_novel_shifts")
    if companion is None:
        return []
    found, rows = companion[0], companion[1]["rows"]
    if "ours" not in rows:
        return []
    ours, source = rows["ours"], rows["source"]
    pooled = paired_difference(ours, source)
    harmed = []
    for shift in dict.fromkeys(r["domain"] for r in source):
        d = paired_difference([r for r in ours if r["domain"] == shift], [r for r in source if r["domain"] == shift])
        if made_worse(d):
            harmed.append(f"{shift} {interval_text(d, True)}")
    tent = f", Tent {interval_text(paired_difference(rows['tent'], source), True)}" if "tent" in rows else ""
    return [
        f"- Shifts in no family ({len({r['domain'] for r in source})} written through the public contract, each at "
        f"the severity where the frozen policy falls nearest 50%; [{found}]({found})): pooled "
        f"{interval_text(pooled, True)} SR{tent}; shifts made worse with an interval excluding zero: "
        f"{', '.join(harmed) if harmed else 'none'} (the families' bar: pooled at least +8 and none harmed): "
        f"{'met' if pooled[0] >= 8 and not harmed else '**NOT met**'}.",
        *_novel_seeds_line(path),
    ]


def _novel_seeds_line(path: Path) -> list[str]:
    """The line of the same check over several stream seeds (benchmarks/babyai_novel_seeds.py), if run."""
    companion = _companion_json(path, "babyai_novel_seeds")
    if companion is None or "ours" not in companion[1]["methods"]:
        return []
    found, summary = companion
    ours = summary["methods"]["ours"]
    met = ours["pooled"][0] >= 8 and not ours["made_worse"]
    tent = summary["methods"].get("tent")
    beside = (
        f" (Tent {interval_text(tent['pooled'], True)}, {len(tent['made_worse'])} shifts made worse)" if tent else ""
    )
    return [
        f"- The same shifts over stream seeds {', '.join(map(str, summary['seeds']))}, each seed its own severities "
        f"and episodes ([{found}]({found})): pooled {interval_text(ours['pooled'], True)} SR over "
        f"{ours['pooled'][3]} paired episodes{beside}; shifts made worse on the pooled episodes: "
        f"{', '.join(ours['made_worse']) or 'none'} (the same bar): {'met' if met else '**NOT met**'}."
    ]


def _robustness_table(level: str, path: Path) -> list[str]:
    rows = robustness_rows(level, path)
    if not rows:
        return []
    lines = [
        "",
        "## Robustness: every shift family at two severities",
        "",
        "Users' shifts are not chosen by a gate: every BabyAI-C family at severities 2 and 4, one domain each "
        "(its own seed), the frozen policy against our default on the same episodes "
        "(`benchmarks/babyai_align_probe.py --split test --variants ours`, run once with the settings chosen on "
        "the probe's val domains; per-domain intervals resample episodes).",
        "",
        "| domain | source SR | ours SR | Δ (paired) | episodes |",
        "|---|---|---|---|---|",
    ]
    for r in sorted(rows, key=lambda r: r["domain"]):
        o, s = r["methods"]["ours"]["success"], r["methods"]["source"]["success"]
        d = paired_difference(_episodes(r["domain"], o), _episodes(r["domain"], s))
        lines.append(
            f"| {r['domain']} | {100 * sum(s) / len(s):.0f} | {100 * sum(o) / len(o):.0f} | {interval_text(d, True)} | {len(s)} |"
        )
    return lines


def _companion(path: Path, name: str) -> str | None:
    """The file name of a companion report of this level's report (`name` + the level's suffix), if written."""
    suffix = path.stem.removeprefix("babyai").removesuffix("-quick")
    found = f"{name}{suffix}.md"
    return found if (path.parent / found).exists() else None


def _companion_json(path: Path, name: str) -> tuple[str, dict[str, Any]] | None:
    """A companion report's file name and the JSON written beside it, if both were written."""
    import json

    found = _companion(path, name)
    if found is None or not (path.parent / found).with_suffix(".json").exists():
        return None
    return found, json.loads((path.parent / found).with_suffix(".json").read_text())


def _splits_note(main: Main, config: dict[str, Any], path: Path) -> list[str]:
    """Where val and test disagree for an unsupervised method, say so: a gain on one split and one seed."""
    out = []
    for method in ("ours", "tent"):
        deltas = {}
        for split in SPLITS:
            rows, source = main.get((method, split)), main.get(("source", split))
            if rows and source:
                deltas[split] = paired_difference(rows, source)

        def side(d: Sequence[float]) -> int:  # which side of zero the interval lies on, 0 if it holds zero
            return 1 if d[1] > 0 else -1 if d[2] < 0 else 0

        if len(deltas) == 2 and (
            (deltas["val"][0] > 0) != (deltas["test"][0] > 0) or side(deltas["val"]) != side(deltas["test"])
        ):
            out.append(
                f"- **Val and test disagree** for {METHODS[method].split(':')[0]}: {interval_text(deltas['val'], True)} on val, "
                f"{interval_text(deltas['test'], True)} on test (seed {config['seed']}, one run). Nothing here was chosen on test, but "
                "a difference on one split that the other does not show is unconfirmed until a fresh seed repeats it"
                + (
                    f" (fresh seeds of ours: [{seeds}]({seeds}))."
                    if method == "ours" and (seeds := _companion(path, "babyai_seed_check"))
                    else "."
                )
            )
    return out


def write_report(payload: dict[str, Any], path: Path) -> None:
    results = payload["results"]
    config = payload["config"]
    main: Main = {(r["method"], r["split"]): r["rows"] for r in results if r["kind"] == "main"}
    clean: list[Row] = next((r["rows"] for r in results if r["kind"] == "clean"), [])
    clean_sr = _mean(clean, "success") * 100 if clean else float("nan")
    fits = [r for r in results if r["kind"] == "fit"]
    domains = split_domains(config["level"])
    probe = path.stem.replace("babyai", "babyai_gate_probe", 1).removesuffix("-quick")
    lines = [
        "# BabyAI-C: shared adaptation on an established benchmark",
        "",
        f"Level **{config['level']}** (BabyAI, Chevalier-Boisvert et al., ICLR 2019, via Farama's minigrid 3.2): "
        f"{LEVEL_TEXT.get(config['level'], 'a BabyAI level')}, a 7 x 7-tile egocentric RGB view (56 x 56 px). "
        "Every episode is a new layout (a new seed); every domain is a visual shift of the whole view.",
        "",
        f"Made by `{' '.join(['python -m assetbridge.babyai.bench', *payload.get('argv', [])])}` in "
        f"{payload['seconds'] / 60:.1f} min{resumed_note(payload)} ({config['domains_per_family']} domains per family, "
        f"{config['visits']} visits each, "
        f"{config['episodes_per_visit']} episodes per visit; 95% bootstrap intervals over visits; every method on the same episodes).",
        "",
        f"Clean SR of the frozen policy: **{clean_sr:.1f}** on {len(clean)} episodes. {_training(config['level'])}",
        "",
        "## Goals",
        "",
        *_goals(results, main, config, clean_sr, payload["seconds"], path, bool(resumed_note(payload))),
        "",
        "## How to read it",
        "",
        f"- **The level and the policy.** {LEVEL_NOTES.get(config['level'], '')}",
        "- **The expert.** The policy imitates a reactive expert (`assetbridge.babyai.expert`): the shortest path to "
        "the target when the target is in view, a fixed search that the last three actions decide when it is not. The "
        "BabyAI bot plans from its memory of the whole episode, which this policy (the view and its last 4 actions) "
        "cannot see: imitating it reached about 50% clean SR on GoToLocal. Training adds a per-tile loss on which view "
        "tiles hold the mission's target (from the grid, training only). SPL still uses the bot's path length.",
        f"- **Families were chosen by the gate alone** ([{probe}.md]({probe}.md): only the frozen policy "
        "and the oracles ran, on 90 episodes per candidate); the table under Gates recomputes the gate on this run's own "
        "episodes.",
        *_splits_note(main, config, path),
        "- **What was chosen on BabyAI, and where.** Our unsupervised default's settings (the alignment's strength, the "
        "test, the change threshold) were chosen on val domains only: every shift family at two severities with seeds "
        "of their own ([babyai_align_probe.md](babyai_align_probe.md), which also holds the acceptance test's record per "
        "family), and a val stream of five of them in turn; the sharing gate on the val split. The paper's settings, the "
        "fits' learning rates, the candidate gates and our earlier default are DigitNav-C's.",
        '- **Our default** (`make_agent("ours", BenchConfig())`, docs/method.md "Alignment and the acceptance test"): '
        "every 16 steps, and at once where a check every 8 steps finds the environment changed (every 8 steps until "
        "2026-12-25), it moves the window's patch-embedding moments half-way to the source's (a closed form, no "
        "gradient), scores that map, a bridge from its library of such maps and the identity by the prior test (the "
        "window's mean action entropy plus the KL of its mean decision from the frozen policy's on clean source "
        "steps; the mean entropy alone until 2026-12-25), and acts with the best only if it beats the identity; it "
        "shares the alignments it used. "
        "Alignment alone is the same map used on every step, untested; alignment + test is ours without the library.",
        "- **Labelled assets** are fitted on the expert's demonstrations of layouts no evaluation uses (seeds from "
        "`env.FIT_SEEDS` up) and shared only if they beat the frozen policy on held-out demonstrations.",
        "",
        "## Gates",
        "",
        "A family x severity passes if (a) the frozen policy's SR falls to 40-65% and (b) an oracle asset fitted on "
        f"labelled (expert) episodes of other layouts of the domain recovers at least half of the gap to clean ({clean_sr:.1f}).",
        "",
        "| split | family | source SR | oracle prompt SR | share | oracle token map SR | share | (a) | (b) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for split in SPLITS:
        src = main.get(("source", split), [])
        for family, severity in domains[split]:
            name = f"{family}-{severity}"

            def of(rows: list[Row], name: str = name) -> list[Row]:
                return [r for r in rows if r["domain"].rsplit("-", 1)[0] == name]

            s = _mean(of(src), "success") * 100
            gap = clean_sr - s
            cells, best = [], -1.0
            for kind in ("prompt", "token_map"):
                o = _mean(of(main.get((f"oracle-{kind}", split), [])), "success") * 100
                share = (o - s) / gap if gap > 0 else float("nan")
                best = max(best, share)
                cells += [f"{o:.1f}", f"{share:+.2f}"]
            lines.append(
                f"| {split} | {name} | {s:.1f} | {' | '.join(cells)} | {'yes' if 40 <= s <= 65 else 'NO'} | {'yes' if best >= 0.5 else 'NO'} |"
            )
    lines += [
        "",
        "## Main results",
        "",
        "| method | "
        + " | ".join(f"{s} SR | Δ vs source" for s in SPLITS)
        + " | SPL (test) | length (test) | ms/episode (test) | coverage % (test) | episodes (test) |",
        "|---|" + "---|---|" * len(SPLITS) + "---|---|---|---|---|",
    ]
    labels = {
        **METHODS,
        "oracle-prompt": "Oracle prompt per domain (labelled, knows the domain)",
        "oracle-token_map": "Oracle token map per domain",
    }
    if config.get("paper_steps", 50) != 50:  # the quick run's smoke test
        labels["idea-paper"] = f"IDEA, the paper's settings but {config['paper_steps']} AdamW steps (clip bridge)"
    for method, label in labels.items():
        cells = []
        for split in SPLITS:
            rows = main.get((method, split))
            if not rows:
                cells += ["-", "-"]
                continue
            cells.append(interval_text(success_interval(rows)))
            src = main.get(("source", split), [])
            cells.append("-" if method == "source" else interval_text(paired_difference(rows, src), signed=True))
        t = main.get((method, "test"), [])
        if not t:  # not run on this level
            lines.append(f"| {label} | " + " | ".join(cells + ["-"] * 4 + ["0"]) + " |")
            continue
        steps = max(sum(r["steps"] for r in t), 1)
        cells += [
            f"{100 * _mean(t, 'spl'):.1f}",
            f"{_mean(t, 'steps'):.1f}",
            f"{_mean(t, 'ms'):.0f}",
            f"{100 * sum(r['covered'] for r in t) / steps:.0f}",
            str(len(t)),
        ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    gate = choose_gate(results)
    lines += [
        "",
        (
            f"The paper's IDEA walks {config['costly_visits']} visit(s) per domain ({config.get('paper_steps', 50)} AdamW steps "
            "on every uncovered step); "
            "its differences are paired on those episodes only."
            if config.get("costly_visits", 1)
            else "The paper's IDEA is not run on this level (protocol.LEVEL_RUN: 50 AdamW steps on every uncovered step "
            "would take hours on 2 cores at this episode length); see the GoToLocal report."
        ),
        "",
        "## Sharing, training-free",
        "",
        f"Labelled: a fresh agent that never optimises bridges from a token-map library (window {WINDOW}, abstention gate "
        f"chosen on val: **{gate}**) of assets fitted on the expert's episodes of other layouts of the split's domains "
        "(shared only if they beat the frozen policy on held-out episodes). Labelled + online: the same library with our "
        "earlier default's online adaptation on (it optimises and adds where the library does not cover its window). "
        "Unsupervised: the input-map library that our default built on other episodes of the split (the alignments it "
        "used, addressed by the input moments of their windows), bridged by a fresh agent that aligns nothing itself.",
        "",
        "| split | library | SR | Δ vs source | share of the oracle's gain |",
        "|---|---|---|---|---|",
    ]
    for r in results:
        if r["kind"] != "shared" or r["gate"] != gate and r["protocol"] == "labelled":
            continue
        src = main.get(("source", r["split"]), [])
        oracle = main.get(("oracle-token_map", r["split"]), [])
        ratio = gain_ratio(r["rows"], oracle, src) if oracle else (float("nan"),) * 3
        lines.append(
            f"| {r['split']} | {r['protocol']} | {interval_text(success_interval(r['rows']))} | "
            f"{interval_text(paired_difference(r['rows'], src), signed=True)} | {interval_text(ratio, digits=2)} |"
        )
    lines += _robustness_table(config["level"], path)
    fleet = next((r for r in results if r["kind"] == "fleet"), None)
    if fleet is not None:

        def opt(rows: list[Row]) -> int:
            return sum(r["optimised"] for r in rows)

        def pd(a: str, b: str) -> str:
            return interval_text(paired_difference(fleet[a], fleet[b]), signed=True)

        lines += [
            "",
            "## Fleet: one shared library on a live server vs each agent alone",
            "",
            f"{fleet['agents']} agents with our default take the {fleet['split']} stream's visits in turn, sharing one library "
            "over HTTP (a real server on loopback); the same agents, each with its own library, walk the same episodes.",
            "",
            "| who | SR | Δ (paired) | optimisation steps | episodes |",
            "|---|---|---|---|---|",
            f"| fleet (shared library) | {interval_text(success_interval(fleet['fleet']))} | {pd('fleet', 'alone')} vs alone "
            f"| {opt(fleet['fleet'])} | {len(fleet['fleet'])} |",
            f"| each alone | {interval_text(success_interval(fleet['alone']))} | - | {opt(fleet['alone'])} | {len(fleet['alone'])} |",
            f"| late joiner (fleet's library, size {fleet['library_size']}) | {interval_text(success_interval(fleet['late']))} | "
            f"{pd('late', 'fresh')} vs fresh | {opt(fleet['late'])} | {len(fleet['late'])} |",
            f"| fresh agent, same episodes | {interval_text(success_interval(fleet['fresh']))} | {pd('fresh', 'late_source')} vs source "
            f"| {opt(fleet['fresh'])} | {len(fleet['fresh'])} |",
            f"| frozen policy, same episodes | {interval_text(success_interval(fleet['late_source']))} | - | 0 | {len(fleet['late_source'])} |",
        ]
        seeds = _companion(path, "babyai_fleet_check")
        if seeds:
            lines += ["", f"The same comparison on fresh seeds' streams, val and test: [{seeds}]({seeds})."]
    lines += [
        "",
        "## Per family (SR)",
        "",
        "| method | " + " | ".join(f"{f}-{s}" for sp in SPLITS for f, s in domains[sp]) + " |",
    ]
    lines.append("|---|" + "---|" * sum(len(domains[s]) for s in SPLITS))
    for method, label in labels.items():
        cells = []
        for split in SPLITS:
            rows = main.get((method, split), [])
            by = defaultdict(list)
            for r in rows:
                by[r["domain"].rsplit("-", 1)[0]].append(r["success"])
            cells += [
                f"{100 * sum(by[f'{f}-{s}']) / len(by[f'{f}-{s}']):.1f}" if by[f"{f}-{s}"] else "-"
                for f, s in domains[split]
            ]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    lines += [
        "",
        "## Labelled fits",
        "",
        "| split | domain | asset | held-out accuracy (frozen -> fitted) | shared |",
        "|---|---|---|---|---|",
    ]
    for f in fits:
        h, shared = f["heldout"], "yes" if f["shareable"] else "no"
        lines.append(
            f"| {f['split']} | {f['domain']} | {f['asset']} | {h['plain_accuracy']:.3f} -> {h['accuracy']:.3f} | {shared} |"
        )
    path.write_text("\n".join(lines) + "\n")
    _plot(main, path.with_name(path.stem + "_sr_difference.png"))


def _plot(main: Main, out: Path) -> None:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    methods = [m for m in ("tent", "idea-paper", "ours", "oracle-prompt", "oracle-token_map") if (m, "test") in main]
    fig, ax = plt.subplots(figsize=(7, 3.2))
    for i, split in enumerate(SPLITS):
        src = main.get(("source", split), [])
        diffs = [paired_difference(main[(m, split)], src) if (m, split) in main else (0, 0, 0, 0) for m in methods]
        xs = [j + 0.35 * i for j in range(len(methods))]
        ax.bar(xs, [d[0] for d in diffs], width=0.35, label=split)
        ax.errorbar(
            xs,
            [d[0] for d in diffs],
            yerr=[[d[0] - d[1] for d in diffs], [d[2] - d[0] for d in diffs]],
            fmt="none",
            ecolor="k",
        )
    ax.axhline(0, color="k", lw=0.8)
    ax.set_xticks([j + 0.175 for j in range(len(methods))], methods, rotation=15)
    ax.set_ylabel("SR - source SR (paired, 95%)")
    ax.legend()
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def forest_plot(intervals: dict[str, dict[str, Sequence[float]]], out: Path, title: str) -> None:
    """A forest plot of paired differences (mean, low, high, ...) against the frozen policy: a row per
    domain or shift (`intervals` maps it to {method: difference}), one marker per method, 95% bars, the
    zero line and the robustness bar (HARM); a difference made_worse is drawn in red."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:  # pragma: no cover
        return
    labels = list(intervals)
    methods = list(dict.fromkeys(m for per in intervals.values() for m in per))
    fig, ax = plt.subplots(figsize=(7, 0.9 + 0.32 * len(labels) * max(1, len(methods)) ** 0.5))
    step = 0.6 / max(1, len(methods))
    for j, method in enumerate(methods):
        ys, means, lows, highs, red = [], [], [], [], []
        for i, label in enumerate(labels):
            d = intervals[label].get(method)
            if d is None:
                continue
            ys.append(len(labels) - 1 - i + 0.3 - step * (j + 0.5))
            means.append(d[0])
            lows.append(d[0] - d[1])
            highs.append(d[2] - d[0])
            red.append(made_worse(d))
        colour = ["C0", "C1", "C2", "C4", "C5", "C6"][j % 6]  # C3 is red, kept for what was made worse
        bars = ax.errorbar(means, ys, xerr=[lows, highs], fmt="o", ms=4, capsize=2, color=colour, label=method)
        bad = [k for k, r in enumerate(red) if r]
        if bad:
            ax.plot([means[k] for k in bad], [ys[k] for k in bad], "o", ms=7, mfc="none", mec="red", mew=1.5)
        bars.lines[0].set_zorder(3)
    ax.axvline(0, color="k", lw=0.8)
    ax.axvline(HARM, color="red", lw=0.8, ls="--", label=f"made worse below {HARM:+.0f} (circled)")
    ax.set_yticks(range(len(labels)), labels[::-1])
    ax.set_xlabel("SR difference against the frozen policy (paired, 95%)")
    ax.set_title(title, fontsize=10)
    ax.legend(fontsize=8, loc="best")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def write_companion(
    out: Path,
    text: str,
    summary: dict[str, Any],
    plot: tuple[dict[str, dict[str, Sequence[float]]], str, str] | None = None,
) -> str:
    """Write a companion check's report (`out`, Markdown) and its JSON summary beside it; with `plot`
    (the forest plot's intervals, title and caption) also its figure (`out` as .png), linked at the end of
    the text. Returns the text written."""
    import json

    if plot is not None:
        intervals, title, caption = plot
        forest_plot(intervals, out.with_suffix(".png"), title)
        text += f"\n![{caption}]({out.with_suffix('.png').name})\n"
    out.write_text(text)
    out.with_suffix(".json").write_text(json.dumps(summary, indent=1))
    return text

"""reports/digitnav.md and its plots from one DigitNav-C v2 run (bench.main's digitnav.json)."""

from __future__ import annotations

import platform
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from .methods import MAIN_METHODS, method
from .stats import (
    Main,
    Row,
    difference_text,
    gain_ratio,
    interval_text,
    paired_difference,
    success_interval,
    summarise_rows,
)
from .world import SPLITS

Shared = dict[tuple[str, str, float | None], Row]  # (protocol, split, gate): a sharing run


def _sr(rows: list[Row]) -> str:
    return interval_text(success_interval(rows))


def _headline(rows: list[Row]) -> list[Row]:
    return [r for r in rows if not r.get("control")]


def resumed_note(data: dict[str, Any]) -> str:
    """', for the N tasks this invocation ran; it resumed M ...' when a run took tasks from its cache, else ''."""
    tasks = data.get("tasks") or {}
    if not tasks.get("cached"):
        return ""
    return (
        f", for the {tasks['ran']} tasks this invocation ran; it resumed {tasks['cached']} tasks finished by an "
        "earlier invocation (interrupted, or run before these tasks were added), whose time is not counted"
    )


def write_report(out: Path, data: dict[str, Any]) -> Path:

    out.mkdir(parents=True, exist_ok=True)
    results, gate = data["results"], data["gate"]
    main: Main = {(r["method"], r["split"]): _headline(r["rows"]) for r in results if r["kind"] == "main"}
    control = {
        (r["method"], r["split"]): [x for x in r["rows"] if x.get("control")] for r in results if r["kind"] == "main"
    }
    shared: Shared = {(r["protocol"], r["split"], r["gate"]): r for r in results if r["kind"] == "shared"}
    fits = [r for r in results if r["kind"] == "fit"]
    clean = next(r for r in results if r["kind"] == "clean")["rows"]
    clean_sr = 100 * np.mean([r["success"] for r in clean])
    cfg = data["config"]
    st = cfg["stream"]
    lines = [
        "# DigitNav-C v2 results",
        "",
        f"Command: `python -m assetbridge.digitnav.bench {' '.join(data['argv'])}`".rstrip()
        + f" ({data['seconds'] / 60:.1f} min on {platform.machine()}, 2 CPU cores{resumed_note(data)}). Stream seed {cfg['seed']}: each split has "
        f"{st['domains_per_family']} domains per corruption family, each visited {st['visits']} times with a new house, "
        f"{st['episodes_per_visit']} episodes per visit. The costly paper-family methods (50 AdamW steps per uncovered step) "
        f"walk the first {cfg['costly_visits']} rounds only, and every comparison with them is paired on those episodes.",
        "Shared labelled assets, the oracles and our earlier default use token-map assets (docs/method.md); our "
        'default aligns the image tokens and shares input-map assets (docs/method.md, "Alignment and the acceptance '
        "test\"); the paper-family methods keep the paper's prompts. Disclosure: the families were chosen by their "
        "gate alone ([digitnav_gate_probe.md](digitnav_gate_probe.md): only the frozen policy and the oracle run, on "
        "the split each family then joined, test_unseen included, since the gate is part of the benchmark's "
        "definition). Our default's settings are the client's (`client.UNSUPERVISED`, chosen on BabyAI-C's val "
        "domains) and were not tuned here. It replaced the earlier default (entropy+KL, whose settings were fixed on "
        "the previous val families brightness-5, dead_pixels-5, blur-5 and salt_pepper-5) by a rule written before "
        "the fresh seeds ran: switch if, pooled over the val splits of stream seeds 1 and 2, it is at least as good "
        "as the earlier default and its gain over the frozen policy excludes zero "
        "([digitnav_unsup_seed_check.md](digitnav_unsup_seed_check.md)); this run's seed-0 rows, test included, "
        "were visible when the rule was written. The token-map fit's learning rate was set on blur-5. "
        "ms/episode: rows resumed from an earlier invocation keep that invocation's timings (another machine, "
        "possibly), and rows timed before 2026-12-25 include the flip audit's forward of the frozen policy on "
        "every on-path step (about one plain forward a step), which later rows leave out; the cost finding "
        "walks the frozen policy and our default in turn on the test episodes, the audit left out.",
        "Intervals: 95% bootstrap over environment visits (episodes of a visit resampled together); differences are "
        "paired on identical episodes. SR success %, SPL, NE navigation error (hops), OSR oracle success, TL moves.",
        f"Frozen policy on clean houses of the unseen pool: SR {clean_sr:.1f} ({len(clean)} episodes).",
        f"Abstention gate of the labelled sharing, chosen on the val splits: **{gate}** (candidates "
        f"{', '.join(map(str, _gates(shared)))}). A val-only sweep of six variants of the earlier default "
        "([digitnav_sweep.md](digitnav_sweep.md), `python benchmarks/digitnav_sweep.py`) found none that resolves from "
        "another. The sharing result on a fresh stream seed: [digitnav_seed_check.md](digitnav_seed_check.md).",
        "",
        "## Findings",
        "",
    ]
    lines += _findings(
        main,
        shared,
        gate,
        fits,
        next((r for r in results if r["kind"] == "fleet"), None),
        next((r for r in results if r["kind"] == "cost"), None),
    )
    lines += ["", "## What changed from v1, and why", ""]
    lines += [
        "- **Observations shaped like DUET's.** v1 fused 3-6 candidate tokens; statistics over so few rows could not "
        "address an environment. v2 shows a panorama of 14 views per node (navigable neighbours and distractor views) "
        "plus one token per visited graph node, so a step carries 15-19 visual tokens of one kind; the instruction is "
        "encoded separately and cross-attended in each of 4 fusion layers (C = 64). The statistics pool every visual "
        "row and exclude STOP, declared through the adapter.",
        "- **The policy is an ordinary nn.Module wrapped by HookedPolicy**, as a user wraps DUET (docs/duet.md).",
        "- **Shifts act on the whole environment**: every image of a house through one domain; severities set so the "
        "frozen policy loses SR (the gate table); pixel_shift stays as a control outside the headline.",
        "- **Only gated families in the headline.** On this policy no pixel-level family passes both gates "
        "([digitnav_gate_probe.md](digitnav_gate_probe.md)): intensity shifts are absorbed by the encoder's LayerNorm "
        "and blur or noise destroy what no asset restores. The headline families are feature-level (camera, "
        "crosstalk, sensor: fixed maps of the visual tokens, as another camera behind a frozen backbone would give); "
        "one family per split, 4 domains each, so every family has 24 visits.",
        "- **A new house on every visit** of a domain, so reuse is transfer between houses, never memorising one.",
        "- **Statistics**: every method on identical episodes; 95% bootstrap intervals over visits; paired differences.",
        "- **Windows, abstention, a neutral start, labelled assets and token-map assets** in the client "
        "(docs/method.md), each measured below; the paper's IDEA runs unchanged beside them.",
    ]
    lines += ["", "## Gates (every headline family x severity)", ""]
    lines += [
        "A family x severity passes if (a) the frozen policy's SR falls to 40-65% and (b) the oracle asset (fitted on "
        "labelled episodes of other houses of the domain) recovers at least half of the gap to clean.",
        "",
        "| split | domain | source SR | oracle token map SR | share of the gap recovered | (a) | (b) "
        "| oracle prompt SR | prompt's share of the gap |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for split in SPLITS:
        src, orc = main.get(("source", split), []), main.get(("oracle", split), [])
        orp = main.get(("oracle-prompt", split), [])
        for family in sorted({r["family"] for r in src}):
            s = 100 * np.mean([r["success"] for r in src if r["family"] == family])
            o = 100 * np.mean([r["success"] for r in orc if r["family"] == family])
            op = 100 * np.mean([r["success"] for r in orp if r["family"] == family]) if orp else float("nan")
            share = (o - s) / max(clean_sr - s, 1e-9)
            share_p = (op - s) / max(clean_sr - s, 1e-9)
            lines.append(
                f"| {split} | {family} | {s:.1f} | {o:.1f} | {share:.2f} | {'yes' if 40 <= s <= 65 else 'NO'} | "
                f"{'yes' if share >= 0.5 else 'NO'} | {op:.1f} | {share_p:.2f} |"
            )
    lines += ["", "## Main results", ""]
    lines += [
        "| method | " + " | ".join(f"{s} SR | Δ vs source" for s in SPLITS) + " | SPL (test) | NE (test) | OSR (test) "
        "| TL (test) | ms/episode (test) | coverage % (test) | episodes (test) |",
        "|" + "---|" * (1 + 2 * len(SPLITS) + 7),
    ]
    for name in (*MAIN_METHODS, "oracle-prompt", "oracle"):
        if (name, "test_unseen") not in main:
            continue
        cells = []
        for split in SPLITS:
            rows = main[(name, split)]
            cells += [_sr(rows), "-" if name == "source" else difference_text(rows, main[("source", split)])]
        t = summarise_rows(main[(name, "test_unseen")])
        label = _label(name)
        lines.append(
            f"| {label} | "
            + " | ".join(cells)
            + f" | {t['SPL']:.1f} | {t['NE']:.2f} | {t['OSR']:.1f} | {t['TL']:.2f} | "
            f"{t['ms']:.0f} | {t['coverage']:.0f} | {t['episodes']} |"
        )
    lines += [
        "",
        "Ours against Tent, paired: "
        + ", ".join(f"{s} {difference_text(main[('ours', s)], main[('tent', s)])}" for s in SPLITS)
        + ".",
    ]
    lines += ["", "## Sharing, training-free (a fresh agent that never optimises)", ""]
    lines += [
        "| protocol | split | SR | Δ vs source | share of the oracle's gain |",
        "|---|---|---|---|---|",
    ]
    for protocol in ("labelled", "leave-one-out", "unsupervised library"):
        for split in SPLITS:
            g = (
                gate
                if protocol != "unsupervised library"
                else next((k[2] for k in shared if k[0] == protocol and k[1] == split), None)
            )
            r = shared.get((protocol, split, g))
            if r is None:
                continue
            rows = _headline(r["rows"])
            ratio = "-"
            if protocol == "labelled":
                q, lo, hi = gain_ratio(rows, main[("oracle", split)], main[("source", split)])
                ratio = f"{q:.2f} [{lo:.2f}, {hi:.2f}]"
            lines.append(
                f"| {_protocol_label(protocol)} | {split} | {_sr(rows)} | {difference_text(rows, main[('source', split)])} | {ratio} |"
            )
    lines += ["", "Gate selection (val splits only; labelled and leave-one-out libraries pooled):", ""]
    lines += [
        "| gate | " + " | ".join(f"{s} full Δ | {s} leave-one-out Δ" for s in SPLITS) + " |",
        "|---|" + "---|" * 6,
    ]
    for g in _gates(shared):
        cells = []
        for split in SPLITS:
            for p in ("labelled", "leave-one-out"):
                r = shared.get((p, split, g))
                cells.append(difference_text(_headline(r["rows"]), main[("source", split)]) if r else "-")
        lines.append(f"| {g} | " + " | ".join(cells) + " |")
    fleet = next((r for r in results if r["kind"] == "fleet"), None)
    if fleet is not None:
        lines += ["", f"## Fleet: {fleet['agents']} agents sharing one library on a live server ({fleet['split']})", ""]
        lines += _fleet(fleet)
    lines += ["", "## Per family (SR, test unseen)", ""]
    lines += _per_family(main, shared, gate)
    lines += ["", "## Control: pixel_shift (not prompt-addressable; outside every average above)", ""]
    lines += ["| method | SR | Δ vs source |", "|---|---|---|"]
    for name in MAIN_METHODS:
        rows = control.get((name, "test_unseen"), [])
        if rows:
            lines.append(
                f"| {method(name).label} | {_sr(rows)} | {difference_text(rows, control[('source', 'test_unseen')])} |"
            )
    lines += ["", "## Flip audit (on-path steps, against the frozen policy's choice)", ""]
    lines += ["| method | split | wrong -> right | right -> wrong |", "|---|---|---|---|"]
    for (name, split), rows in sorted(main.items()):
        audit = [a for r in rows for a in r.get("audit", [])]
        if audit and name not in ("source", "oracle", "oracle-prompt"):
            fixed = sum(1 for _k, agent, ref in audit if agent and not ref)
            broken = sum(1 for _k, agent, ref in audit if ref and not agent)
            lines.append(f"| {method(name).label} | {split} | {fixed} | {broken} |")
    grad: list[Row] = next((r["rows"] for r in results if r["kind"] == "gradient"), [])
    lines += ["", "## Gradient check (val_unseen, at the neutral prompt)", ""]
    if not grad:
        lines.append(
            "No visit of this run holds a full window of 8 expert steps (a --quick run's visits are too short)."
        )
    else:
        lines += [
            "Cosine between each unsupervised objective's gradient and the supervised cross-entropy's, per window of 8 "
            "expert steps.",
            "",
            "| objective | mean cosine | share of windows > 0 | windows |",
            "|---|---|---|---|",
        ]
        for obj in ("discrepancy", "entropy-kl"):
            c = [g["cosine"] for g in grad if g["objective"] == obj]
            lines.append(f"| {obj} | {np.mean(c):+.3f} | {np.mean(np.array(c) > 0):.2f} | {len(c)} |")
    lines += ["", "## Labelled assets", ""]
    lines += [
        "Fitted on 60 labelled episodes of 6 houses per domain, checked on 2 further houses; only token maps that "
        "beat the unprompted policy there enter the shared libraries.",
        "",
        "| kind | split | domain | held-out step accuracy (with asset / plain) | shareable | fit s |",
        "|---|---|---|---|---|---|",
    ]
    for f in sorted(fits, key=lambda f: (f.get("asset", "prompt"), SPLITS.index(f["split"]), f["domain"])):
        h = f["heldout"]
        lines.append(
            f"| {f.get('asset', 'prompt')} | {f['split']} | {f['domain']} | {h['accuracy']:.3f} / {h['plain_accuracy']:.3f} | "
            f"{'yes' if f['shareable'] else 'no'} | {f['seconds']:.0f} |"
        )
    plot = _plot(out, main, shared, gate)
    lines += ["", f"![SR difference against the frozen policy]({plot.name})", ""]
    path = out / "digitnav.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _label(name: str) -> str:
    extra = {
        "oracle": "Oracle token map per domain (labelled, knows the domain)",
        "oracle-prompt": "Oracle prompt per domain (the paper's asset; labelled, knows the domain)",
    }
    return extra.get(name) or method(name).label


def _gates(shared: Shared) -> list[float | None]:
    return sorted({k[2] for k in shared if k[0] == "labelled"}, key=lambda g: (g is None, g or 0))


def _protocol_label(p: str) -> str:
    return {
        "labelled": "library of labelled assets (other houses of these domains) + neutral asset",
        "leave-one-out": "the same, leaving the test family's assets out",
        "unsupervised library": "library our default built without labels on other houses",
    }[p]


def _findings(
    main: Main,
    shared: Shared,
    gate: float | None,
    fits: list[Row],
    fleet: Row | None = None,
    cost: Row | None = None,
) -> list[str]:
    out: list[str] = []
    test = "test_unseen"
    if ("ours", test) in main:
        d = paired_difference(main[("ours", test)], main[("source", test)])
        t = paired_difference(main[("ours", test)], main[("tent", test)])
        out.append(
            f"- Unsupervised online, our default on test_unseen: {d[0]:+.1f} SR [{d[1]:+.1f}, {d[2]:+.1f}] against the frozen "
            f"policy and {t[0]:+.1f} [{t[1]:+.1f}, {t[2]:+.1f}] against Tent (goal: at least +4 and above Tent, interval "
            f"excluding zero): {'met' if d[1] > 0 and d[0] >= 4 and t[1] > 0 else 'NOT met'} on this stream seed "
            "(fresh seeds: [digitnav_unsup_seed_check.md](digitnav_unsup_seed_check.md))."
        )

    def against_source(short: dict[str, str]) -> list[str]:
        return [f"{label} {difference_text(main[(n, test)], main[('source', test)])}" for n, label in short.items()
                if (n, test) in main]  # fmt: skip

    parts = against_source(PART_SHORT)
    if parts:
        out.append(
            f"- Our default's parts and the earlier default on test_unseen, against the frozen policy: {'; '.join(parts)}. "
            "A per-channel alignment undoes only part of these shifts: they mix the token's channels "
            "([digitnav_align.md](digitnav_align.md) measures the share of each shift it removes)."
        )
    ablation = against_source(ABLATION_SHORT)
    if len(ablation) > 1:
        paired = paired_difference(main[("idea", test)], main[("source", test)])[3]
        out.append(
            "- The paper's layer-weight ablation (IDEA with the exact bridge, its layer weights varied) on test_unseen "
            f"against the frozen policy: {'; '.join(ablation)} ({paired} paired episodes)."
        )
    for name in ("idea", "idea-paper"):
        if (name, test) in main:
            d = paired_difference(main[(name, test)], main[("source", test)])
            out.append(
                f"- {method(name).label} on test_unseen: {d[0]:+.1f} SR [{d[1]:+.1f}, {d[2]:+.1f}] ({d[3]} paired episodes)."
            )
    r = shared.get(("labelled", test, gate))
    if r is not None:
        rows = _headline(r["rows"])
        q = gain_ratio(rows, main[("oracle", test)], main[("source", test)])
        d = paired_difference(rows, main[("source", test)])
        out.append(
            f"- Sharing, training-free: a fresh agent bridging from the labelled library gains {d[0]:+.1f} SR "
            f"[{d[1]:+.1f}, {d[2]:+.1f}] and recovers {q[0]:.2f} [{q[1]:.2f}, {q[2]:.2f}] of the oracle's gain "
            f"(goal: at least 0.80, lower end above 0.5): {'met' if q[0] >= 0.8 and q[1] > 0.5 else 'NOT met'}."
        )
    r = shared.get(("leave-one-out", test, gate))
    if r is not None:
        d = paired_difference(_headline(r["rows"]), main[("source", test)])
        out.append(
            f"- Leave-one-domain-out: {d[0]:+.1f} SR [{d[1]:+.1f}, {d[2]:+.1f}] against the source (goal: lose at most 1 "
            f"point): {'met' if d[0] >= -1 else 'NOT met'}."
        )
    r = next((v for k, v in shared.items() if k[0] == "unsupervised library" and k[1] == test), None)
    if r is not None:
        d = paired_difference(_headline(r["rows"]), main[("source", test)])
        out.append(
            f"- From a library built by unsupervised agents on other houses ({r['library_size']} assets, "
            + (
                f"{r['builder_optimised']} optimisations to build it"
                if r["builder_optimised"]
                else "alignments, no optimisation"
            )
            + f"): {d[0]:+.1f} SR [{d[1]:+.1f}, {d[2]:+.1f}] (goal: +3): "
            f"{'met' if d[0] >= 3 and d[1] > 0 else 'NOT met'}."
        )
    if fleet is not None:
        d = paired_difference(fleet["fleet"], fleet["alone"])
        out.append(
            f"- A fleet of {fleet['agents']} sharing one library on a live server against each robot alone: "
            f"{interval_text(d, signed=True)} SR, paired (goal: at least as well as alone): "
            f"{'met' if d[0] >= 0 else 'NOT met'}."
        )
    if ("ours", test) in main:
        out.append(cost_line(main[("source", test)], main[("ours", test)], cost))
    shared_fits = sum(f["shareable"] for f in fits)
    out.append(
        f"- {shared_fits} of {len(fits)} labelled assets beat the unprompted policy on held-out houses and were shared."
    )
    return out


def outcome(row: Row) -> tuple[Any, ...]:
    """What must repeat for an episode to be the same walk: where it was, whether it succeeded, its length."""
    return row["visit"], row["episode"], row["success"], row["steps"]


def outcomes(rows: list[Row]) -> list[tuple[Any, ...]]:
    return [outcome(r) for r in rows]


def walked_in_turn(walked: dict[str, list[Row]], main: dict[str, list[Row]], timings: str) -> str:
    """How a cost line was measured when the frozen policy and our default were walked in turn (both
    benchmarks' run_cost), with its check that every walked episode repeats the main rows' outcome."""
    same = all(outcomes(walked[k]) == outcomes(main[k]) for k in ("source", "ours"))
    return (
        "on the test episodes, the two walked in turn, episode by episode, so that both are timed under the same "
        f"load ({timings}; "
        + (
            "every episode's outcome repeats the main rows')"
            if same
            else "**the outcomes differ from the main rows'**: one of the two is not this code's)"
        )
    )


def cost_line(source: list[Row], ours: list[Row], cost: Row | None) -> str:
    """The cost goal's line: from the in-turn walk (bench.run_cost: the frozen policy and our default timed
    episode by episode side by side, the audit's reference forwards left out) where the run has one, else
    from the main rows (timed in separate tasks)."""
    if cost is None:
        ratio = np.mean([r["ms"] for r in ours]) / max(np.mean([r["ms"] for r in source]), 1e-9)
        how = "on the same episodes (the main rows, timed in separate tasks)"
    else:
        walked = {k: _headline(cost[k]) for k in ("source", "ours")}
        per_episode = {k: float(np.mean([r["ms"] for r in rows])) for k, rows in walked.items()}
        ratio = per_episode["ours"] / max(per_episode["source"], 1e-9)

        how = walked_in_turn(
            walked,
            {"source": source, "ours": ours},
            f"{per_episode['ours']:.1f} against {per_episode['source']:.1f} ms",
        )
    return (
        f"- Cost: an episode of our default takes {ratio:.1f}x a plain-forward episode {how} "
        f"(goal: at most 3x): {'met' if ratio <= 3 else 'NOT met'}."
    )


PART_SHORT = {
    "align": "alignment alone",
    "align-test": "alignment + test",
    "entropy-kl": "the earlier default (entropy+KL)",
}
ABLATION_SHORT = {"idea": "Fisher", "idea-decay": "layer decay", "idea-uniform": "uniform"}


def _fleet(f: Row) -> list[str]:
    def cell(rows: list[Row]) -> str:
        t = summarise_rows(rows)
        return f"{_sr(rows)} | {t['optimised']} | {t['coverage']:.0f}"

    lines = [
        "| who | SR | optimisations | coverage % |",
        "|---|---|---|---|",
        f"| the fleet, sharing (our default) | {cell(f['fleet'])} |",
        f"| the same agents, each alone | {cell(f['alone'])} |",
        f"| late joiner, starting from the fleet's library ({f['library_size']} assets) | {cell(f['late'])} |",
        f"| fresh agent on the late joiner's episodes | {cell(f['fresh'])} |",
        f"| frozen policy on those episodes | {cell(f['late_source'])} |",
        "",
        f"Paired: fleet - alone {difference_text(f['fleet'], f['alone'])}; late joiner - fresh {difference_text(f['late'], f['fresh'])}; "
        f"late joiner - frozen {difference_text(f['late'], f['late_source'])}.",
    ]
    return lines


def _per_family(main: Main, shared: Shared, gate: float | None) -> list[str]:
    split = "test_unseen"
    columns = [(n, main.get((n, split), [])) for n in (*MAIN_METHODS, "oracle-prompt", "oracle")]
    r = shared.get(("labelled", split, gate))
    if r is not None:
        columns.append(("shared labelled library", _headline(r["rows"])))
    families = sorted({x["family"] for x in main.get(("source", split), [])})
    lines = ["| method | " + " | ".join(families) + " |", "|---|" + "---|" * len(families)]
    for name, rows in columns:
        if not rows:
            continue
        cells = []
        for f in families:
            sub = [x for x in rows if x["family"] == f]
            cells.append(f"{100 * np.mean([x['success'] for x in sub]):.1f}" if sub else "-")
        label = name if name not in (*MAIN_METHODS, "oracle", "oracle-prompt") else _label(name)
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def _plot(out: Path, main: Main, shared: Shared, gate: float | None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    entries: defaultdict[str, list[tuple[str, tuple[float, float, float, int]]]] = defaultdict(list)
    for split in SPLITS:
        src = main.get(("source", split))
        if not src:
            continue
        for name in (*MAIN_METHODS[1:], "oracle"):
            if (name, split) in main:
                entries[name].append((split, paired_difference(main[(name, split)], src)))
        r = shared.get(("labelled", split, gate))
        if r is not None:
            entries["shared, no optimisation"].append((split, paired_difference(_headline(r["rows"]), src)))
    fig, ax = plt.subplots(figsize=(9, 4))
    width = 0.8 / max(len(entries), 1)
    for i, (name, values) in enumerate(entries.items()):
        xs = [SPLITS.index(s) + i * width for s, _ in values]
        means = [v[0] for _, v in values]
        errs = [[v[0] - v[1] for _, v in values], [v[2] - v[0] for _, v in values]]
        ax.bar(xs, means, width, yerr=errs, capsize=2, label=name)
    ax.axhline(0, color="black", lw=0.8)
    ax.set_xticks([k + 0.4 - width / 2 for k in range(len(SPLITS))], SPLITS)
    ax.set_ylabel("SR difference vs frozen policy (points)")
    ax.set_title("DigitNav-C v2: paired SR differences, 95% bootstrap over visits")
    ax.legend(fontsize=7, ncol=3, loc="upper center", bbox_to_anchor=(0.5, -0.1))
    fig.tight_layout()
    path = out / "digitnav_sr_difference.png"
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path

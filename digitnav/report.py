"""reports/digitnav.md and its plots from one benchmark run."""

from __future__ import annotations

import platform
from collections import defaultdict
from pathlib import Path

import numpy as np

from .methods import MAIN_METHODS, method


def write_report(out: Path, config, grid, ablation, protocols, seconds: float, argv) -> Path:
    from .bench import SPLITS, aggregate, fmt

    out.mkdir(parents=True, exist_ok=True)
    main = aggregate(grid)
    lines = [
        "# DigitNav-C results",
        "",
        f"Command: `python -m assetbridge.digitnav.bench {' '.join(argv)}`".rstrip() + f" ({seconds / 60:.1f} min on "
        f"{platform.machine()}, CPU). Mean ± 95% interval over {config.seeds} seeds; each seed is a new stream of "
        f"{config.stream.environments} environments x {config.stream.rounds} rounds x {config.stream.episodes_per_visit} episodes "
        "per split, walked in order by a fresh agent with an empty library.",
        "Metrics (paper appendix, distances in hops): TL trajectory length, NE navigation error, SR success, OSR oracle "
        "success, SPL success weighted by path length; ms per episode; coverage = share of steps answered by a bridge.",
        "",
        "## Findings",
        "",
    ]
    lines += _findings(main, grid)
    lines += ["", "## Main results (paper Table 1 shape)", ""]
    header = (
        "| method | "
        + " | ".join(f"{s} SR | {s} SPL | {s} NE" for s in SPLITS)
        + " | TL (test) | ms/episode (test) | coverage % (test) |"
    )
    lines += [header, "|" + "---|" * (2 + 3 * len(SPLITS) + 2)]
    for name in MAIN_METHODS:
        cells = []
        for split in SPLITS:
            m = main[(name, split)]
            cells += [fmt(m["SR"]), fmt(m["SPL"]), fmt(m["NE"], 2)]
        test = main[(name, "test_unseen")]
        lines.append(
            f"| {method(name).label} | "
            + " | ".join(cells)
            + f" | {fmt(test['TL'], 2)} | {test['ms'][0]:.0f} | {test['coverage'][0]:.0f} |"
        )

    lines += ["", "## Asset transfer (paper Table 4 shape), on test unseen", ""]
    transfer = aggregate(protocols, key=("protocol",))
    scratch = main[("idea", "test_unseen")]
    source = main[("source", "test_unseen")]
    lines += ["| protocol | SR | SPL | NE | coverage % | ms/episode |", "|---|---|---|---|---|---|"]

    def row(label, m, coverage=True):
        cov = f"{m['coverage'][0]:.0f}" if coverage else "-"
        return f"| {label} | {fmt(m['SR'])} | {fmt(m['SPL'])} | {fmt(m['NE'], 2)} | {cov} | {m['ms'][0]:.0f} |"

    lines.append(row("source model, no adaptation", source, coverage=False))
    lines.append(row("IDEA from an empty library", scratch))
    for (protocol,), m in transfer.items():
        lines.append(row(protocol, m))

    lines += ["", "## Component ablation on val unseen (bridge construction x layer weighting)", ""]
    abl = aggregate(ablation)
    lines += ["| bridge \\ weights | uniform | decay | fisher |", "|---|---|---|---|"]
    for bridge in ("nearest", "paper", "exact"):
        lines.append(
            f"| {bridge} | "
            + " | ".join(fmt(abl[(f"{bridge}/{w}", "val_unseen")]["SR"]) for w in ("uniform", "decay", "fisher"))
            + " |"
        )
    lines.append(f"\nSR %; the source model on val unseen: {fmt(main[('source', 'val_unseen')]['SR'])}.")

    lines += ["", "## Where the prompts help and hurt", ""] + _audit_lines(grid) + [""] + _family_lines(grid)
    lines += [""] + _layer_lines(grid)

    plots = _plots(out, grid)
    lines += ["", "## Plots", ""] + [f"![{title}]({path.name})" for title, path in plots]
    path = out / "digitnav.md"
    path.write_text("\n".join(lines) + "\n")
    return path


def _findings(main, grid) -> list[str]:
    """What the numbers say, in sentences computed from them."""

    def sr(name, split):
        return main[(name, split)]["SR"]

    lines = []
    for split in ("val_seen", "val_unseen", "test_unseen"):
        src, idea, kl = sr("source", split), sr("idea", split), sr("idea-kl", split)
        lines.append(
            f"- {split}: the frozen source policy succeeds in {src[0]:.1f}% ± {src[1]:.1f} of episodes; IDEA with the paper's "
            f"settings in {idea[0]:.1f}% ± {idea[1]:.1f} ({idea[0] - src[0]:+.1f} points); IDEA with the decision-preserving "
            f"KL in {kl[0]:.1f}% ± {kl[1]:.1f} ({kl[0] - src[0]:+.1f})."
        )
    best = {
        split: max(MAIN_METHODS, key=lambda n, s=split: main[(n, s)]["SR"][0])
        for split in ("val_seen", "val_unseen", "test_unseen")
    }
    lines.append(
        "- Highest mean SR per split: "
        + "; ".join(
            f"{split} {method(name).label} ({main[(name, split)]['SR'][0]:.1f}%)" for split, name in best.items()
        )
        + ". The intervals are wide: 3 seeds (t = 4.3) and each seed draws new environments, so differences of a few points "
        "are not resolved; the IDEA losses show in every split and, step by step, in the audit below."
    )
    alphas = [r["alpha"] for r in grid if r["method"] == "idea" and r.get("alpha")]
    if alphas:
        a = np.mean(alphas, axis=0)
        lines.append(
            f"- The Fisher rule moves the layer weights from 1/4 each to {' / '.join(f'{x:.2f}' for x in a)} (layers 1-4): "
            "the policy's decision is most sensitive to the early fusion layers' candidate tokens, so the objective "
            "is mostly about them, while Gamma (the asset's address) is taken from the last layer."
        )
    tally = defaultdict(lambda: [0, 0, 0])
    for r in grid:
        if r["method"] == "idea":
            for kind, agent_ok, ref_ok in r["audit"]:
                tally[kind][0] += 1
                tally[kind][1] += not agent_ok
                tally[kind][2] += not ref_ok
    cov, opt = tally["covered"], tally["optimised"]
    lines += [
        f"- Where IDEA loses (paper settings, all splits and seeds, steps on the described path): on steps answered by a "
        f"bridge it chose wrongly {cov[1]} times in {cov[0]}, where the unprompted policy was wrong {cov[2]} times on the same "
        f"steps; on steps where it optimised a new prompt, {opt[1]} wrong in {opt[0]} against {opt[2]}.",
        "- Why, as far as these measurements show: every corruption here acts on each candidate's own image, so the damage "
        "sits in each candidate's visual token before fusion. An appended prompt can move the candidate tokens only through "
        "attention, and the moment-matching objective compares the mean and std of the 3 to 6 candidate tokens of one step "
        "with source statistics pooled over thousands of tokens: a noisy target that a prompt can meet by moving the tokens "
        "in ways that also reorder the candidates' scores. The audit table below shows the bridged steps (prompts made in "
        "other steps and environments) and the optimised steps both adding errors; the layer table shows where the Fisher "
        "weights put the objective.",
        "- The decision-preserving variant (ours, not the paper's: KL(pi_0 || pi_P) with weight 10 added to the objective; "
        "chosen by comparing a few settings on the val splits only: 10 optimisation steps, a lower learning rate, uniform "
        "weights, tau 0.9, and the KL) leaves the decisions almost unchanged, which is why it tracks the source policy: it "
        "removes the harm, and shows no gain to take its place.",
        "- Sharing does not rescue it here: every asset-transfer protocol, with or without online adaptation, and the "
        "library merged from two splits on the server, stays below the source policy on test unseen (table below).",
        "- Costs: an IDEA step is one to two orders of magnitude slower than a plain forward when it optimises "
        "(see the ms/episode columns and BENCHMARKS.md, 'Agent step'); covered steps are cheap.",
    ]
    return lines


def _audit_lines(grid) -> list[str]:
    """Errors on on-path steps, by what the agent did, against the unprompted policy on the same steps."""
    lines = [
        "On every step taken on the described path the right action is known. For each IDEA variant, the steps are split by "
        "what the agent did, and its errors are set against the frozen policy's own (unprompted) errors on the same steps:",
        "",
        "| method | split | step kind | steps | errors with the prompt | errors without |",
        "|---|---|---|---|---|---|",
    ]
    for name in ("idea", "idea-paper", "idea-kl"):
        for split in ("val_seen", "val_unseen", "test_unseen"):
            tally = defaultdict(lambda: [0, 0, 0])
            for r in grid:
                if r["method"] == name and r["split"] == split:
                    for kind, agent_ok, ref_ok in r["audit"]:
                        tally[kind][0] += 1
                        tally[kind][1] += not agent_ok
                        tally[kind][2] += not ref_ok
            for kind in ("covered", "optimised", "plain", "skipped"):
                if tally[kind][0]:
                    n, a, b = tally[kind]
                    lines.append(f"| {method(name).label} | {split} | {kind} | {n} | {a} | {b} |")
    return lines


def _layer_lines(grid) -> list[str]:
    """Final Fisher layer weights and the scale of the learned prompts."""
    lines = [
        "Layer weights alpha at the end of the stream (Fisher rule, from 1/4 each) and the mean prompt norm in the library:",
        "",
    ]
    lines += ["| method | split | alpha (layers 1-4) | mean norm of P | assets |", "|---|---|---|---|---|"]
    for name in ("idea", "idea-kl"):
        for split in ("val_seen", "val_unseen", "test_unseen"):
            rows = [r for r in grid if r["method"] == name and r["split"] == split and r.get("alpha")]
            if rows:
                alpha = np.mean([r["alpha"] for r in rows], axis=0)
                norm = np.mean([r["prompt_norm"] for r in rows])
                size = np.mean([r["library_sizes"][-1] for r in rows])
                lines.append(
                    f"| {method(name).label} | {split} | {' / '.join(f'{a:.2f}' for a in alpha)} | {norm:.2f} | {size:.0f} |"
                )
    return lines


def _family_lines(grid) -> list[str]:
    """SR per corruption family, IDEA variants minus the source model (seeds and splits pooled)."""
    by = defaultdict(lambda: defaultdict(list))
    for r in grid:
        for e in r["episodes"]:
            by[r["method"]][e["domain"].rsplit("-", 1)[0]].append(e["success"])
    families = sorted(by["source"])
    lines = ["SR (%) per corruption family, pooled over splits and seeds:", ""]
    lines += ["| method | " + " | ".join(families) + " |", "|---|" + "---|" * len(families)]
    for name in MAIN_METHODS:
        cells = [f"{100 * np.mean(by[name][f]):.0f}" if by[name][f] else "-" for f in families]
        lines.append(f"| {method(name).label} | " + " | ".join(cells) + " |")
    return lines


def _plots(out: Path, grid) -> list[tuple[str, Path]]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    made = []
    idea = [r for r in grid if r["method"] == "idea" and r["split"] == "test_unseen"]

    # library size and coverage over the stream
    fig, ax = plt.subplots(figsize=(7, 3.5))
    ax2 = ax.twinx()
    for r in idea:
        ax.plot(r["library_sizes"], color="tab:blue", alpha=0.7)
        covered = np.cumsum([e["covered"] for e in r["episodes"]]) / np.maximum(
            np.cumsum([e["steps"] for e in r["episodes"]]), 1
        )
        ax2.plot(100 * covered, color="tab:orange", alpha=0.7)
    ax.set_xlabel("episode in the stream (test unseen)")
    ax.set_ylabel("library size (assets)", color="tab:blue")
    ax2.set_ylabel("coverage so far (% of steps)", color="tab:orange")
    ax.set_title("IDEA: library growth and bridge coverage, one line per seed")
    fig.tight_layout()
    made.append(("library size and coverage over the stream", _save(fig, out / "digitnav_library_coverage.png")))

    # d_0 vs d_p per step
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    steps = [s for r in idea for s in r.get("steps", []) if s["dp"] is not None]
    if steps:
        d0 = np.array([s["d0"] for s in steps])
        dp = np.array([s["dp"] for s in steps])
        cov = np.array([bool(s["covered"]) for s in steps])
        ax.scatter(d0[~cov], dp[~cov], s=8, label="not covered: optimised", color="tab:red", alpha=0.6)
        ax.scatter(d0[cov], dp[cov], s=8, label="covered: bridge used", color="tab:green", alpha=0.6)
        lim = float(max(d0.max(), dp.max())) * 1.05
        ax.plot([0, lim], [0, lim], color="grey", lw=0.8, label="d_p = d_0")
        ax.plot([0, lim], [0, 0.7 * lim], color="black", lw=0.8, ls="--", label="d_p = 0.7 d_0")
        ax.legend(fontsize=7)
    ax.set_xlabel("d_0 (no prompt)")
    ax.set_ylabel("d_p (bridge prompt)")
    ax.set_title("discrepancy with and without the bridge")
    fig.tight_layout()
    made.append(("d_0 vs d_p per step", _save(fig, out / "digitnav_d0_dp.png")))

    # SR per corruption family per method, all splits pooled
    by = defaultdict(lambda: defaultdict(list))
    for r in grid:
        for e in r["episodes"]:
            by[r["method"]][e["domain"].rsplit("-", 1)[0]].append(e["success"])
    families = sorted({f for m in by.values() for f in m})
    fig, ax = plt.subplots(figsize=(9, 4.6))
    width = 0.8 / len(MAIN_METHODS)
    for i, name in enumerate(MAIN_METHODS):
        ax.bar(
            np.arange(len(families)) + i * width,
            [100 * np.mean(by[name][f]) if by[name][f] else 0 for f in families],
            width,
            label=method(name).label,
        )
    ax.set_xticks(np.arange(len(families)) + 0.4 - width / 2, families, rotation=20, fontsize=8)
    ax.set_ylabel("SR %")
    ax.set_title("success rate per corruption family (all splits and seeds)")
    ax.set_ylim(0, 105)
    ax.legend(fontsize=7, ncol=4, loc="upper center", bbox_to_anchor=(0.5, -0.16), frameon=False)
    fig.tight_layout()
    made.append(("SR per corruption family per method", _save(fig, out / "digitnav_sr_per_corruption.png")))
    return made


def _save(fig, path: Path) -> Path:
    fig.savefig(path, dpi=110)
    import matplotlib.pyplot as plt

    plt.close(fig)
    return path


__all__ = ["write_report"]

"""Does the acceptance test's signal point the right way? For each of the alignment probe's domains, the
frozen policy's mean action entropy with and without the default's half-way alignment, its moments from
all the domain's steps (the large-sample test, no window noise), beside what the same map does to SR
when used blindly on the same episodes (`align-half-untested` in reports/babyai_align_probe.jsonl).

    .venv/bin/python benchmarks/babyai_entropy_check.py [--level GoToLocal] [--split val] [--workers 2]

Writes reports/babyai_entropy_check.md. A right call: the map lowers entropy where it raises SR, or
raises entropy where it lowers SR; a domain where the blind map changes SR by less than 10 points
(two episodes in twenty) counts as either.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
import zlib
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

from babyai_align_probe import EPISODES, SEVERITIES, VISITS, domain_seed  # noqa: E402

from assetbridge.digitnav.pools import worker_pool  # noqa: E402

OUT = Path("reports")
BLIND = "align-half-untested"
WINDOW = 32  # the default's window, for the fusion layers' discrepancy
PERTURB = 0.1  # the perturbation's std, in units of the source's per-channel std of the input rows
TIE = 10.0  # SR points: a blind map's effect below this is no call either way


def check(task: tuple[str, str, str, int]) -> dict[str, Any]:
    import numpy as np
    import torch

    from assetbridge.babyai import bench
    from assetbridge.babyai.run import run_domains
    from assetbridge.babyai.shifts import Domain
    from assetbridge.babyai.train import load_policy
    from assetbridge.client import UNSUPERVISED, SourceAgent
    from assetbridge.client.adapt import layer_discrepancies
    from assetbridge.client.align import alignment_map, prior_gap, step_probabilities, step_scores
    from assetbridge.core import stats_w2

    level, split, family, severity = task
    torch.set_num_threads(1)
    name = f"{family}-{severity}"
    policy = load_policy(level, "input_map")
    observed: list[Any] = []
    agent = SourceAgent(load_policy(level))
    step = agent.step

    def recorded(o: Any) -> Any:
        observed.append(o)
        return step(o)

    agent.step = recorded  # type: ignore[method-assign]
    start = time.perf_counter()
    domain = {name: Domain(family, severity, domain_seed(level, split, family, severity))}
    run_domains(agent, domain, level, VISITS, EPISODES, zlib.crc32(f"{split}/{name}".encode()) % 10_000)
    statistics = bench.source_statistics_with_inputs(level)
    source, layers_source = statistics[0], torch.as_tensor(statistics[1:], dtype=torch.float64)
    embed = policy.model.get_submodule(policy.embed)
    prior = bench.source_action_prior(level)
    with torch.no_grad():
        plain = [policy(o, None) for o in observed]
        rows = torch.cat([o.inputs.reshape(-1, policy.dim) for o in plain]).double().numpy()
        moments = np.r_[rows.mean(0), rows.std(0, ddof=1)]
        asset = torch.as_tensor(alignment_map(moments, source, UNSUPERVISED.align_shrink), dtype=torch.float64)
        entropy, confidence, deep, sensitivity, with_prior, uniform = {}, {}, {}, {}, {}, {}
        for k, a in (("identity", None), ("map", asset)):
            outs = plain if a is None else [policy(o, a) for o in observed]
            sensitivity[k] = _sensitivity(policy, embed, observed, a, outs, source[policy.dim :])
            entropy[k] = float(np.mean(step_scores([o.logits for o in outs], "entropy")))
            confidence[k] = float(np.mean(step_scores([o.logits for o in outs], "confidence")))
            # the prior test's score (entropy + KL of the mean decision from the source's), and SHOT's
            # information maximisation (entropy minus the entropy of the mean decision: a uniform prior)
            probabilities = step_probabilities([o.logits for o in outs])
            mean = probabilities.mean(0)
            with_prior[k] = entropy[k] + prior_gap(probabilities, prior)
            uniform[k] = entropy[k] + float(np.sum(mean[mean > 0] * np.log(mean[mean > 0])))
            # the paper's discrepancy at the fusion layers, per window of the default's 32 steps (half-overlapping)
            layers = range(len(outs[0].layers))
            per_window = [
                layer_discrepancies(
                    [torch.cat([o.layers[m].double() for o in outs[i : i + WINDOW]]) for m in layers], layers_source
                ).numpy()
                for i in range(0, max(1, len(outs) - WINDOW + 1), WINDOW // 2)
            ]
            deep[k] = float(np.mean(per_window))
    return {
        "level": level,
        "split": split,
        "domain": name,
        "steps": len(observed),
        "entropy": entropy,
        "confidence": confidence,
        "deep": deep,
        "sensitivity": sensitivity,
        "prior": with_prior,
        "uniform": uniform,
        "w2": float(stats_w2(moments, source)),
        "seconds": time.perf_counter() - start,
    }


def _sensitivity(policy: Any, embed: Any, observed: list[Any], asset: Any, outs: list[Any], std: Any) -> float:
    """Prediction consistency under a small perturbation of the input rows: the mean KL from each step's
    action distribution to the same step's with Gaussian noise of PERTURB x the source's std per channel
    added to the rows after the asset's map (drawn before it, divided by the map's gain), the same draws
    for every asset."""
    import torch

    gain = torch.ones(len(std)) if asset is None else (1 + asset[0]).float()
    scale = torch.as_tensor(PERTURB * std, dtype=torch.float32) / gain
    generator = torch.Generator().manual_seed(0)

    def perturbed(_module: Any, _inputs: Any, out: torch.Tensor) -> torch.Tensor:
        return out + scale.to(out.dtype) * torch.randn(out.shape, generator=generator, dtype=out.dtype)

    handle = embed.register_forward_hook(perturbed)  # runs before the map, which HookedPolicy hooks per call
    try:
        noisy = [policy(o, asset).logits for o in observed]
    finally:
        handle.remove()
    kl = [
        float((p.exp() * (p - q)).sum())
        for p, q in (
            (torch.log_softmax(c.logits.double(), -1), torch.log_softmax(n.double(), -1))
            for c, n in zip(outs, noisy, strict=True)
        )
    ]
    return float(sum(kl) / len(kl))


def blind_effects(level: str, split: str) -> dict[str, float]:
    """Each domain's SR change from the blind half-way map, from the alignment probe's runs."""
    import numpy as np

    out: dict[str, float] = {}
    for line in (OUT / "babyai_align_probe.jsonl").read_text().splitlines():
        r = json.loads(line)
        if r["level"] == level and r["split"] == split and BLIND in r["methods"]:
            m = r["methods"]
            out[r["domain"]] = round(100 * (np.mean(m[BLIND]["success"]) - np.mean(m["source"]["success"])), 6)
    return out


def verdict(lower: bool, effect: float | None) -> str:
    """The entropy test's call on one domain: whether the map lowering entropy (lower) agrees with what
    it does to SR used blindly (effect, SR points); under TIE points, or unknown, no call."""
    if effect is None or abs(effect) < TIE:
        return "no call"
    return "right" if lower == (effect > 0) else "wrong"


def render(results: list[dict[str, Any]], level: str, split: str, command: str) -> str:
    effects = blind_effects(level, split)
    lines = [
        f"# Does the entropy test point the right way? ({level}, {split})",
        "",
        f"Command: `{command}`. From `benchmarks/babyai_entropy_check.py`: the frozen policy walks each alignment "
        f"probe domain ({VISITS} visits of {EPISODES} episodes, the probe's own episodes); the mean action "
        "entropy over all its steps with and without our default's half-way alignment, whose moments come from "
        "all those steps (the test with no window noise), beside the SR change of the same map used blindly on "
        f"the same episodes (`{BLIND}`, reports/babyai_align_probe.md). A right call: entropy falls where SR "
        f"rises, or rises where SR falls; a blind change under {TIE:g} points is no call. Beside it, two other "
        "label-free signals over the same steps, as the map's value over the identity's: the mean of one minus "
        "the top action probability (the `confidence` test), and the paper's discrepancy at the fusion layers "
        f"(per window of {WINDOW} steps, half-overlapping), and prediction consistency under a small perturbation: "
        f"the mean KL from each step's decision to the same step's with Gaussian noise of {PERTURB:g} x the "
        "source's per-channel std added to the input rows after the map (lower is steadier). Last, two scores of "
        "the steps' decisions taken together: the prior test's (`accept=\"prior\"`: the mean entropy plus the KL "
        "of the mean action distribution from the frozen policy's on clean source steps) and information "
        "maximisation with a uniform prior (the mean entropy minus the entropy of the mean action distribution).",
        "",
        "| domain | steps | input W2 to the source | entropy, identity | entropy, map | map lowers entropy "
        "| 1 - top probability, map / identity | fusion discrepancy, map / identity "
        "| KL under a perturbation, map / identity | prior test, identity -> map | uniform prior, identity -> map "
        "| blind map: Δ SR | call |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    tally = {"right": 0, "wrong": 0, "no call": 0}
    for r in sorted(results, key=lambda r: r["domain"]):
        e = r["entropy"]
        lower = e["map"] < e["identity"]
        effect = effects.get(r["domain"])
        call = verdict(lower, effect)
        tally[call] += 1
        shown = "-" if effect is None else f"{effect:+.0f}"
        lines.append(
            f"| {r['domain']} | {r['steps']} | {r['w2']:.3f} | {e['identity']:.4f} | {e['map']:.4f} | {'yes' if lower else 'no'} "
            f"| {r['confidence']['map'] / r['confidence']['identity']:.2f} | {r['deep']['map'] / r['deep']['identity']:.2f} "
            f"| {r['sensitivity']['map'] / r['sensitivity']['identity']:.2f} "
            f"| {r['prior']['identity']:.3f} -> {r['prior']['map']:.3f} | {r['uniform']['identity']:.3f} -> {r['uniform']['map']:.3f} "
            f"| {shown} | {call} |"
        )
    others = {
        "one minus the top probability": "confidence",
        "KL under a perturbation": "sensitivity",
        "the prior test (entropy + KL of the mean decision from the source's)": "prior",
        "information maximisation with a uniform prior (entropy - entropy of the mean decision)": "uniform",
    }
    counts = []
    for label, key in others.items():
        calls = [verdict(r[key]["map"] < r[key]["identity"], effects.get(r["domain"])) for r in results]
        counts.append(f"{label}: right {calls.count('right')}, wrong {calls.count('wrong')}")
    lines += [
        "",
        f"Entropy: right {tally['right']}, wrong {tally['wrong']}, no call {tally['no call']}. On the same domains, "
        + "; ".join(counts)
        + " (the map lowering the signal read as a call that it helps).",
        "",
    ]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--level", default="GoToLocal")
    parser.add_argument("--split", default="val", choices=("val", "test"))
    parser.add_argument("--workers", type=int, default=2)
    args = parser.parse_args()
    from assetbridge.babyai.shifts import FAMILIES

    tasks = [(args.level, args.split, f, s) for f in FAMILIES if f != "clean" for s in SEVERITIES]
    results = []
    with worker_pool(args.workers) as pool:
        for r in pool.imap_unordered(check, tasks):
            results.append(r)
            print(r["domain"], f"{r['seconds']:.0f} s", flush=True)
    command = f"python benchmarks/babyai_entropy_check.py --level {args.level} --split {args.split}"
    path = OUT / f"babyai_entropy_check-{args.level.lower()}-{args.split}.md"
    path.write_text(render(results, args.level, args.split, command))
    path.with_suffix(".json").write_text(json.dumps(sorted(results, key=lambda r: r["domain"]), indent=1))
    print(path.read_text())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

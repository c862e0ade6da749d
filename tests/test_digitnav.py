"""DigitNav-C: images and domains, houses and episodes, metrics, a tiny benchmark run, the demo."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

from assetbridge.client import SourceAgent, StepResult, StepTrace
from assetbridge.digitnav.images import FAMILIES, FEATURE_FAMILIES, Domain, digits, split_pools
from assetbridge.digitnav.navigate import run_episode, summarise
from assetbridge.digitnav.policy import observe
from assetbridge.digitnav.train import load_policy
from assetbridge.digitnav.world import VIEWS, StreamConfig, make_house, make_stream

TINY = StreamConfig(domains_per_family=1, visits=2, episodes_per_visit=2)


def episodes_of(visits):
    return [e for v in visits for e in v.episodes]


def test_the_digits_are_real_and_the_pools_disjoint():
    images, labels = digits()
    assert images.shape == (1797, 8, 8) and images.min() == 0 and images.max() == 1
    pools = split_pools(0)
    assert sum(len(p) for p in pools.values()) == 1797
    assert not set(pools["train"]) & set(pools["unseen"]) and not set(pools["seen"]) & set(pools["unseen"])
    assert set(labels[pools["unseen"]]) == set(range(10))


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "clean" and f not in FEATURE_FAMILIES])
def test_every_corruption_changes_images_and_stays_in_range(family):
    images = digits()[0][:20]
    out = Domain(family, 4, seed=1).render(images, np.random.default_rng(0))
    assert out.shape == images.shape and out.dtype == np.float32
    assert 0 <= out.min() and out.max() <= 1 and not np.allclose(out, images)


@pytest.mark.parametrize("family", FEATURE_FAMILIES)
def test_feature_level_families_are_fixed_affine_maps_on_visual_tokens(family):
    a, b = Domain(family, 3, seed=2).token_map(64)
    a2, b2 = Domain(family, 3, seed=2).token_map(64)
    a3, _ = Domain(family, 3, seed=3).token_map(64)
    assert a.shape == (64, 64) and b.shape == (64,) and np.array_equal(a, a2) and np.array_equal(b, b2)
    assert not np.allclose(a, a3), "two domains of one family differ"
    images = digits()[0][:5]
    assert np.array_equal(Domain(family, 3).render(images, np.random.default_rng(0)), images), (
        "the pixels are untouched"
    )
    assert Domain("blur", 3).token_map(64) is None


def test_episodes_are_unambiguous_shortest_paths():
    stream = episodes_of(make_stream("val_unseen", split_pools(0), seed=3, config=TINY))
    again = episodes_of(make_stream("val_unseen", split_pools(0), seed=3, config=TINY))
    assert [(e.path, e.instruction) for e in stream] == [(e.path, e.instruction) for e in again]  # seeded
    for ep in stream:
        house = ep.house
        assert 2 <= len(ep.instruction) <= 4
        assert house.distances_from(ep.start)[ep.goal] == len(ep.instruction)
        for u, v, digit in zip(ep.path, ep.path[1:], ep.instruction, strict=False):
            assert v in house.adjacency[u] and [house.labels[w] for w in house.adjacency[u]].count(digit) == 1
    from assetbridge.digitnav.world import CONTROL_DOMAINS, SPLIT_DOMAINS

    assert {ep.house.domain.family for ep in stream} <= {f for f, _ in SPLIT_DOMAINS["val_unseen"]}
    seen, unseen, test = (
        {f for f, _ in SPLIT_DOMAINS[s] + CONTROL_DOMAINS.get(s, ())} for s in ("val_seen", "val_unseen", "test_unseen")
    )
    assert not seen & unseen and not test & (seen | unseen)  # every split has its own corruption families


def test_every_visit_is_a_new_house_and_domains_recur():
    visits = make_stream("test_unseen", split_pools(0), seed=0, config=TINY)
    assert len({v.house.house_id for v in visits}) == len(visits)
    assert len({v.house.image_ids.tobytes() for v in visits}) == len(visits)
    names = [(v.domain.family, v.domain.seed) for v in visits]
    assert all(names.count(n) == TINY.visits for n in names)  # each domain visited `visits` times
    assert any(v.control for v in visits) and {v.domain.family for v in visits if v.control} == {"pixel_shift"}


def test_a_step_sees_a_panorama_and_the_graph_so_far():
    ep = episodes_of(make_stream("val_seen", split_pools(0), seed=1, config=TINY))[0]
    o = observe(ep, ep.path[1], 1, list(ep.path[:2]))
    assert o.views.shape == (VIEWS, 8, 8) and o.history.shape[0] == 2 and o.rows == VIEWS + 2
    neighbours = ep.house.adjacency[ep.path[1]]
    assert int(o.navigable.sum()) == len(neighbours) == o.candidates - 1
    out = load_policy()(o)
    assert out.logits.shape == (o.candidates,)
    assert len(out.layers) == 4 and out.layers[0].shape == (o.rows, 64)  # every visual row, STOP excluded


@pytest.mark.parametrize("split", ["val_seen", "val_unseen", "test_unseen"])
def test_the_headline_domains_lower_the_frozen_policy_into_the_gate(split):
    """Gate (a) on freshly generated houses: the frozen SR falls well below clean (40-65% in the report's
    larger sample; a wider band here for 48 episodes per family)."""
    from assetbridge.digitnav.world import SPLIT_DOMAINS, SPLIT_POOLS, episodes_in

    policy = load_policy()
    rng = np.random.default_rng(123)
    for family, severity in SPLIT_DOMAINS[split]:
        results = []
        for h in range(6):
            house = make_house(split_pools(0)[SPLIT_POOLS[split]], Domain(family, severity, seed=500 + h), rng, "g")
            results += [run_episode(SourceAgent(policy), e) for e in episodes_in(house, 8, rng)]
        assert 25 <= summarise(results)["SR"] <= 80, (family, summarise(results)["SR"])


@pytest.mark.slow
@pytest.mark.parametrize("split", ["val_seen", "val_unseen", "test_unseen"])
def test_an_oracle_asset_recovers_much_of_each_headline_familys_gap(split):
    """Gate (b) on freshly generated houses: the benchmark's own labelled token maps of the split's
    first two domains (60 labelled episodes of houses the evaluation never shows) lift 48 new
    episodes of each; pooled, they recover at least a third of the gap to clean (half in the
    report's larger sample). Domains of a family differ in strength, so both are pooled."""
    from assetbridge.digitnav.bench import BenchConfig, fit_domain
    from assetbridge.digitnav.methods import FixedPromptAgent
    from assetbridge.digitnav.pools import worker_pool
    from assetbridge.digitnav.world import SPLIT_POOLS, episodes_in, split_domains

    pool = split_pools(0)[SPLIT_POOLS[split]]
    rng = np.random.default_rng(321)
    config = BenchConfig()
    domains = split_domains(split, config.stream, config.seed)
    # the two fits (seeded, one thread each, most of this test's time) side by side, as the benchmark runs them
    with worker_pool(2) as workers:
        fits = workers.starmap(fit_domain, [(split, index, config, "token_map") for index in (0, 1)])
    source, oracle = [], []
    for index, fitted in zip((0, 1), fits, strict=True):
        domain, control = domains[index]
        assert not control
        test = [e for h in range(6) for e in episodes_in(make_house(pool, domain, rng, f"test-{h}"), 8, rng)]
        agent = FixedPromptAgent({"d": np.array(fitted["prompt"], np.float32)}, "token_map")
        agent.enter("d")
        source += [run_episode(SourceAgent(load_policy()), e) for e in test]
        oracle += [run_episode(agent, e) for e in test]
    source_sr, oracle_sr = summarise(source)["SR"], summarise(oracle)["SR"]
    assert oracle_sr - source_sr >= (100 - source_sr) / 3, (split, source_sr, oracle_sr)


class Scripted:
    """An agent that follows the described path (oracle) or stops at once."""

    def __init__(self, episode, oracle: bool):
        self.episode, self.oracle, self.t = episode, oracle, 0

    def reset(self):
        self.t = 0

    def step(self, observation):
        ep = self.episode
        action = ep.right_action(self.t) if self.oracle else observation.candidates - 1  # STOP
        self.t += 1
        return StepResult(action, StepTrace(self.t, action, observation.candidates))


def test_metrics_of_an_oracle_and_of_stopping_at_once():
    ep = episodes_of(make_stream("val_seen", split_pools(0), seed=0, config=TINY))[0]
    oracle = run_episode(Scripted(ep, True), ep)
    assert (oracle.success, oracle.oracle, oracle.spl, oracle.ne, oracle.tl) == (
        True,
        True,
        1.0,
        0,
        len(ep.instruction),
    )
    idle = run_episode(Scripted(ep, False), ep)
    assert (idle.success, idle.oracle, idle.spl, idle.tl) == (False, False, 0.0, 0)
    assert idle.ne == len(ep.instruction)
    summary = summarise([oracle, idle])
    assert summary["SR"] == 50 and summary["SPL"] == 50 and summary["TL"] == len(ep.instruction) / 2


def test_the_audits_reference_forwards_are_timed_apart_from_the_agents_episode():
    """run_episode(reference=...) compares the frozen policy's choice on each on-path step; that forward is
    the report's, not the agent's, so it is timed apart (audit_ms) and left out of ms (the cost goal's)."""
    import time

    ep = episodes_of(make_stream("val_seen", split_pools(0), seed=0, config=TINY))[0]
    policy = load_policy()
    calls = []

    def slow_reference(observation):  # the frozen policy, made slow enough that leaving it in would show
        calls.append(1)
        time.sleep(0.02)
        return policy(observation)

    audited = run_episode(Scripted(ep, True), ep, reference=slow_reference)
    assert len(audited.audit) == len(calls) >= 1  # every on-path step, the last (STOP) included
    assert audited.audit_ms >= 20.0 * len(calls)  # every sleep is counted there
    plain = run_episode(Scripted(ep, True), ep)
    assert plain.audit_ms == 0.0 and plain.audit == []


def test_the_shipped_policy_navigates_clean_houses():
    policy = load_policy()
    rng = np.random.default_rng(0)
    house = make_house(split_pools(0)["unseen"], Domain(), rng, "clean")
    from assetbridge.digitnav.world import episodes_in

    results = [run_episode(SourceAgent(policy), ep) for ep in episodes_in(house, 10, rng)]
    assert summarise(results)["SR"] >= 90


@pytest.mark.slow  # end to end (about a minute, half a minute): CI runs it, the inner loop does not
def test_a_tiny_benchmark_run_writes_the_report_and_plots(tmp_path):
    from assetbridge.digitnav.bench import main

    assert main(["--quick", "--workers", "2", "--quiet", "--fresh", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "digitnav.md").read_text()
    for heading in (
        "Gates",
        "Main results",
        "Sharing, training-free",
        "Flip audit",
        "Gradient check",
        "Labelled assets",
    ):
        assert heading in report
    assert "Oracle prompt per domain" in report and "leaving the test family's assets out" in report
    assert (tmp_path / "digitnav_sr_difference.png").stat().st_size > 1000
    # the cost goal is read off the in-turn walk, which repeats the main rows' outcomes
    assert "the two walked in turn, episode by episode" in report
    assert "every episode's outcome repeats the main rows'" in report


def test_agents_walked_in_turn_get_the_rows_each_gets_alone():
    """walk_in_turn: each agent's rows are those walk gives it alone on the same visits (episodes,
    outcomes), whatever the other agent did in between."""
    from assetbridge.digitnav.bench import BenchConfig, method, method_agent, stream, walk, walk_in_turn

    config = BenchConfig()
    visits = stream("val_seen", config)[:3]

    def fresh():
        return {name: method_agent(method(name), config)[0] for name in ("source", "ours")}

    walked = walk_in_turn(fresh(), visits, reference=load_policy())
    for name, agent in fresh().items():
        alone = walk(agent, visits, reference=load_policy())
        assert [(r["visit"], r["episode"], r["success"], r["steps"], r["audit"]) for r in walked[name]] == [
            (r["visit"], r["episode"], r["success"], r["steps"], r["audit"]) for r in alone
        ], name


def test_the_cost_line_reads_the_in_turn_walk_and_says_when_it_does_not_repeat_the_main_rows():
    from assetbridge.digitnav.report import cost_line

    def rows(ms: float, success: bool = True) -> list[dict]:
        return [{"visit": 0, "episode": i, "success": success, "steps": 3, "ms": ms} for i in range(4)]

    source, ours = rows(5.0), rows(40.0)  # the main rows: 8x, timed apart
    cost = {"kind": "cost", "split": "test_unseen", "source": rows(5.0), "ours": rows(12.5)}
    line = cost_line(source, ours, cost)
    assert "2.5x" in line and line.endswith("): met.") and "repeats the main rows'" in line
    cost["ours"] = rows(12.5, success=False)
    assert "differ from the main rows'" in cost_line(source, ours, cost)
    line = cost_line(source, ours, None)  # an older run without the walk: the main rows, as before
    assert "8.0x" in line and "NOT met" in line and "timed in separate tasks" in line


@pytest.mark.slow  # two fleets on a live server each (about half a minute)
def test_a_fleets_agents_take_the_settings_given_and_count_their_library_steps():
    """run_fleet(agent_config=...) walks agents of those settings (the fleet check's variants): agents that
    never ask the library act on none of its assets, while our default's do on a shifted stream."""
    from dataclasses import replace

    from assetbridge.client import UNSUPERVISED
    from assetbridge.digitnav.bench import BenchConfig, run_fleet

    # long enough visits that an alignment is shared (one per 32 steps) and bridged to
    config = BenchConfig(stream=StreamConfig(domains_per_family=1, visits=2, episodes_per_visit=8, control=False))
    default = run_fleet("val_seen", config)
    alone = run_fleet("val_seen", config, agent_config=replace(UNSUPERVISED, candidates=("align",)))
    roles = ("fleet", "alone", "late")
    assert all(r["library"] == 0 for role in roles for r in alone[role])
    assert any(r["library"] > 0 for role in roles for r in default[role])
    # the same episodes either way (variants are paired on them)
    assert [(r["visit"], r["episode"]) for r in default["fleet"]] == [
        (r["visit"], r["episode"]) for r in alone["fleet"]
    ]


def test_oracle_and_labelled_assets_never_see_evaluation_houses():
    from assetbridge.digitnav.bench import BenchConfig, stream

    config = BenchConfig(stream=TINY)
    for split in ("val_seen", "test_unseen"):
        evaluation = {v.house.image_ids.tobytes() for v in stream(split, config)}
        for offset in (1, 2, 3):
            other = {v.house.image_ids.tobytes() for v in stream(split, config, house_offset=offset)}
            assert not evaluation & other
    import inspect

    from assetbridge.digitnav import bench

    # fit_domain draws its houses from an rng of its own, never from the evaluation stream
    assert "stream(" not in inspect.getsource(bench.fit_domain)


@pytest.mark.slow  # end to end (about a minute, half a minute): CI runs it, the inner loop does not
def test_the_demo_runs_a_fleet_over_http(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "assetbridge.server.cli",
            "demo",
            "--agents",
            "1",
            "--episodes",
            "2",
            "--environments",
            "1",
            "--demonstrations",
            "6",
            "--no-wait",
            "--report-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "robot-2 (late)" in out.stdout and "fresh (alone)" in out.stdout and "admin key" in out.stdout
    assert "the fleet pooled (robot-1, robot-2 (late): every agent that shares the library), 3 episodes" in out.stdout
    assert "robot-1's demonstrations" in out.stdout and "paired diff" in out.stdout
    # the fleet with no labels first (alignment under the test), then what the demonstrations add over it
    assert "no labels: our unsupervised default" in out.stdout and "'digitnav-fleet-unlabelled'" in out.stdout
    assert "what robot-1's demonstrations add over the fleet with no labels, on the same 3 episodes" in out.stdout
    report = (tmp_path / "demo.md").read_text()
    assert "## No labels" in report and "## With robot-1's demonstrations" in report
    assert (tmp_path / "demo.md").exists() and (tmp_path / "demo_sr.png").exists()


def test_bootstrap_intervals_reach_their_nominal_coverage_on_synthetic_visits():
    """Visits with their own success rate (clustered episodes): the 95% interval of the paired
    difference covers the true difference in about 95% of draws."""
    from assetbridge.digitnav.stats import paired_difference

    rng = np.random.default_rng(0)
    true_gain, hits, trials = 0.05, 0, 300
    for _ in range(trials):
        a, b = [], []
        for visit in range(24):
            p = rng.uniform(0.3, 0.8)  # the visit's own difficulty
            for e in range(10):
                base = rng.random() < p
                lift = rng.random() < true_gain / (1 - p) if not base else False
                a.append({"visit": visit, "episode": e, "success": base or lift})
                b.append({"visit": visit, "episode": e, "success": base})
        # the true mean difference of this generator is E[(1-p) * gain / (1-p)] = gain
        _, lo, hi, n = paired_difference(a, b, resamples=400, seed=int(rng.integers(1 << 30)))
        assert n == 240
        hits += lo <= 100 * true_gain <= hi
    assert 0.88 <= hits / trials <= 0.99


def test_the_demos_pooled_fleet_line_resamples_houses_not_agents():
    """Agents of the demo walk overlapping episodes: two agents with the very same walk carry no more
    evidence than one, so the pooled interval is that one agent's, not narrower (each house is one
    cluster); the agent walking alone (the last run) is left out."""
    from assetbridge.digitnav.fleet import AgentRun, _paired, _pooled
    from assetbridge.digitnav.navigate import EpisodeResult

    rng = np.random.default_rng(3)
    keys = [(visit, i) for visit in range(12) for i in range(5)]
    wins, source = rng.random(len(keys)) < 0.6, rng.random(len(keys)) < 0.45

    def run(name: str, successes) -> AgentRun:
        results = [EpisodeResult("h", "d", 0, 0, bool(x), bool(x), 0.0, 0.0, 1, 1, 0, 0) for x in successes]
        return AgentRun(name, results, list(keys), [bool(x) for x in source])

    one = run("a", wins)
    mean, lo, hi, n = _pooled([run("a", wins), run("b", wins), run("alone", ~wins)])
    assert n == 2 * len(keys) and (mean, lo, hi) == pytest.approx(_paired(one))
    assert hi - lo > 0


@pytest.mark.parametrize("asset", ["prompt", "token_map"])
@pytest.mark.parametrize("dtype", ["float32", "bfloat16"])
def test_the_benchmark_policy_computes_on_its_networks_device_and_dtype(asset, dtype):
    """The DigitNav policy takes observations as a robot's sensors give them (CPU tensors) and runs
    them on its network's device, in its dtype: any tensor it makes without the device lands on
    PyTorch's meta device here and fails (the check tests/client/test_device.py makes of the client),
    as it would fail on a GPU. What agent_step --device cuda relies on."""
    import torch

    from assetbridge.client import AgentConfig, IdeaAgent, LocalLibrary
    from assetbridge.client.adapt import source_stats
    from assetbridge.core import LibrarySpec
    from assetbridge.digitnav.world import training_episodes

    policy = load_policy(asset=asset)
    reference = load_policy(asset=asset)
    policy.model.to(getattr(torch, dtype))
    walk = [observe(e, n, t) for e in training_episodes(split_pools(0), 3, 7) for t, n in enumerate(e.path)][:6]
    source = source_stats(policy, [walk[:3]])
    library = LocalLibrary(LibrarySpec(dim=64, prompt_len=4, k_max=4))
    with torch.device("meta"):
        agent = IdeaAgent(policy, library, source, AgentConfig(steps=2))
        traces = [agent.step(o).trace for o in walk]
        logits = policy(walk[0]).logits
    assert library.library.size >= 1 and all(np.isfinite(t.d0) for t in traces)
    assert logits.dtype == getattr(torch, dtype) and logits.device.type == "cpu"
    close = 1e-6 if dtype == "float32" else 0.1  # bfloat16 keeps 8 bits of mantissa
    torch.testing.assert_close(logits.float(), reference(walk[0]).logits, atol=close, rtol=close)


def _mixed_observations():
    """Steps of different history lengths from houses of two cameras (token maps) and a clean one."""
    from assetbridge.digitnav.world import training_episodes

    out = []
    for i, domain in enumerate((Domain("camera", 3, seed=11), Domain("crosstalk", 3, seed=12), None)):
        for e in training_episodes(split_pools(0), 4, 40 + i, domain):
            out += [observe(e, n, t, list(e.path[: t + 1])) for t, n in enumerate(e.path)]
    return out


@pytest.mark.parametrize("asset", ["prompt", "token_map"])
def test_a_padded_batch_gives_each_observation_its_own_logits_and_gradient(asset):
    """The fits run a minibatch as one padded forward (HookedPolicy.batch_logits): each observation's
    logits, and the prompt's gradient, are those of one call per observation to float32 rounding,
    whatever the history lengths and cameras (token maps, or none) the batch mixes; and it makes every
    tensor on the network's device (the meta-device check of the test below)."""
    import torch

    policy = load_policy(asset=asset)
    observations = _mixed_observations()
    assert len({o.history.shape[0] for o in observations}) > 2 and any(o.token_map is None for o in observations)
    assert len({None if o.token_map is None else float(o.token_map[0].sum()) for o in observations}) == 3
    prompt = (
        0.2 * torch.randn(4, 64, generator=torch.Generator().manual_seed(0), dtype=torch.float64)
    ).requires_grad_()
    one = [policy(o, prompt).logits for o in observations]
    batched = policy.batch_logits(observations, prompt)
    assert [b.shape for b in batched] == [s.shape for s in one]
    for b, s in zip(batched, one, strict=True):
        torch.testing.assert_close(b, s, atol=2e-5, rtol=1e-5)
    mix = torch.randn(sum(s.shape[0] for s in one), generator=torch.Generator().manual_seed(1))
    (grad_one,) = torch.autograd.grad(torch.cat(one) @ mix.to(one[0].dtype), prompt)
    (grad_batched,) = torch.autograd.grad(torch.cat(batched) @ mix.to(one[0].dtype), prompt)
    assert float(grad_one.norm()) > 0
    torch.testing.assert_close(grad_batched, grad_one, atol=1e-6 * float(grad_one.abs().max()), rtol=1e-4)
    with torch.device("meta"):
        on_meta = policy.batch_logits(observations[:4], prompt.detach())
    assert all(z.device.type == "cpu" for z in on_meta)


@pytest.mark.parametrize("asset", ["prompt", "token_map", "input_map"])
def test_a_padded_batch_gives_each_observation_its_own_watched_tokens_and_gradient(asset):
    """The paper's objective over a window reads every step's watched tokens from one padded forward
    (HookedPolicy.batch_layers): each observation's M tensors are those of its own call, in the same
    rows and order, to float32 rounding, whatever history lengths and cameras the batch mixes; and the
    windowed discrepancy's gradient to the prompt is the per-step one."""
    import torch

    from assetbridge.client.adapt import windowed_discrepancy

    policy = load_policy(asset=asset)
    observations = _mixed_observations()[::3]
    assert len({o.history.shape[0] for o in observations}) > 2
    prompt = (
        0.1 * torch.randn(4, 64, generator=torch.Generator().manual_seed(3), dtype=torch.float64)
    ).requires_grad_()
    one = [policy(o, prompt).layers for o in observations]
    batched = policy.batch_layers(observations, prompt)
    assert len(batched) == len(one)
    for b, s in zip(batched, one, strict=True):
        assert [x.shape for x in b] == [x.shape for x in s]
        for x, y in zip(b, s, strict=True):
            torch.testing.assert_close(x, y, atol=2e-5, rtol=1e-5)
    source = torch.as_tensor(np.abs(np.random.default_rng(4).normal(size=(4, 128))) + 0.5, dtype=torch.float64)
    alpha = torch.full((4,), 0.25, dtype=torch.float64)
    (grad_one,) = torch.autograd.grad(windowed_discrepancy(one, source, alpha), prompt)
    (grad_batched,) = torch.autograd.grad(windowed_discrepancy(batched, source, alpha), prompt)
    assert float(grad_one.norm()) > 0
    torch.testing.assert_close(grad_batched, grad_one, atol=1e-6 * float(grad_one.abs().max()), rtol=1e-4)


class _OneAtATime:
    """A Policy without batch_logits (as a third-party policy may be): called once per observation."""

    def __init__(self, policy):
        self.policy, self.num_layers, self.dim = policy, policy.num_layers, policy.dim

    def __call__(self, observation, prompt=None):
        return self.policy(observation, prompt)


class _Batches(_OneAtATime):
    """The same policy, answering batch_logits, and counting the batches it was asked for."""

    def __init__(self, policy):
        super().__init__(policy)
        self.sizes: list[int] = []

    def batch_logits(self, observations, prompt=None):
        self.sizes.append(len(observations))
        return self.policy.batch_logits(observations, prompt)


def test_a_fit_runs_its_minibatches_as_batches_and_learns_what_one_call_per_step_learns():
    import torch

    from assetbridge.client.adapt import fit_prompt, heldout_check

    policy = load_policy(asset="token_map")
    observations = _mixed_observations()[:40]
    # another decision than its own, which it must be taught
    labels = [(int(torch.argmax(policy(o).logits)) + 1) % o.candidates for o in observations]
    batched, plain = _Batches(policy), _OneAtATime(policy)
    fits = [fit_prompt(p, observations, labels, 4, epochs=3, batch_size=16, lr=3e-2) for p in (batched, plain)]
    assert batched.sizes == [16, 16, 8] * 3
    (a, b) = fits
    assert a.losses == pytest.approx(b.losses, rel=1e-4) and a.losses[-1] < a.losses[0]
    torch.testing.assert_close(a.prompt, b.prompt, atol=1e-3, rtol=1e-3)
    checks = [heldout_check(p, a.prompt, observations, labels) for p in (batched, plain)]
    assert batched.sizes[-2:] == [40, 40]  # the check: prompted, then plain, one batch each
    assert checks[0].accuracy == checks[1].accuracy and checks[0].loss == pytest.approx(checks[1].loss, rel=1e-4)


class _LayerBatches(_OneAtATime):
    """The same policy, answering batch_layers, and counting the batches it was asked for."""

    def __init__(self, policy):
        super().__init__(policy)
        self.sizes: list[int] = []

    def batch_layers(self, observations, prompt=None):
        self.sizes.append(len(observations))
        return self.policy.batch_layers(observations, prompt)


def test_the_papers_objective_over_a_window_runs_as_one_batch_and_matches_one_call_per_step():
    """The paper's discrepancy over a window: one padded forward per AdamW step (batch_layers), the
    same losses and prompt as one call per observation."""
    import torch

    from assetbridge.client.adapt import optimise_window

    policy = load_policy()
    window = _mixed_observations()[:8]
    init = 0.01 * torch.randn(4, 64, generator=torch.Generator().manual_seed(5), dtype=torch.float64)
    source = torch.as_tensor(np.abs(np.random.default_rng(6).normal(size=(4, 128))) + 0.5, dtype=torch.float64)
    alpha = torch.full((4,), 0.25, dtype=torch.float64)
    batched, plain = _LayerBatches(policy), _OneAtATime(policy)
    runs = [optimise_window(p, window, init, source, alpha, "discrepancy", steps=5, lr=1e-2) for p in (batched, plain)]
    assert batched.sizes == [8] * 6  # 5 steps, the last loss
    assert runs[0].losses == pytest.approx(runs[1].losses, rel=1e-5) and runs[0].losses[-1] < runs[0].losses[0]
    torch.testing.assert_close(runs[0].prompt, runs[1].prompt, atol=1e-4, rtol=1e-4)


def test_an_agents_window_optimisation_runs_as_one_batch_and_matches_one_call_per_step():
    """Our default's online objective (entropy-kl over the window) needs the decisions only: the window
    runs as one padded forward per AdamW step, and learns what one call per observation learns."""
    import torch

    from assetbridge.client.adapt import optimise_window

    policy = load_policy(asset="token_map")
    window = _mixed_observations()[:8]
    init = 0.01 * torch.randn(4, 64, generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    source, alpha = torch.zeros(4, 128, dtype=torch.float64), torch.full((4,), 0.25, dtype=torch.float64)
    batched, plain = _Batches(policy), _OneAtATime(policy)
    runs = [optimise_window(p, window, init, source, alpha, "entropy-kl", steps=5, lr=1e-2) for p in (batched, plain)]
    assert batched.sizes == [8] * 7  # the reference decisions, 5 steps, the last loss
    assert runs[0].losses == pytest.approx(runs[1].losses, rel=1e-5) and runs[0].losses[-1] < runs[0].losses[0]
    torch.testing.assert_close(runs[0].prompt, runs[1].prompt, atol=1e-4, rtol=1e-4)


@pytest.mark.parametrize("asset", ["prompt", "token_map", "input_map"])
def test_a_paired_forward_gives_both_calls_outputs(asset):
    """HookedPolicy.pair: the unprompted and the prompted forward of one observation as one batch of two
    (a prompt's rows masked for the first item at every fusion layer; a map applied to the second only),
    each output as its own call gives it, to float32 rounding; one call of the network."""
    import torch

    policy = load_policy(asset=asset)
    assert policy.pairs
    prompt = 0.1 * torch.randn(4, 64, generator=torch.Generator().manual_seed(7), dtype=torch.float64)
    calls = []
    handle = policy.model.register_forward_pre_hook(lambda *_: calls.append(1))
    try:
        for o in _mixed_observations()[::5]:
            calls.clear()
            with torch.no_grad():
                plain, prompted = policy.pair(o, prompt)
            assert len(calls) == 1
            with torch.no_grad():
                for got, want in ((plain, policy(o, None)), (prompted, policy(o, prompt))):
                    torch.testing.assert_close(got.logits, want.logits, atol=2e-5, rtol=1e-5)
                    for x, y in zip(got.layers, want.layers, strict=True):
                        torch.testing.assert_close(x, y, atol=2e-5, rtol=1e-5)
                    torch.testing.assert_close(got.inputs, want.inputs)
            assert not torch.allclose(plain.logits, prompted.logits)
    finally:
        handle.remove()


@pytest.mark.parametrize("gate", [None, 1e9])  # the paper's test (the library's tau: 1e9), a gate every bridge passes
def test_a_pipelined_step_acts_with_the_last_steps_bridge_in_one_forward(gate):
    """AgentConfig(pipeline=True): after its first step, a covered step tests and acts with the bridge of
    the statistics up to the step before, from one call of the network; what the sequential loop would
    do with that bridge, step for step."""
    import torch

    from assetbridge.client import AgentConfig, IdeaAgent, LocalLibrary
    from assetbridge.client.adapt import source_stats, window_stats
    from assetbridge.core import LibrarySpec
    from assetbridge.digitnav.world import training_episodes

    policy = load_policy()
    walk = [observe(e, n, t) for e in training_episodes(split_pools(0), 4, 8) for t, n in enumerate(e.path)][:10]
    source = source_stats(policy, [walk[:4]])
    library = LocalLibrary(LibrarySpec(dim=64, prompt_len=4, k_max=8, tau=1e9))
    builder = IdeaAgent(policy, library, source, AgentConfig(tau=0.0, steps=3))
    for o in walk[4:8]:
        builder.step(o)
    assert library.library.size >= 2
    agent = IdeaAgent(policy, library, source, AgentConfig(pipeline=True, gate=gate, adapt=False))
    calls = []
    handle = policy.model.register_forward_pre_hook(lambda *_: calls.append(1))
    try:
        previous = None
        for t, o in enumerate(walk):
            calls.clear()
            trace = agent.step(o).trace
            assert len(calls) == (2 if t == 0 else 1), t
            with torch.no_grad():
                if previous is not None:
                    prompt = torch.as_tensor(library.bridge(previous).prompt, dtype=torch.float64)
                    assert trace.covered and trace.action == int(torch.argmax(policy(o, prompt).logits)), t
                previous = window_stats([policy(o).layers[-1].double()])
    finally:
        handle.remove()


def test_a_pipelined_agent_that_is_not_covered_optimises_and_submits_as_the_loop_does():
    """tau = 0: no bridge covers; the pipelined agent optimises on its uncovered steps as its window
    permits (every third step here, two of them pipelined steps) and submits."""
    from assetbridge.client import AgentConfig, IdeaAgent, LocalLibrary
    from assetbridge.client.adapt import source_stats
    from assetbridge.core import LibrarySpec
    from assetbridge.digitnav.world import training_episodes

    policy = load_policy()
    walk = [observe(e, n, t) for e in training_episodes(split_pools(0), 4, 9) for t, n in enumerate(e.path)][:7]
    source = source_stats(policy, [walk[:3]])
    library = LocalLibrary(LibrarySpec(dim=64, prompt_len=4, k_max=8, tau=0.0))
    agent = IdeaAgent(policy, library, source, AgentConfig(pipeline=True, steps=2, window=3))
    traces = [agent.step(o).trace for o in walk]
    assert [t.step for t in traces if t.optimised] == [0, 3, 6] and all(t.submitted for t in traces if t.optimised)
    assert not any(t.covered for t in traces) and library.library.size == 3


def test_resuming_from_an_earlier_run_takes_its_rows_and_runs_what_it_lacks(tmp_path):
    """bench --resume-from: every task whose row the earlier run holds enters the cache under the key
    run_all looks up; a task the run lacks (a method added since) and a task whose recorded agent
    settings differ from ours now are left to run; another stream configuration is refused."""
    import json
    from dataclasses import asdict, replace

    from assetbridge.digitnav.bench import (
        BenchConfig,
        agent_configs,
        fit_tasks,
        main_tasks,
        seed_cache,
        shared_tasks,
        task_key,
    )
    from assetbridge.digitnav.world import split_domains

    config = BenchConfig(stream=TINY)
    fits = []
    for _fn, (split, index, cfg, asset) in fit_tasks(config):
        domain, _ = split_domains(split, cfg.stream, cfg.seed)[index]
        fits.append(
            {
                "kind": "fit",
                "split": split,
                "domain": f"{domain.family}-{domain.severity}-{domain.seed}",
                "asset": asset,
            }
        )
    main = [
        {"kind": "main", "method": m, "split": s}
        for m in ("source", "ours", "idea")
        for s in ("val_seen", "test_unseen")
    ]
    rows = [*fits, *main, {"kind": "shared", "protocol": "labelled", "split": "val_seen", "gate": 0.7}]
    payload = {"config": json.loads(json.dumps(asdict(config))), "results": rows}
    cache = tmp_path / "runs.jsonl"
    assert seed_cache(config, payload, cache) == len(fits) + len(main) + 1
    keys = {json.loads(line)["key"] for line in cache.read_text().splitlines()}
    by_name = {(t[0], t[1][0], t[1][1]): task_key(t, config) for t in main_tasks(config)}
    assert by_name[("run_method", "ours", "test_unseen")] in keys
    assert by_name[("run_method", "idea-decay", "test_unseen")] not in keys  # not in the earlier run: it runs
    assert all(task_key(t, config) in keys for t in fit_tasks(config))
    labelled = [t for t in shared_tasks(config, fits) if t[0] == "run_shared" and t[1][0] == "val_seen"]
    assert sum(task_key(t, config) in keys for t in labelled) == 1

    # a run that recorded its agent settings: a task whose settings changed since is not resumed
    recorded = agent_configs(config, fits)
    recorded['["main", "ours", "test_unseen"]'] = [{"window": 99}]
    fresh = tmp_path / "recorded.jsonl"
    assert seed_cache(config, {**payload, "agent_configs": recorded}, fresh) == len(fits) + len(main)
    kept = {json.loads(line)["key"] for line in fresh.read_text().splitlines()}
    assert by_name[("run_method", "ours", "test_unseen")] not in kept
    assert by_name[("run_method", "ours", "val_seen")] in kept
    again = tmp_path / "rerun.jsonl"
    assert seed_cache(config, payload, again, rerun=("source",)) == len(fits) + len(main) - 2 + 1
    assert by_name[("run_method", "source", "val_seen")] not in {
        json.loads(line)["key"] for line in again.read_text().splitlines()
    }
    # even where the cache already holds them (an earlier invocation of the same settings): run again
    assert by_name[("run_method", "source", "val_seen")] in {
        json.loads(line)["key"] for line in cache.read_text().splitlines()
    }
    assert seed_cache(config, payload, cache, rerun=("source",)) == len(fits) + len(main) - 2 + 1
    assert by_name[("run_method", "source", "val_seen")] not in {
        json.loads(line)["key"] for line in cache.read_text().splitlines()
    }
    with pytest.raises(ValueError, match="other settings"):
        seed_cache(replace(config, fit_epochs=3), payload, cache)


def test_a_resumed_run_counts_a_setting_added_since_at_its_default_as_unchanged():
    """--resume-from: settings an earlier run recorded match a config whose newer fields are at their
    defaults (the earlier run did that implicitly); a changed or an unknown setting does not."""
    from dataclasses import asdict

    from assetbridge.client import AgentConfig
    from assetbridge.digitnav.bench import same_settings

    now = json.loads(json.dumps(asdict(AgentConfig(window=8))))
    earlier = {k: v for k, v in now.items() if k != "refine_fit"}  # recorded before refine_fit existed
    assert same_settings([earlier], [now])
    assert not same_settings([earlier], [json.loads(json.dumps(asdict(AgentConfig(window=8, refine_fit=4))))])
    assert not same_settings([{**earlier, "window": 1}], [now])
    assert not same_settings([{**now, "retired": 1}], [now])  # a setting that no longer exists
    assert not same_settings(None, [now]) and not same_settings([], [now])

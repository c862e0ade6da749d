"""Alignment mode: the closed-form alignment of the input embeddings, the label-free acceptance test,
change detection from the statistics, and sharing what passed (docs/method.md)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from assetbridge.client import AgentConfig, AssetBridgeClient, HookedPolicy, IdeaAgent, LocalLibrary, RemoteLibrary
from assetbridge.client.adapt import source_actions, source_stats
from assetbridge.client.align import (
    IDENTITY,
    PRIOR_FLOOR,
    Moments,
    alignment_map,
    candidate_step_scores,
    choose,
    paired_upper,
    prior_gap,
    score_candidates,
    source_prior,
    step_probabilities,
    window_score,
)
from assetbridge.core import LibrarySpec, stats_w2
from assetbridge.schemas.library_file import LibraryFile
from tests.support.fixtures import ADMIN_KEY
from tests.support.tiny_policy import DIM, LAYERS, FusionNet, cast, hooked, observation

ALIGN = AgentConfig(candidates=("align",), decide_every=2, align_window=6)


def aligned(net: FusionNet, asset: str = "input_map") -> HookedPolicy:
    """The tiny policy with its embed point at the candidates' visual embedding."""
    return hooked(net, asset=asset, embed="visual")


@pytest.fixture(scope="module")
def setup():
    net = FusionNet(seed=0).double().eval()
    for p in net.parameters():
        p.requires_grad_(False)
    policy = aligned(net)
    source = source_stats(policy, [[cast(observation(1000 + s, n=6))] for s in range(60)], window=6, inputs=True)
    return net, policy, source


def library() -> LocalLibrary:
    return LocalLibrary(LibrarySpec(dim=DIM, prompt_len=4, k_max=16, feature_space="tiny@1/input_map"))


def shifted(seed: int, shift: float = 1.5, scale: float = 2.5) -> dict:
    return cast(observation(seed, n=6, shift=shift, scale=scale))


def moments(rows: np.ndarray) -> np.ndarray:
    return np.concatenate([rows.mean(0), rows.std(0, ddof=1)])


def test_the_alignment_gives_a_window_the_source_moments_exactly_and_is_the_identity_on_the_source():
    rng = np.random.default_rng(0)
    source_rows = rng.normal(0.3, 0.7, size=(500, 8))
    window = rng.normal(-2.0, 3.0, size=(200, 8)) * rng.uniform(0.5, 2, size=8)
    source = moments(source_rows)
    asset = alignment_map(moments(window), source)
    mapped = window * (1 + asset[0]) + asset[1] + (window @ asset[2])[:, None] * asset[3]
    assert np.allclose(moments(mapped), source, atol=1e-5)
    assert np.allclose(alignment_map(source, source), 0.0, atol=1e-6)
    half = alignment_map(moments(window), source, shrink=0.5)
    halfway = window * (1 + half[0]) + half[1]
    assert np.allclose(moments(halfway), (moments(window) + source) / 2, atol=1e-5)
    assert np.allclose(alignment_map(moments(window), source, shrink=0.0), 0.0)
    with pytest.raises(ValueError, match="shrink"):
        alignment_map(moments(window), source, shrink=1.5)


def test_an_alignment_that_may_not_attenuate_raises_a_channels_std_and_moves_its_mean_but_never_lowers_it():
    rng = np.random.default_rng(1)
    source = moments(rng.normal(0.0, 1.0, size=(500, 6)))
    spread = np.array([0.3, 0.5, 0.8, 1.5, 2.0, 4.0])  # three channels narrower than the source, three wider
    window = rng.normal(1.0, 1.0, size=(300, 6)) * spread
    both, raise_only = alignment_map(moments(window), source, 0.5), alignment_map(moments(window), source, 0.5, False)
    wide = moments(window)[6:] > source[6:]
    assert np.all(both[0][wide] < 0) and np.all(raise_only[0][wide] == 0)  # kept, not lowered
    assert np.array_equal(raise_only[0][~wide], both[0][~wide]) and np.all(raise_only[0][~wide] > 0)
    mapped = window * (1 + raise_only[0]) + raise_only[1]
    halfway = (moments(window) + source) / 2
    assert np.allclose(moments(mapped)[:6], halfway[:6], atol=1e-5)  # every mean half-way still
    assert np.allclose(moments(mapped)[6:][wide], moments(window)[6:][wide])  # the wide channels' std kept
    assert np.allclose(moments(mapped)[6:][~wide], halfway[6:][~wide], atol=1e-5)


def test_degenerate_windows_give_the_identity_never_a_nan():
    source = np.r_[np.zeros(4), np.ones(4)]
    flat = np.r_[np.ones(4), np.array([0.0, 2.0, 2.0, 2.0])]  # channel 0: zero std
    asset = alignment_map(flat, source)
    assert np.all(asset[:, 0] == 0) and np.isfinite(asset).all() and np.any(asset[:, 1:] != 0)
    for target in (None, np.full(8, np.nan), np.r_[np.full(4, np.inf), np.ones(4)]):
        assert np.array_equal(alignment_map(target, source), np.zeros((4, 4), np.float32))
    one = Moments(4, capacity=5)
    one.add(np.ones((1, 4)))  # one row: no std
    assert one.stats() is None
    one.add(np.full((3, 4), np.nan))  # non-finite rows are dropped
    assert one.stats() is None
    assert np.array_equal(alignment_map(one.stats(), source), np.zeros((4, 4), np.float32))


def test_moments_slide_over_the_last_steps_and_detect_a_change_of_environment():
    rng = np.random.default_rng(1)
    window = Moments(3, capacity=4)
    steps = [rng.normal(size=(5, 3)) for _ in range(6)]
    for s in steps:
        window.add(s)
    assert len(window) == 4
    assert np.allclose(window.stats(), moments(np.concatenate(steps[-4:])))
    assert np.allclose(window.stats(2), moments(np.concatenate(steps[-2:])))
    source = np.r_[np.zeros(3), np.ones(3)]
    stream = Moments(3, capacity=12)
    verdicts = []
    for t in range(16):  # 8 steps of one environment, then another
        stream.add(rng.normal(2.0 if t < 8 else -1.0, 1.0 if t < 8 else 2.5, size=(20, 3)))
        verdicts.append(stream.changed(2, 0.5, source))
    assert not any(verdicts[:8]) and any(verdicts[8:10])
    stream.keep_last(2)
    assert len(stream) == 2


def test_the_test_picks_the_lowest_score_and_never_acts_on_one_that_failed():
    assert choose({IDENTITY: 0.5, "align": 0.3, "bridge": 0.4}, 0.0).chosen == "align"
    assert choose({IDENTITY: 0.5, "align": 0.6}, 0.0).chosen == IDENTITY
    picked = choose({IDENTITY: 0.5, "align": 0.48}, 0.1)  # better, not by the margin
    assert picked.chosen == IDENTITY and picked.bar == pytest.approx(0.45)
    assert choose({IDENTITY: 0.5, "align": float("nan")}, 0.0).chosen == IDENTITY
    assert choose({IDENTITY: float("nan"), "align": float("nan")}, 0.0, "off").chosen == "align"
    with pytest.raises(ValueError, match="identity"):
        choose({"align": 0.1}, 0.0)


def test_the_paired_test_takes_a_gain_only_where_it_stands_out_of_the_windows_noise():
    steady = np.full(16, -0.05) + np.linspace(-1e-3, 1e-3, 16)  # a small gain on every step
    noisy = np.tile([-0.9, 0.8], 8)  # a larger mean gain, made by a few steps that move a lot
    assert paired_upper(steady, 2.0) < 0 < paired_upper(noisy, 2.0)
    assert paired_upper(noisy, 0.0) == pytest.approx(noisy.mean())
    se = noisy.std(ddof=1) / np.sqrt(16)
    assert paired_upper(noisy, 1.5) == pytest.approx(noisy.mean() + 1.5 * se)
    assert paired_upper(np.array([-1.0]), 1.0) == np.inf and paired_upper(np.array([np.nan]), 0.0) == np.inf
    assert paired_upper(np.array([-1.0, np.nan, -3.0]), 1.0) == pytest.approx(-2.0 + np.sqrt(2) / np.sqrt(2))
    scores = {IDENTITY: 0.5, "align": 0.3, "bridge": 0.4}
    # the lower mean fails its bound: the other candidate, which passes, acts; none passing: the identity
    assert choose(scores, 0.0, upper={"align": 0.01, "bridge": -0.02}).chosen == "bridge"
    assert choose(scores, 0.0, upper={"align": 0.01, "bridge": 0.0}).chosen == IDENTITY
    assert choose(scores, 0.0, upper={"bridge": -0.1}).chosen == "bridge"  # no bound given: not passed
    assert choose(scores, 0.0, upper={"align": -0.2, "bridge": -0.1}).chosen == "align"
    with pytest.raises(ValueError, match="accept_z"):
        AgentConfig(candidates=("align",), accept_z=-1.0)
    with pytest.raises(ValueError, match="accept_z"):
        AgentConfig(candidates=("align",), accept_z=float("nan"))


def test_the_prior_test_adds_the_kl_of_the_windows_mean_decision_from_the_sources_to_its_mean_entropy():
    source = np.array([[0.6, 0.3, 0.1], [0.2, 0.7, 0.1]])
    prior = source_prior(source)
    assert prior == pytest.approx((1 - PRIOR_FLOOR) * np.array([0.4, 0.5, 0.1]) + PRIOR_FLOOR / 3)
    assert prior.sum() == pytest.approx(1.0) and (source_prior(np.array([[1.0, 0.0]])) > 0).all()
    # two windows whose every step is as confident: one walks as the source does, one always turns
    walks = np.array([[0.98, 0.01, 0.01], [0.01, 0.98, 0.01]] * 4)
    turns = np.array([[0.01, 0.01, 0.98]] * 8)
    entropy = float(-(walks[0] * np.log(walks[0])).sum())
    assert prior_gap(turns, prior) > 10 * prior_gap(walks, prior) > 0
    q = turns.mean(0)
    assert prior_gap(turns, prior) == pytest.approx(float((q * np.log(q / prior)).sum()))
    assert prior_gap(np.tile(prior, (4, 1)), prior) == pytest.approx(0.0, abs=1e-12)
    scores = np.full(8, entropy)
    assert window_score(scores, "entropy") == window_score(scores, "confidence") == pytest.approx(entropy)
    assert window_score(scores, "prior", walks, prior) == pytest.approx(entropy + prior_gap(walks, prior))
    # the entropy test cannot tell these windows apart; the prior test prefers the one that walks
    picked = {
        "identity": window_score(scores, "prior", turns, prior),
        "align": window_score(scores, "prior", walks, prior),
    }
    assert choose(picked, 0.0, "prior").chosen == "align"
    assert np.isnan(window_score(np.zeros(0), "prior", np.zeros((0, 3)), prior))
    with pytest.raises(ValueError, match="source prior"):
        window_score(scores, "prior")
    with pytest.raises(ValueError, match="3 actions"):
        prior_gap(np.full((2, 3), 1 / 3), np.full(4, 0.25))
    with pytest.raises(ValueError, match="fixed set of actions"):
        step_probabilities([torch.zeros(3), torch.zeros(4)])
    with pytest.raises(ValueError, match="non-negative"):
        source_prior(np.array([[0.5, np.nan]]))
    with pytest.raises(ValueError, match="accept_z"):
        AgentConfig(candidates=("align",), accept="prior", accept_z=1.0)


def test_the_agent_with_the_prior_test_scores_each_window_by_its_entropy_and_its_distance_from_the_source(setup):
    """The trace's scores are the window's mean entropy plus prior_gap, recomputed here from the window's
    steps; the agent acts only with what beat the identity; it needs the source prior and a fixed action set."""
    _, policy, source = setup
    prior = source_actions(policy, [[cast(observation(1000 + s, n=6))] for s in range(60)])
    assert prior.shape == (6,) and prior.sum() == pytest.approx(1.0)
    cfg = replace(ALIGN, accept="prior")
    agent = IdeaAgent(policy, library(), source, cfg, source_actions=prior)
    observations = [shifted(s) for s in range(14)]
    traces = [agent.step(o).trace for o in observations]
    decided = [t for t in traces if t.scores]
    assert decided and any(t.chosen == "align" for t in decided)
    for t in decided:
        window = observations[max(0, t.step - ALIGN.align_window + 1) : t.step + 1]
        with torch.no_grad():
            logits = [policy(o, None).logits for o in window]
        probabilities = step_probabilities(logits)
        entropy = -(probabilities * np.log(probabilities)).sum(1).mean()
        assert t.scores[IDENTITY] == pytest.approx(entropy + prior_gap(probabilities, prior), rel=1e-9)
        best = min((k for k in t.scores if k != IDENTITY), key=lambda k: t.scores[k])
        assert t.chosen == (best if t.scores[best] < t.bar else IDENTITY)
    with pytest.raises(ValueError, match="source_actions"):
        IdeaAgent(policy, library(), source, cfg)
    with pytest.raises(ValueError, match="source_actions: .* positive"):
        IdeaAgent(policy, library(), source, cfg, source_actions=np.array([1.0, 0.0, 0, 0, 0, 0]))
    # a library that holds the prior (and the source statistics) is all a fresh agent needs: the same decisions
    holding = library()
    holding.set_source_stats(source, prior)
    fresh = IdeaAgent(policy, holding, None, cfg)
    np.testing.assert_allclose(fresh.source_actions, prior, rtol=1e-12)
    assert [fresh.step(o).trace.chosen for o in observations] == [t.chosen for t in traces]
    holding.set_source_stats(source)  # statistics put again without a prior keep the library's
    np.testing.assert_allclose(holding.source_actions(), prior, rtol=1e-12)
    varying = IdeaAgent(policy, library(), source, cfg, source_actions=prior)
    with pytest.raises(ValueError, match="fixed set of actions"):
        for s in range(4):
            varying.step(cast(observation(s, n=5 + s % 2, shift=1.5, scale=2.5)))


def test_judged_on_its_own_steps_each_candidate_is_tried_first_and_scored_on_the_steps_it_acted(setup):
    """accept_onpolicy: a candidate acts for a block before the test may judge it; each score is the
    window score of the decisions made under that candidate (recomputed here); try-outs and rechecks act
    without passing the test and are never shared; no extra forward reads the window."""
    _, policy, source = setup
    prior = source_actions(policy, [[cast(observation(1000 + s, n=6))] for s in range(60)])
    for test in ("prior", "entropy"):
        cfg = replace(ALIGN, accept=test, accept_onpolicy=True)
        lib = library()
        agent = IdeaAgent(policy, lib, source, cfg, source_actions=prior)
        own: dict[str, list[tuple[float, np.ndarray]]] = {}
        decided, tried = 0, 0
        for s in range(40):
            o = shifted(s)
            before = agent.acting
            trace = agent.step(o).trace
            if trace.scores:
                decided += 1
                for name, score in trace.scores.items():
                    steps = own.get(name, [])[-cfg.align_window :]
                    if len(steps) < cfg.decide_every:
                        assert np.isnan(score)
                        continue
                    values = np.array([v for v, _ in steps])
                    expected = window_score(values, test, np.array([p for _, p in steps]), prior)
                    assert score == pytest.approx(expected, rel=1e-9)
                if not np.isfinite(trace.scores[trace.chosen]):
                    tried += 1
                    assert trace.submitted is None  # a try-out is never shared
                if trace.submitted:
                    assert trace.scores[trace.chosen] < trace.bar
            name, asset = agent.acting
            assert name == trace.chosen
            if name == before[0]:  # a decision that keeps the candidate acts with its new asset from the next step
                asset = before[1]
            with torch.no_grad():
                logits = policy(o, None if asset is None else torch.as_tensor(asset, dtype=torch.float64)).logits
            p = step_probabilities([logits])[0]
            own.setdefault(name, []).append((float(-(p * np.log(p)).sum()), p))
        assert decided >= 15 and tried >= 1 and "align" in own and IDENTITY in own
    for bad in ({"accept": "off"}, {"accept_z": 1.0}, {"accept_memory": 2}):
        with pytest.raises(ValueError, match="accept_onpolicy"):
            AgentConfig(candidates=("align",), accept_onpolicy=True, **bad)
    with pytest.raises(ValueError, match="refinement"):
        AgentConfig(candidates=("align", "refine"), accept_onpolicy=True)


def test_the_agents_paired_bounds_are_its_window_scores_against_the_identitys(setup):
    """With accept_z the trace holds each candidate's bound, recomputed here from the window's per-step
    scores; the agent acts only with a candidate whose bound is below zero, and a larger z passes less."""
    _, policy, source = setup
    observations = [shifted(s) for s in range(30)]
    accepted = {}
    for z in (0.5, 50.0):
        agent = IdeaAgent(policy, library(), source, replace(ALIGN, accept_z=z))
        decided = []
        for o in observations:
            window = [*list(agent._observed), o][-ALIGN.align_window :]
            trace = agent.step(o).trace
            if trace.scores:
                decided.append((trace, window))
        assert decided and all(set(t.upper) == set(t.scores) - {IDENTITY} for t, _ in decided)
        checked = 0
        for t, window in decided[:3]:
            if "align" not in t.upper or t.restarted:
                continue
            checked += 1
            asset = torch.as_tensor(alignment_map(agent_moments(policy, window), agent.source_inputs, 1.0))
            per = candidate_step_scores(policy, window, {IDENTITY: None, "align": asset}, "entropy")
            assert t.upper["align"] == pytest.approx(paired_upper(per["align"] - per[IDENTITY], z), rel=1e-6, abs=1e-9)
        assert checked
        for t, _ in decided:
            assert t.chosen == IDENTITY or (t.upper[t.chosen] < 0 and t.scores[t.chosen] < t.bar)
        accepted[z] = sum(t.chosen != IDENTITY for t, _ in decided)
    assert accepted[0.5] > accepted[50.0]


def test_an_input_map_acts_on_the_embed_output_and_the_inputs_come_back_unmapped(setup):
    net, policy, _ = setup
    o = shifted(5)
    asset = torch.as_tensor(alignment_map(np.r_[np.ones(DIM), 2 * np.ones(DIM)], np.r_[np.zeros(DIM), np.ones(DIM)]))
    plain, mapped = policy(o, None), policy(o, asset.double())
    raw = net.visual(o["candidates"])
    assert torch.allclose(plain.inputs, raw) and torch.allclose(mapped.inputs, raw)  # read before the map
    x = torch.cat([net.instruction(o["instruction"])[None], (raw - 1) / 2])[None]
    for layer in net.layers:
        x = layer(x)
    assert torch.allclose(mapped.logits, net.head(x[0, 1:]).squeeze(-1))
    assert not torch.allclose(mapped.logits, plain.logits)
    scores = score_candidates(policy, [shifted(s) for s in range(4)], {IDENTITY: None, "align": asset.double()})
    assert set(scores) == {IDENTITY, "align"} and all(np.isfinite(v) for v in scores.values())
    with pytest.raises(ValueError, match="needs embed"):
        HookedPolicy(net, run=None, logits=None, inject="layers.0", watch=["layers.0"], strip="layers.0",
                     candidate_rows=None, dim=DIM, asset="input_map")  # fmt: skip


def test_the_agent_acts_only_with_what_passed_and_shares_it(setup):
    _, policy, source = setup
    lib = library()
    agent = IdeaAgent(policy, lib, source, ALIGN, agent_id="robot-1")
    observations = [shifted(s) for s in range(14)]
    traces = [agent.step(o).trace for o in observations]
    decided = [t for t in traces if t.scores]
    assert [t.step for t in decided] == [1, 3, 5, 7, 9, 11, 13]
    for t in decided:  # the identity's score (cached per observation) is the window's mean plain entropy
        window = observations[max(0, t.step - ALIGN.align_window + 1) : t.step + 1]
        with torch.no_grad():
            plain = [torch.log_softmax(policy(o, None).logits, -1) for o in window]
        assert t.scores[IDENTITY] == pytest.approx(float(np.mean([-(p.exp() * p).sum() for p in plain])), rel=1e-9)
    for before, t in zip(traces, traces[1:], strict=False):
        if t.scores:
            best = min((k for k in t.scores if k != IDENTITY), key=lambda k: t.scores[k])
            expected = best if t.scores[best] < t.bar else IDENTITY
            assert t.chosen == expected
        else:
            assert t.chosen == before.chosen  # between decisions the last choice acts
    assert traces[0].chosen == IDENTITY and not traces[0].scores  # one step: nothing to decide on
    accepted = [t for t in decided if t.chosen == "align"]
    assert accepted, "the alignment never passed on a strongly shifted stream"
    shared = [t for t in decided if t.submitted]
    assert shared and all(t.chosen == "align" for t in shared)
    assert lib.library.size >= 1 and all(a.agent_id == "robot-1" for a in lib.library.assets)
    # a test that refuses everything (a margin no candidate reaches) acts unprompted throughout
    strict = IdeaAgent(policy, library(), source, AgentConfig(candidates=("align",), decide_every=2,
                       align_window=6, accept_margin=0.99))  # fmt: skip
    assert all(strict.step(shifted(s)).trace.chosen == IDENTITY for s in range(10))


def test_a_bridge_from_shared_alignments_is_a_candidate_for_a_fresh_agent(setup):
    _, policy, source = setup
    lib = library()
    builder = IdeaAgent(policy, lib, source, ALIGN)
    for s in range(20):
        builder.step(shifted(s))
    assert lib.library.size >= 1
    fresh = IdeaAgent(policy, lib, source, AgentConfig(candidates=("bridge",), decide_every=2, align_window=6))
    traces = [fresh.step(shifted(100 + s)).trace for s in range(6)]
    assert all("bridge" in t.scores for t in traces if t.scores)
    assert any(t.chosen == "bridge" for t in traces)


def test_preferring_its_own_alignment_lets_the_library_act_only_where_that_failed_the_test(setup):
    """prefer_own: where the alignment passes the test it acts, even if a bridge scored lower; a bridge acts
    only where the alignment did not pass. Without it the lowest score of all that passed acts."""
    _, policy, source = setup
    lib = library()
    builder = IdeaAgent(policy, lib, source, replace(ALIGN, align_shrink=0.5))  # half-way maps in the library
    for s in range(30):
        builder.step(shifted(s, shift=1.0 + 0.05 * s))
    assert lib.library.size >= 2
    cfg = replace(ALIGN, candidates=("align", "bridge"), share=False)
    observations = [shifted(200 + s, shift=1.2) for s in range(30)]
    overruled = 0
    for prefer in (False, True):
        agent = IdeaAgent(policy, lib, source, replace(cfg, prefer_own=prefer))
        decided = [t for t in (agent.step(o).trace for o in observations) if t.scores]
        for t in decided:
            passed = {k for k in ("align", "bridge") if k in t.scores and t.scores[k] < t.bar}
            if prefer and "align" in passed:
                assert t.chosen == "align"
            elif prefer:
                assert t.chosen == ("bridge" if passed else IDENTITY)
            else:
                assert t.chosen == (min(passed, key=lambda k: t.scores[k]) if passed else IDENTITY)
                overruled += t.chosen == "bridge" and "align" in passed
    assert overruled  # somewhere the bridge scored lower than a passing alignment: prefer_own took the alignment


def test_the_nearest_shared_asset_is_a_candidate_acting_unmixed(setup):
    _, policy, source = setup
    lib = library()
    for shift, seeds in ((1.5, range(20)), (-1.0, range(200, 220))):  # two environments' alignments
        builder = IdeaAgent(policy, lib, source, ALIGN)
        for s in seeds:
            builder.step(shifted(s, shift=shift))
    assert lib.library.size >= 2
    cfg = AgentConfig(candidates=("bridge", "nearest"), decide_every=2, align_window=6)
    fresh = IdeaAgent(policy, lib, source, cfg)
    traces = [fresh.step(shifted(100 + s)).trace for s in range(6)]
    decided = [t for t in traces if t.scores]
    assert decided and all({"bridge", "nearest"} <= set(t.scores) for t in decided)
    for t in decided:  # the trace keeps the mixed bridge's weights, not the nearest asset's one-hot
        assert t.bridge_weights and t.bridge_served_by is not None
    # untested, the nearest candidate acts: it is one shared asset exactly (the one nearest the window)
    untested = IdeaAgent(policy, lib, source, AgentConfig(candidates=("nearest",), decide_every=2, align_window=6,
                         accept="off"))  # fmt: skip
    steps = [untested.step(shifted(100 + s)).trace for s in range(6)]
    # the steps acting with the library's asset say so (the episode rows count them); the first, unprompted, not
    assert [t.from_library for t in steps] == [t.chosen == "nearest" for t in steps] and steps[-1].from_library
    assert not steps[0].from_library
    name, acting = untested.acting
    assert name == "nearest" and acting is not None
    target = untested._moments.stats()
    nearest = min(lib.library.assets, key=lambda a: float(stats_w2(target.astype(np.float32), a.stats)))
    assert np.allclose(acting, nearest.prompt, atol=1e-6)
    with pytest.raises(ValueError, match="nearest"):
        AgentConfig(candidates=("closest",))


def test_a_refinement_is_scored_only_where_it_beats_the_alignment_on_steps_it_never_saw(setup):
    """The refine candidate: the alignment sharpened on the window's older steps. It is a candidate at a
    decision only if its mean entropy on the newest decide_every steps (held out from its optimisation)
    is below the alignment's there, and then replaces the alignment; it acts only if it passes the
    test; what it shares is the refined map, not the alignment."""
    from assetbridge.client.align import score_candidates

    _, policy, source = setup
    lib = library()
    # an over-eager step size, so that some refinements overshoot and fail on the held-out steps
    cfg = AgentConfig(candidates=("align", "refine"), decide_every=2, align_window=6, refine_steps=3, refine_lr=2.0)
    agent = IdeaAgent(policy, lib, source, cfg)
    observations = [shifted(s) for s in range(24)]
    traces = []
    for o in observations:
        window_before = list(agent._observed)
        trace = agent.step(o).trace
        traces.append((trace, [*window_before, o][-cfg.align_window :]))
    decided = [(t, w) for t, w in traces if t.scores]
    first = decided[0][0]
    assert first.refine_held is None and "refine" not in first.scores  # two steps: nothing held out to judge by
    judged = [(t, w) for t, w in decided if t.refine_held is not None]
    assert judged and all(t.optimised for t, _ in judged)
    for t, window in judged:
        align_held, refine_held = t.refine_held
        assert ("refine" in t.scores) == (refine_held < align_held)
        assert ("align" in t.scores) != ("refine" in t.scores)  # the loser held out is not scored again
        # the held-out steps are the window's newest decide_every: the alignment's score there, again
        aligned_asset = torch.as_tensor(alignment_map(agent_moments(policy, window), agent.source_inputs, 1.0))
        held = window[-cfg.decide_every :]
        again = score_candidates(policy, held, {"align": aligned_asset}, "entropy")["align"]
        assert again == pytest.approx(align_held, rel=1e-6)
        if t.chosen == "refine":
            assert t.scores["refine"] < t.bar
    passed = ["refine" in t.scores for t, _ in judged]
    assert any(passed) and not all(passed), passed  # both sides of the held-out check were taken
    shared = [t for t, _ in traces if t.submitted]
    assert shared and {t.chosen for t in shared} <= {"align", "refine"}
    # refine_every: optimised at one decision in three; in between the last refinement's offset from its
    # alignment is added to the new alignment (and still judged on the steps it has not seen)
    sparse = IdeaAgent(policy, library(), source, replace(cfg, refine_every=3))
    steps = [sparse.step(o).trace for o in observations]
    judged_sparse = [t for t in steps if t.refine_held is not None]
    assert [t.optimised for t in judged_sparse] == [i % 3 == 0 for i in range(len(judged_sparse))]
    with pytest.raises(ValueError, match="'align' too"):
        AgentConfig(candidates=("refine",))
    with pytest.raises(ValueError, match="refine_steps"):
        AgentConfig(candidates=("align", "refine"), refine_steps=0)


def agent_moments(policy: HookedPolicy, window: list) -> np.ndarray:
    """The window's input-row moments as the agent keeps them (Moments over its steps' unmapped rows)."""
    kept = Moments(DIM, len(window))
    with torch.no_grad():
        for o in window:
            kept.add(policy(o, None).inputs)
    return kept.stats()


def test_a_change_of_environment_restarts_the_window(setup):
    _, policy, source = setup
    cfg = AgentConfig(candidates=("align",), decide_every=2, align_window=8, change=0.5)
    agent = IdeaAgent(policy, library(), source, cfg)
    first = [agent.step(shifted(s, shift=2.0, scale=1.0)).trace for s in range(10)]
    second = [agent.step(shifted(50 + s, shift=-2.0, scale=3.0)).trace for s in range(4)]
    assert not any(t.restarted for t in first)
    assert any(t.restarted for t in second)


def test_checking_for_a_change_between_decisions_restarts_and_decides_within_that_many_steps(setup):
    """change_every: the agent looks for a change every change_every steps, not only at decisions (every
    decide_every), and on one restarts the window from those steps and decides at once."""
    _, policy, source = setup
    cfg = AgentConfig(candidates=("align",), decide_every=6, align_window=12, change=0.5)
    first = [shifted(s, shift=2.0, scale=1.0) for s in range(13)]  # the change after step 13: between decisions
    second = [shifted(50 + s, shift=-2.0, scale=3.0) for s in range(6)]
    late, early = IdeaAgent(policy, library(), source, cfg), IdeaAgent(policy, library(), source,
                                                                       replace(cfg, change_every=2))  # fmt: skip
    for agent in (late, early):
        traces = [agent.step(o).trace for o in [*first, *second]]
        assert not any(t.restarted for t in traces[: len(first)])
        restart = next(i for i, t in enumerate(traces) if t.restarted) - len(first)
        assert traces[restart + len(first)].scores  # a decision at the restart
        if agent is late:
            assert restart == 4  # at the next decision (step 18), five steps into the new environment
        else:
            assert restart <= 1 and len(agent._observed) <= 2 + 6  # within two steps; the window from the block
    with pytest.raises(ValueError, match="change_every"):
        AgentConfig(candidates=("align",), decide_every=4, change_every=5)


def test_evidence_over_several_decisions_weighs_each_candidates_mean_gap_since_the_last_restart(setup):
    """accept_memory = n: the test weighs each candidate by its mean gap to the identity's score over its
    last n decisions since the window restarted (this one's gap included), and acts only where that mean
    passes; a restart forgets the gaps; n = 1 is the one-window test."""
    _, policy, source = setup
    cfg = replace(ALIGN, accept_memory=3, change=0.5)
    agent = IdeaAgent(policy, library(), source, cfg)
    observations = [shifted(s, shift=2.0, scale=1.0) for s in range(12)]
    observations += [shifted(50 + s, shift=-2.0, scale=3.0) for s in range(10)]
    gaps: list[float] = []
    checked = restarts = overruled = 0
    for o in observations:
        t = agent.step(o).trace
        if not t.scores:
            continue
        if t.restarted:
            restarts += 1
            gaps = []
        if "align" not in t.scores:
            continue
        gaps = [*gaps, t.scores["align"] - t.scores[IDENTITY]][-3:]
        assert t.pooled["align"] == pytest.approx(np.mean(gaps), abs=1e-12)
        assert (t.chosen == "align") == (t.pooled["align"] < 0)  # no margin: the mean gap decides
        checked += 1
        overruled += (gaps[-1] < 0) != (t.pooled["align"] < 0)
    assert checked >= 8 and restarts >= 1
    assert overruled  # somewhere the mean decided otherwise than this window alone would have
    one = IdeaAgent(policy, library(), source, replace(cfg, accept_memory=1))
    assert not any(one.step(o).trace.pooled for o in observations)
    with pytest.raises(ValueError, match="accept_memory"):
        AgentConfig(candidates=("align",), accept_memory=0)


def test_running_moments_hold_every_step_since_the_start_while_the_test_scores_the_window(setup):
    _, policy, source = setup
    stream = [shifted(s, shift=2.0, scale=1.0) for s in range(8)] + [shifted(50 + s, shift=-1.0) for s in range(6)]
    with torch.no_grad():
        rows = [policy(o, None).inputs.numpy() for o in stream]
    for kind, first in (("window", len(stream) - ALIGN.align_window), ("running", 0)):
        cfg = AgentConfig(candidates=("align",), decide_every=2, align_window=6, accept="off", align_moments=kind)
        agent = IdeaAgent(policy, library(), source, cfg)
        traces = [agent.step(o).trace for o in stream]
        name, asset = agent.acting
        expected = alignment_map(moments(np.concatenate(rows[first:])), source[0])
        assert name == "align" and np.allclose(asset, expected, atol=1e-5), kind
        assert not any(t.restarted for t in traces)
    scored = IdeaAgent(policy, library(), source, AgentConfig(candidates=("align",), decide_every=2, align_window=6,
                       align_moments="running"))  # fmt: skip
    last = [scored.step(o).trace for o in stream][-1]
    with torch.no_grad():
        plain = [torch.log_softmax(policy(o, None).logits, -1) for o in stream[-6:]]
    assert last.scores[IDENTITY] == pytest.approx(float(np.mean([-(p.exp() * p).sum() for p in plain])), rel=1e-9)
    with pytest.raises(ValueError, match="align_moments"):
        AgentConfig(candidates=("align",), align_moments="ema")  # type: ignore[arg-type]


def test_alignment_mode_needs_input_moments_and_an_embed_point(setup):
    net, policy, source = setup
    with pytest.raises(ValueError, match="input moments first"):
        IdeaAgent(policy, library(), source[1:], ALIGN)
    plain = aligned(net, "prompt")
    plain.embed, plain._embed = None, None
    with pytest.raises(ValueError, match="embed point"):
        IdeaAgent(plain, library(), source, ALIGN)
    with pytest.raises(ValueError, match="candidates"):
        AgentConfig(candidates=("tent",))
    with pytest.raises(ValueError, match="decide_every"):
        AgentConfig(candidates=("align",), decide_every=8, align_window=4)


def test_source_input_moments_round_trip_through_a_library_file_and_the_wire(setup, server, lib_name, tmp_path):
    _, policy, source = setup
    assert source.shape == (LAYERS + 1, 2 * DIM)
    local = library()
    local.set_source_stats(source)
    local.save(tmp_path / "lib.safetensors")
    again = LocalLibrary.load(tmp_path / "lib.safetensors")
    assert np.array_equal(again.source_stats(), source.astype(np.float32))
    assert np.array_equal(
        LibraryFile.decode((tmp_path / "lib.safetensors").read_bytes()).source_stats, again.source_stats()
    )
    with AssetBridgeClient(server.url, api_key=ADMIN_KEY) as client:
        client.create_library(lib_name, "tiny@1/input_map", dim=DIM, prompt_len=4)
        client.put_source_stats(lib_name, source)
        remote = RemoteLibrary(client, lib_name, bridge_timeout=5.0)
        assert np.array_equal(remote.source_stats(), source.astype(np.float32))
        agent = IdeaAgent(policy, remote, config=ALIGN)  # the source input moments come from the server
        assert np.allclose(agent.source_inputs, source[0].astype(np.float32))
        assert remote.source_actions() is None  # none was put


def test_the_source_action_prior_travels_with_the_library_through_a_file_the_wire_and_a_cached_copy(
    setup, server, lib_name, tmp_path
):
    """A fresh agent with the prior test needs only the library: its statistics and its action prior."""
    from assetbridge.client import CachedRemoteLibrary

    _, policy, source = setup
    prior = source_actions(policy, [[cast(observation(1000 + s, n=6))] for s in range(60)])
    cfg = replace(ALIGN, accept="prior")
    local = library()
    local.set_source_stats(source, prior)
    local.save(tmp_path / "lib.safetensors")
    again = LocalLibrary.load(tmp_path / "lib.safetensors")
    assert np.array_equal(again.source_actions(), prior)  # float64 in the file: bit for bit
    with AssetBridgeClient(server.url, api_key=ADMIN_KEY) as client:
        client.create_library(lib_name, "tiny@1/input_map", dim=DIM, prompt_len=4)
        assert client.put_source_stats(lib_name, source, prior)["actions"] == len(prior)
        remote = RemoteLibrary(client, lib_name, bridge_timeout=5.0)
        np.testing.assert_allclose(remote.source_actions(), prior, rtol=1e-6)  # float32 on the wire
        agent = IdeaAgent(policy, remote, config=cfg)
        np.testing.assert_allclose(agent.source_actions, prior, rtol=1e-6)
        client.put_source_stats(lib_name, source)  # statistics again, no prior: the library keeps its own
        np.testing.assert_allclose(client.get_source_actions(lib_name), prior, rtol=1e-6)
        layers, actions = client.get_source(lib_name)  # both in one request
        assert np.array_equal(layers, source.astype(np.float32)) and np.array_equal(actions, remote.source_actions())
        cached = CachedRemoteLibrary(client, lib_name, tmp_path / "spool", copy_path=tmp_path / "copy.safetensors")
        try:
            np.testing.assert_allclose(cached.source_actions(), prior, rtol=1e-6)
        finally:
            cached.close()
        offline = CachedRemoteLibrary(  # a robot that boots with the server unreachable keeps the copy's
            AssetBridgeClient("http://127.0.0.1:9", retries=0), lib_name, tmp_path / "spool2",
            copy_path=tmp_path / "copy.safetensors",
        )  # fmt: skip
        try:
            np.testing.assert_allclose(offline.source_actions(), prior, rtol=1e-6)
            IdeaAgent(policy, offline, config=cfg)
        finally:
            offline.close()

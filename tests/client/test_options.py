"""The step loop's options beyond the paper: windows, excluded rows, windowed source statistics,
the entropy+KL objective, the abstention gate, the neutral start and assets fitted on labels."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from assetbridge.client import AgentConfig, HookedPolicy, IdeaAgent, LocalLibrary
from assetbridge.client.adapt import (
    fit_prompt,
    heldout_check,
    optimise_window,
    source_stats,
    stats_vector,
    window_stats,
    windowed_stats,
)
from assetbridge.client.fitted import fit_labelled_asset, fit_neutral_asset, share
from assetbridge.core import LibrarySpec, stats_w2
from tests.support.tiny_policy import DIM, LAYERS, cast, frozen_policy, hooked, observation


@pytest.fixture(scope="module")
def setup():
    net, policy = frozen_policy()
    source = source_stats(policy, [[cast(observation(1000 + s, n=6))] for s in range(64)], window=3)
    return net, policy, source


def library(tau=0.7):
    return LocalLibrary(LibrarySpec(dim=DIM, prompt_len=4, k_max=16, tau=tau, feature_space="tiny@1"))


def shifted(seed: int) -> dict:
    return cast(observation(seed, n=6, shift=1.0, scale=1.8))


def test_the_window_pools_the_last_w_steps_and_optimises_once_per_window(setup):
    _, policy, source = setup
    lib = library()
    agent = IdeaAgent(policy, lib, source, AgentConfig(window=3, steps=3, lr=1e-2, objective="entropy-kl"))
    observations = [shifted(s) for s in range(7)]
    traces = [agent.step(o).trace for o in observations]
    optimised = [t.step for t in traces if t.optimised]
    assert optimised and all(b - a >= 3 for a, b in zip(optimised, optimised[1:], strict=False))
    # what the 7th step bridged with is the statistics of steps 5-7 together
    with torch.no_grad():
        last = [policy(o, None).layers[-1].double() for o in observations[-3:]]
    expected = window_stats(last)
    assert np.allclose(expected, stats_vector(torch.cat(last)))
    submitted = [a.stats for a in lib.library.assets]
    first_window = window_stats([policy(o, None).layers[-1].detach().double() for o in observations[:1]])
    assert np.allclose(submitted[0], first_window, atol=1e-6)  # the first optimisation happened at step 1


def test_excluded_rows_never_reach_the_statistics():
    net, _ = frozen_policy()
    base = hooked(net)
    without_first = _tiny_hooked(
        net,
        stat_rows=lambda obs: torch.arange(0, 1 + obs["candidates"].shape[0]),  # the instruction row too
        exclude_rows=lambda obs: torch.tensor([1]),  # ... but not the first candidate
    )
    o = cast(observation(3, n=5))
    with torch.no_grad():
        full, cut = base(o, None), without_first(o, None)
    assert cut.layers[0].shape == (5, DIM)  # rows 0, 2, 3, 4, 5
    assert torch.allclose(cut.layers[-1][1:], full.layers[-1][1:])  # candidates 2..5 are the same tokens
    assert torch.allclose(cut.logits, full.logits)  # the decision does not change


def test_windowed_source_statistics_average_per_window_statistics(setup):
    _, policy, _ = setup
    trajectories = [[cast(observation(50 + s, n=4))] for s in range(6)]
    got = source_stats(policy, trajectories, window=2)
    with torch.no_grad():
        steps = [[t.double() for t in policy(o, None).layers] for (o,) in trajectories]
    for layer in range(LAYERS):
        per = [steps[i][layer] for i in range(6)]
        expected = np.mean([window_stats(per[i : i + 2]) for i in (0, 2, 4)], axis=0)
        assert np.allclose(got[layer], expected, atol=1e-6)
    pooled = source_stats(policy, trajectories)
    assert not np.allclose(pooled, got)  # the paper's pooling includes between-step variance


def test_windowed_stats_drops_a_short_tail_and_refuses_nonsense():
    steps = [torch.randn(3, 4, dtype=torch.float64) for _ in range(5)]
    assert np.allclose(windowed_stats(steps, 4), window_stats(steps[:4]))  # 1 of 4 left over: dropped
    with pytest.raises(ValueError, match="window"):
        windowed_stats(steps, 0)


def test_the_objective_moves_the_prompt_only(setup):
    net, policy, source = setup
    before = [p.clone() for p in net.parameters()]
    init = torch.zeros(4, DIM, dtype=torch.float64)
    alpha = torch.full((LAYERS,), 1 / LAYERS, dtype=torch.float64)
    for objective in ("entropy-kl", "discrepancy"):
        out = optimise_window(
            policy,
            [shifted(s) for s in range(3)],
            init,
            torch.as_tensor(source, dtype=torch.float64),
            alpha,
            objective,
            5,
        )
        assert not torch.allclose(out.prompt, init)
        assert all(p.grad is None and not p.requires_grad for p in net.parameters())
    assert all(torch.equal(a, b) for a, b in zip(before, net.parameters(), strict=True))
    with pytest.raises(ValueError, match="objective"):
        optimise_window(policy, [shifted(0)], init, torch.as_tensor(source, dtype=torch.float64), alpha, "bogus", 1)


def test_the_gate_abstains_far_from_the_library_and_bridges_near_it(setup):
    _, policy, source = setup
    lib = library()
    near = shifted(7)
    with torch.no_grad():
        address = stats_vector(policy(near, None).layers[-1])
    prompt = np.full((4, DIM), 0.3, np.float32)
    lib.submit(prompt, address, 0.1)
    agent = IdeaAgent(policy, lib, source, AgentConfig(gate=0.5, adapt=False))
    covered = agent.step(near).trace
    assert covered.covered and not covered.abstained and covered.gate < 0.5
    assert covered.dp is None  # with a gate the paper's d_p test is not run
    far = cast(observation(8, n=6, shift=-3.0, scale=0.3))
    agent.forget()
    refused = agent.step(far).trace
    with torch.no_grad():
        plain = int(torch.argmax(policy(far, None).logits))
    assert refused.abstained and not refused.covered and refused.action == plain and not refused.optimised
    with torch.no_grad():
        target = stats_vector(policy(far, None).layers[-1])
    assert refused.gate == pytest.approx(lib.bridge(target).residual / stats_w2(target, source[-1]), rel=1e-5)


def test_agent_config_refuses_bad_options():
    for bad in (dict(window=0), dict(gate=0.0), dict(objective="x"), dict(init="x")):
        with pytest.raises(ValueError):
            AgentConfig(**bad)


def test_a_neutral_start_needs_the_prompt(setup):
    _, policy, source = setup
    with pytest.raises(ValueError, match="neutral_prompt"):
        IdeaAgent(policy, library(), source, AgentConfig(init="neutral"))


def _teacher(policy, observations):
    """Labels a fixed different network would choose: something the frozen policy gets partly wrong."""
    _, other = frozen_policy(seed=5)
    with torch.no_grad():
        return [int(torch.argmax(other(o, None).logits)) for o in observations]


def test_a_prompt_fitted_on_labels_learns_them_and_is_shared_only_if_it_helps(setup):
    _, policy, _ = setup
    train = [shifted(100 + s) for s in range(40)]
    held = [shifted(200 + s) for s in range(20)]
    labels, held_labels = _teacher(policy, train), _teacher(policy, held)
    fitted = fit_prompt(policy, train, labels, 4, epochs=25, batch_size=8, lr=5e-2)
    assert fitted.losses[-1] < fitted.losses[0]
    fit_check = heldout_check(policy, fitted.prompt, train, labels)
    assert fit_check.accuracy > fit_check.plain_accuracy  # it learned the labelled steps
    asset = fit_labelled_asset(
        policy, list(zip(train, labels, strict=True)), list(zip(held, held_labels, strict=True)), 4, 3, epochs=25
    )
    assert asset.prompt.shape == (4, DIM) and asset.stats.shape == (2 * DIM,)
    assert asset.uncertainty == pytest.approx(asset.heldout.loss)
    lib = library()
    action = share(lib, asset)
    assert (action is not None) == asset.heldout.helps
    assert lib.library.size == (1 if asset.heldout.helps else 0)


def test_a_prompt_that_does_not_beat_the_plain_policy_is_not_shared(setup):
    _, policy, _ = setup
    steps = [shifted(300 + s) for s in range(12)]
    with torch.no_grad():
        own = [int(torch.argmax(policy(o, None).logits)) for o in steps]
    wrong = [(a + 1) % 6 for a in own]  # labels that contradict the policy everywhere
    asset = fit_labelled_asset(
        policy, list(zip(steps, wrong, strict=True)), list(zip(steps, own, strict=True)), 4, 3, epochs=10, lr=5e-2
    )
    assert not asset.shareable and share(library(), asset) is None


def test_the_neutral_asset_keeps_the_decisions(setup):
    _, policy, _ = setup
    observations = [cast(observation(400 + s, n=5)) for s in range(30)]
    neutral = fit_neutral_asset(policy, observations, 4, 3, epochs=20)
    assert neutral.heldout.accuracy == 1.0  # agrees with pi_0 on the held-out fifth


def _tiny_hooked(net, **options):
    """tiny_policy.hooked with adapter options of the step loop's."""
    return HookedPolicy(
        net,
        run=lambda model, obs: model(obs["candidates"], obs["instruction"]),
        logits=lambda output, obs: output,
        inject="layers.0",
        watch=[f"layers.{i}" for i in range(LAYERS)],
        strip=f"layers.{LAYERS - 1}",
        candidate_rows=lambda obs: torch.arange(1, 1 + obs["candidates"].shape[0]),
        dim=DIM,
        **options,
    )


def _token_map_policy(net):
    return _tiny_hooked(net, asset="token_map")


def test_a_token_map_asset_is_the_identity_at_zero_and_maps_only_the_watched_rows():
    net, plain = frozen_policy()
    mapped = _token_map_policy(net)
    o = shifted(11)
    with torch.no_grad():
        base = plain(o, None)
        same = mapped(o, torch.zeros(4, DIM, dtype=torch.float64))
        assert torch.allclose(same.logits, base.logits) and len(same.layers) == LAYERS
        asset = torch.zeros(4, DIM, dtype=torch.float64)
        asset[1] = 0.5  # a shift b of every candidate token
        moved = mapped(o, asset)
    assert not torch.allclose(moved.logits, base.logits)
    assert moved.layers[0].shape == base.layers[0].shape  # no rows added, none stripped
    # the map acts on the candidate rows of the first layer's input, not on the instruction row
    seen = {}
    handle = net.layers[0].register_forward_hook(lambda m, args, out: seen.setdefault("x", args[0].clone()))
    with torch.no_grad():
        mapped(o, asset)
    handle.remove()
    x = seen["x"][0]
    with torch.no_grad():
        raw_instruction = net.instruction(o["instruction"])
        raw_candidates = net.visual(o["candidates"])
    assert torch.allclose(x[0], raw_instruction) and torch.allclose(x[1:], raw_candidates + 0.5)
    with pytest.raises(ValueError, match="4 rows"):
        mapped(o, torch.zeros(3, DIM, dtype=torch.float64))
    with pytest.raises(ValueError, match="asset"):
        HookedPolicy(
            net,
            run=None,
            logits=None,
            inject="layers.0",
            watch=["layers.0"],
            strip="layers.0",
            candidate_rows=None,
            dim=DIM,
            asset="adapter",
        )


def test_a_token_map_fitted_on_labels_moves_only_the_asset_and_bridges_like_a_prompt(setup):
    net, _, _ = setup
    policy = _token_map_policy(net)
    train = [shifted(500 + s) for s in range(30)]
    labels = _teacher(policy, train)
    before = [p.clone() for p in net.parameters()]
    fitted = fit_prompt(policy, train, labels, 4, epochs=15, batch_size=8, lr=1e-2)
    assert fitted.losses[-1] < fitted.losses[0]
    assert all(torch.equal(a, b) for a, b in zip(before, net.parameters(), strict=True))
    lib = library()
    with torch.no_grad():
        address = stats_vector(policy(train[0], None).layers[-1])
    lib.submit(fitted.prompt.float().numpy(), address, 0.1)
    lib.submit(np.zeros((4, DIM), np.float32), address + 5.0, 0.0)
    bridge = lib.bridge(address)
    assert np.allclose(bridge.prompt, sum(bridge.weights[a.id] * a.prompt for a in lib.library.assets))


class _Counting:
    """The policy, with a count of its forwards and of the prompts it was given."""

    def __init__(self, policy):
        self.policy, self.calls, self.prompts = policy, 0, []

    def __getattr__(self, name):
        return getattr(self.policy, name)

    def __call__(self, observation, prompt):
        self.calls += 1
        self.prompts.append(prompt)
        return self.policy(observation, prompt)


def test_reuse_acts_with_the_last_prompt_for_r_steps_at_one_forward_each(setup):
    """With reuse R, the prompt a covered (or optimised) step acted with acts for the next R - 1
    steps: one prompted forward each, no statistics, no bridge, no submission; then the loop
    decides anew. forget() ends a reuse early."""
    _, policy, source = setup
    lib = library(tau=1e9)  # every bridge covers
    counted = _Counting(policy)
    agent = IdeaAgent(counted, lib, source, AgentConfig(reuse=3, steps=2, lr=1e-2))
    first = agent.step(shifted(0)).trace  # an empty library: optimised and submitted
    assert first.optimised and not first.reused and lib.library.size == 1
    acted, first_reused = counted.prompts[-1], len(counted.prompts)
    traces, calls = [], []
    for s in range(1, 7):
        before = counted.calls
        traces.append(agent.step(shifted(s)).trace)
        calls.append(counted.calls - before)
    assert [t.reused for t in traces] == [True, True, False, True, True, False]
    assert calls == [1, 1, 2, 1, 1, 2]  # a decided step: unprompted (statistics) + bridged forward
    assert all(t.bridge_weights == {} and t.d0 is None for t in traces if t.reused)
    assert traces[2].covered and traces[2].bridge_weights and lib.library.size == 1  # nothing new submitted
    reused = counted.prompts[first_reused]  # the first reused step's one forward: the prompt the first step acted with
    assert reused is not None and torch.equal(reused, acted)
    agent.step(shifted(7))  # reusing traces[5]'s bridged prompt
    agent.forget()
    assert not agent.step(shifted(8)).trace.reused
    with pytest.raises(ValueError, match="reuse"):
        AgentConfig(reuse=0)

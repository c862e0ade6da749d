"""The adaptation pieces against independent computations on a real torch policy."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from assetbridge.client.adapt import (
    decay_alpha,
    discrepancy,
    entropy,
    feature_stats,
    fisher_traces,
    layer_discrepancies,
    layer_moments,
    optimise_prompt,
    source_stats,
    stats_vector,
    update_alpha,
    window_stats,
)
from tests.support.tiny_policy import cast, frozen_policy, observation


def test_feature_stats_are_mean_and_unbiased_std_plus_eps():
    tokens = np.random.default_rng(0).normal(size=(7, 5))
    mean, std = feature_stats(torch.tensor(tokens))
    np.testing.assert_allclose(mean.numpy(), tokens.mean(0))
    np.testing.assert_allclose(std.numpy(), np.sqrt(tokens.var(0, ddof=1) + 1e-6))
    np.testing.assert_allclose(
        stats_vector(tokens), np.r_[tokens.mean(0), np.sqrt(tokens.var(0, ddof=1) + 1e-6)], rtol=1e-6
    )
    with pytest.raises(ValueError, match="at least 2"):
        feature_stats(torch.zeros(1, 5))


def brute_force_fisher(net, obs, layer: int) -> float:
    """Tr F_l from the full Jacobian of log pi w.r.t. the candidate tokens of layer `layer`,
    re-running the network from that layer on (no hooks, no batched backward)."""
    with torch.no_grad():
        x = torch.cat([net.instruction(obs["instruction"])[None], net.visual(obs["candidates"])])[None]
        for lay in net.layers[: layer + 1]:
            x = lay(x)

    def logp_of(z):
        y = torch.cat([x[:, :1], z[None]], dim=1)
        for lay in net.layers[layer + 1 :]:
            y = lay(y)
        return torch.log_softmax(net.head(y[0, 1:]).squeeze(-1), dim=-1)

    z = x[0, 1:].clone()
    jac = torch.autograd.functional.jacobian(logp_of, z)  # (N_actions, N, C)
    probs = logp_of(z).exp()
    return float((probs * jac.pow(2).flatten(1).sum(1)).sum())


def test_exact_fisher_matches_a_brute_force_jacobian():
    net, policy = frozen_policy()
    obs = cast(observation(3, n=6))
    out = policy(obs)
    traces = fisher_traces(out.logits, out.layers, "exact")
    for layer in range(len(net.layers)):
        assert float(traces[layer]) == pytest.approx(brute_force_fisher(net, obs, layer), rel=1e-5)


def test_sampled_fisher_is_unbiased():
    _, policy = frozen_policy()
    obs = cast(observation(4, n=5))
    out = policy(obs)
    exact = fisher_traces(out.logits, out.layers, "exact")
    g = torch.Generator().manual_seed(0)
    draws = torch.stack([fisher_traces(out.logits, out.layers, "sampled", g) for _ in range(3000)])
    mean, stderr = draws.mean(0), draws.std(0) / np.sqrt(len(draws))
    assert torch.all((mean - exact).abs() < 4 * stderr + 1e-12), (mean, exact, stderr)


def test_argmax_fisher_is_the_most_likely_actions_gradient_norm():
    _, policy = frozen_policy()
    obs = cast(observation(5))
    out = policy(obs)
    logp = torch.log_softmax(out.logits, -1)
    a = int(torch.argmax(logp))
    grads = torch.autograd.grad(logp[a], out.layers, retain_graph=True)
    expected = torch.stack([gr.pow(2).sum() for gr in grads])
    torch.testing.assert_close(fisher_traces(out.logits, out.layers, "argmax"), expected)


def test_soft_label_cross_entropy_gradient_is_zero_so_fisher_is_not_that():
    """Why `exact` sums per-action gradients: the gradient of the expected log-prob is zero."""
    _, policy = frozen_policy()
    out = policy(cast(observation(6)))
    logp = torch.log_softmax(out.logits, -1)
    soft = -(logp.exp().detach() * logp).sum()
    (grad,) = torch.autograd.grad(soft, out.layers[-1], retain_graph=True)
    assert grad.abs().max() < 1e-12
    assert fisher_traces(out.logits, out.layers)[-1] > 1e-6


def test_alpha_update_is_the_normalised_ema():
    alpha = torch.full((4,), 0.25, dtype=torch.float64)
    traces = torch.tensor([1.0, 1.0, 2.0, 0.0], dtype=torch.float64)
    new = update_alpha(alpha, traces, beta=0.1)
    torch.testing.assert_close(new, 0.9 * alpha + 0.1 * traces / 4)
    assert float(new.sum()) == pytest.approx(1.0)
    torch.testing.assert_close(update_alpha(alpha, torch.zeros(4, dtype=torch.float64)), alpha)
    d = decay_alpha(3, 0.5)
    assert d.tolist() == pytest.approx([1 / 7, 2 / 7, 4 / 7])


def test_optimised_prompt_lowers_the_discrepancy_from_its_start():
    _, policy = frozen_policy()
    shifted = cast(observation(7, n=6, shift=1.5, scale=2.0))
    source = torch.tensor(source_stats(policy, [[cast(observation(s, n=6))] for s in range(32)]), dtype=torch.float64)
    alpha = torch.full((3,), 1 / 3, dtype=torch.float64)
    init = torch.zeros(4, 16, dtype=torch.float64)
    result = optimise_prompt(policy, shifted, init, source, alpha, steps=50, lr=3e-2)
    with torch.no_grad():
        start = float(discrepancy(policy(shifted, init).layers, source, alpha))
    assert result.losses[0] == pytest.approx(start)
    assert result.losses[-1] < 0.9 * start
    assert result.prompt.shape == (4, 16) and not result.prompt.requires_grad


def test_source_stats_pool_every_candidate_token_of_every_step():
    _, policy = frozen_policy()
    trajectories = [[cast(observation(10 * t + s, n=3 + s)) for s in range(3)] for t in range(5)]
    stats = source_stats(policy, trajectories, limit=4)
    with torch.no_grad():
        pooled = [torch.cat([policy(o).layers[m] for traj in trajectories[:4] for o in traj]) for m in range(3)]
    np.testing.assert_allclose(stats, np.stack([stats_vector(p) for p in pooled]), rtol=1e-6)
    assert stats.shape == (3, 32)


def test_layer_discrepancy_is_mean_plus_std_distance():
    tokens = torch.randn(6, 4, dtype=torch.float64)
    source = torch.zeros(1, 8, dtype=torch.float64)
    mean, std = feature_stats(tokens)
    expected = torch.linalg.vector_norm(mean) + torch.linalg.vector_norm(std)
    torch.testing.assert_close(layer_discrepancies([tokens], source)[0], expected)


def test_entropy_of_uniform_logits_is_log_n():
    assert entropy(torch.zeros(8)) == pytest.approx(np.log(8))


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_layers_of_one_shape_reduced_together_equal_each_layer_alone(dtype):
    """layer_discrepancies reduces a stack of same-shaped layers at once: the same values and the
    same gradients as one layer at a time, and still a clear error for a single token."""
    g = torch.Generator().manual_seed(0)
    layers = [torch.randn(7, 16, generator=g, dtype=dtype, requires_grad=True) for _ in range(4)]
    source = torch.randn(4, 32, generator=g, dtype=torch.float64)
    together = layer_discrepancies(layers, source)
    alone = torch.stack([layer_discrepancies([t], source[m : m + 1])[0] for m, t in enumerate(layers)])
    torch.testing.assert_close(together, alone, rtol=0, atol=0)
    weights = torch.arange(1.0, 5.0, dtype=torch.float64)
    (g_together,) = torch.autograd.grad(together @ weights, layers[2])
    (g_alone,) = torch.autograd.grad(alone @ weights, layers[2])
    torch.testing.assert_close(g_together, g_alone)
    with pytest.raises(ValueError, match="at least 2"):
        layer_discrepancies([t[:1] for t in layers], source)


@pytest.mark.parametrize("ragged", [False, True])
def test_layer_moments_are_each_layers_feature_stats_and_the_last_is_the_bridges_target(ragged):
    """layer_moments, stacked (one shape) or layer by layer (ragged), gives each layer's feature_stats;
    the agent's bridge target, read from the same reduction, is window_stats of the last layer's rows."""
    g = torch.Generator().manual_seed(1)
    layers = [torch.randn(7 + (m if ragged else 0), 16, generator=g, dtype=torch.float64) for m in range(4)]
    mean, std = layer_moments(layers)
    for m, tokens in enumerate(layers):
        expected_mean, expected_std = feature_stats(tokens)
        torch.testing.assert_close(mean[m], expected_mean, rtol=0, atol=1e-15)
        torch.testing.assert_close(std[m], expected_std, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(torch.cat([mean[-1], std[-1]]).float().numpy(), window_stats([layers[-1]]))

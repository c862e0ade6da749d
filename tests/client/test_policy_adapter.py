"""HookedPolicy plugs a stock torch model in without editing it."""

from __future__ import annotations

import pytest
import torch

from assetbridge.client import HookedPolicy
from tiny_policy import FusionNet, cast, frozen_policy, observation


def test_without_prompt_the_adapter_changes_nothing():
    net, policy = frozen_policy()
    obs = cast(observation(0))
    out = policy(obs)
    torch.testing.assert_close(out.logits, net(obs["candidates"], obs["instruction"]))
    assert [t.shape for t in out.layers] == [(5, 16)] * 3


def test_prompt_rows_are_appended_then_stripped_before_the_head():
    net, policy = frozen_policy()
    obs = cast(observation(1, n=4))
    prompt = torch.randn(4, 16, dtype=torch.float64)
    seen = []
    handle = net.layers[1].register_forward_pre_hook(lambda m, args: seen.append(args[0].shape))
    out = policy(obs, prompt)
    handle.remove()
    assert seen == [(1, 1 + 4 + 4, 16)]  # instruction + candidates + prompt inside the fusion
    assert out.logits.shape == (4,)  # the head sees candidates only
    assert not torch.allclose(out.logits, policy(obs).logits)  # and the prompt matters
    assert all(t.shape == (4, 16) for t in out.layers)
    # hooks are removed afterwards
    torch.testing.assert_close(policy(obs).logits, net(obs["candidates"], obs["instruction"]))


def test_gradients_reach_the_prompt_and_the_watched_tokens():
    _, policy = frozen_policy()
    obs = cast(observation(2))
    prompt = torch.zeros(4, 16, dtype=torch.float64, requires_grad=True)
    out = policy(obs, prompt)
    out.logits.sum().backward(retain_graph=True)
    assert prompt.grad is not None and prompt.grad.abs().sum() > 0
    grads = torch.autograd.grad(out.logits.sum(), out.layers)
    assert all(g.abs().sum() > 0 for g in grads)


def test_extend_hook_can_grow_masks():
    net, _ = frozen_policy()
    calls = []

    def extend(args, kwargs, length):
        calls.append(length)
        return args, kwargs

    policy = HookedPolicy(
        net,
        run=lambda m, o: m(o["candidates"], o["instruction"]),
        logits=lambda out, o: out,
        inject="layers.0",
        watch=["layers.2"],
        strip="layers.2",
        candidate_rows=lambda o: torch.arange(1, 6),
        dim=16,
        extend=extend,
    )
    policy(cast(observation(3)), torch.zeros(2, 16, dtype=torch.float64))
    assert calls == [2] and policy.num_layers == 1


def test_unknown_module_names_are_refused():
    with pytest.raises(ValueError, match="layers.9"):
        HookedPolicy(
            FusionNet(),
            run=lambda m, o: m(**o),
            logits=lambda out, o: out,
            inject="layers.0",
            watch=["layers.9"],
            strip="layers.2",
            candidate_rows=lambda o: torch.arange(1, 3),
            dim=16,
        )

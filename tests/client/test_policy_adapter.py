"""HookedPolicy plugs a stock torch model in without editing it."""

from __future__ import annotations

import os

import pytest
import torch

from assetbridge.client import HookedPolicy
from tests.support.tiny_policy import FusionNet, cast, frozen_policy, observation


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


# the tiny model's hooks, one watched layer
ONE_LAYER = dict(
    run=lambda m, o: m(o["candidates"], o["instruction"]),
    logits=lambda out, o: out,
    inject="layers.0",
    watch=["layers.2"],
    strip="layers.2",
    candidate_rows=lambda o: torch.arange(1, 6),
    dim=16,
)


def test_extend_hook_can_grow_masks():
    net, _ = frozen_policy()
    calls = []

    def extend(args, kwargs, length):
        calls.append(length)
        return args, kwargs

    policy = HookedPolicy(net, **ONE_LAYER, extend=extend)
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


class GraphLayer(torch.nn.Module):
    """One fusion layer with DUET's call shape: (text, text mask, nodes, node mask, graph_sprels)."""

    def __init__(self, dim):
        super().__init__()
        self.cross = torch.nn.MultiheadAttention(dim, 2, batch_first=True)
        self.self_att = torch.nn.MultiheadAttention(dim, 2, batch_first=True)

    def forward(self, txt, txt_mask, nodes, node_mask, graph_sprels=None):
        x = nodes + self.cross(nodes, txt, txt, key_padding_mask=~txt_mask)[0]
        bias = graph_sprels.repeat_interleave(2, 0) if graph_sprels is not None else None
        padding = torch.zeros(node_mask.shape, dtype=x.dtype, device=x.device).masked_fill(~node_mask, float("-inf"))
        return x + self.self_att(x, x, x, key_padding_mask=padding, attn_mask=bias)[0]


class GraphEncoder(torch.nn.Module):
    def __init__(self, dim=16, layers=2):
        super().__init__()
        self.x_layers = torch.nn.ModuleList(GraphLayer(dim) for _ in range(layers))

    def forward(self, txt, txt_mask, nodes, node_mask, graph_sprels=None):
        for layer in self.x_layers:
            nodes = layer(txt, txt_mask, nodes, node_mask, graph_sprels)
        return nodes


class GraphNav(torch.nn.Module):
    def __init__(self, dim=16):
        super().__init__()
        self.encoder = GraphEncoder(dim)
        self.head = torch.nn.Linear(dim, 1)

    def forward(self, batch):
        nodes = self.encoder(
            batch["txt"], batch["txt_mask"], batch["nodes"], batch["node_mask"], graph_sprels=batch["sprels"]
        )
        return self.head(nodes).squeeze(-1).masked_fill(~batch["node_mask"], float("-inf"))


def extend_duet_style(args, kwargs, length):
    """Grow the node mask with valid entries and the graph distances with zero bias."""
    txt, txt_mask, nodes, node_mask = args
    ones = torch.ones(node_mask.shape[0], length, dtype=torch.bool, device=node_mask.device)
    node_mask = torch.cat([node_mask, ones], 1)
    sprels = torch.nn.functional.pad(kwargs["graph_sprels"], (0, length, 0, length))
    return (txt, txt_mask, nodes, node_mask), {**kwargs, "graph_sprels": sprels}


def test_duet_shaped_model_with_masks_and_graph_distances():
    """On the CPU, or on ASSETBRIDGE_TEST_DEVICE (benchmarks/device_check.sh sets cuda)."""
    device = torch.device(os.environ.get("ASSETBRIDGE_TEST_DEVICE", "cpu"))
    torch.manual_seed(0)
    net = GraphNav().double().eval().to(device)
    n = 6
    batch = {
        "txt": torch.randn(1, 5, 16, dtype=torch.float64),
        "txt_mask": torch.ones(1, 5, dtype=torch.bool),
        "nodes": torch.randn(1, n, 16, dtype=torch.float64),
        "node_mask": torch.tensor([[True] * (n - 1) + [False]]),
        "sprels": torch.randn(1, n, n, dtype=torch.float64),
    }
    batch = {k: v.to(device) for k, v in batch.items()}
    policy = HookedPolicy(
        net,
        run=lambda m, b: m(b),
        logits=lambda out, b: out[0, : n - 1],
        inject="encoder",
        inject_arg=2,
        extend=extend_duet_style,
        watch=["encoder.x_layers.0", "encoder.x_layers.1"],
        strip="encoder",
        candidate_rows=lambda b: torch.arange(n - 1),
        dim=16,
    )
    plain = policy(batch)
    torch.testing.assert_close(plain.logits, net(batch)[0, : n - 1])
    prompted = policy(batch, torch.randn(4, 16, dtype=torch.float64))
    assert prompted.logits.shape == (n - 1,) and torch.isfinite(prompted.logits).all()
    assert not torch.allclose(prompted.logits, plain.logits)
    assert all(t.shape == (n - 1, 16) for t in prompted.layers)


def test_batch_hooks_come_together_and_without_them_a_batch_is_one_call_each():
    net, policy = frozen_policy()
    observations = [cast(observation(i)) for i in range(3)]
    prompt = torch.randn(4, 16, dtype=torch.float64)
    one_each = [policy(o, prompt).logits for o in observations]
    for got, want in zip(policy.batch_logits(observations, prompt), one_each, strict=True):
        torch.testing.assert_close(got, want)
    with pytest.raises(ValueError, match="run_batch and batch_logits come together"):
        HookedPolicy(net, **ONE_LAYER, run_batch=lambda m, batch: None)
    with pytest.raises(ValueError, match="needs batch_rows"):
        HookedPolicy(net, **ONE_LAYER, asset="token_map", run_batch=lambda m, b: None, batch_logits=lambda out, b: [])
    for got, want in zip(
        policy.batch_layers(observations, prompt), [policy(o, prompt).layers for o in observations], strict=True
    ):
        for x, y in zip(got, want, strict=True):
            torch.testing.assert_close(x, y)  # no batch_stat_rows: one call each
    with pytest.raises(ValueError, match="batch_stat_rows needs run_batch"):
        HookedPolicy(net, **ONE_LAYER, batch_stat_rows=lambda b: [])
    with pytest.raises(ValueError, match="token_dim must be 1"):
        HookedPolicy(
            net,
            **{**ONE_LAYER, "token_dim": 0},
            run_batch=lambda m, b: None,
            batch_logits=lambda out, b: [],
            batch_stat_rows=lambda b: [],
        )

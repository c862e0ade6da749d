"""The client makes its tensors where the policy computes, and feeds it its own dtype.

No accelerator here, so the test makes any tensor created without an explicit device land
on PyTorch's `meta` device (`with torch.device("meta")`): a meta tensor mixed with the
policy's CPU tensors, or read as a number, raises. A client that builds a tensor on the
default device instead of the policy's fails these tests exactly as it would fail on a GPU.
The policy also refuses inputs of another dtype than its own (float32, bfloat16).
ASSETBRIDGE_TEST_DEVICE=cuda (benchmarks/device_check.sh) puts the policy and the observations
on that device instead of the CPU: the same tests, on a GPU.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch

from assetbridge.client import AgentConfig, IdeaAgent, LocalLibrary, TentAgent
from assetbridge.client.adapt import source_stats
from assetbridge.client.fitted import fit_labelled_asset, fit_neutral_asset
from assetbridge.core import LibrarySpec
from tests.support.tiny_policy import DIM, LAYERS, FusionNet, hooked, observation

DEVICE = torch.device(os.environ.get("ASSETBRIDGE_TEST_DEVICE", "cpu"))  # where the policy computes


class StrictNet(FusionNet):
    """Asserts that every input and every injected token arrives in the network's dtype and on its device."""

    def forward(self, candidates: torch.Tensor, instruction: torch.Tensor) -> torch.Tensor:
        own = self.head.weight
        for x in (candidates, instruction):
            assert x.device == own.device and x.dtype == own.dtype, (x.device, x.dtype, own.device, own.dtype)
        return super().forward(candidates, instruction)


def strict_policy(dtype: torch.dtype):
    net = StrictNet().to(device=DEVICE, dtype=dtype).eval()
    for p in net.parameters():
        p.requires_grad_(False)

    def check_injected(_module, args):
        assert args[0].dtype == dtype and args[0].device.type == DEVICE.type, (args[0].dtype, args[0].device)

    net.layers[0].register_forward_pre_hook(check_injected)  # after the prompt is appended
    return hooked(net)


def obs(seed: int, dtype: torch.dtype, shift: float = 0.0) -> dict:
    return {k: v.to(device=DEVICE, dtype=dtype) for k, v in observation(seed, shift=shift).items()}


def library() -> LocalLibrary:
    return LocalLibrary(LibrarySpec(dim=DIM, prompt_len=4, k_max=4))


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
@pytest.mark.parametrize(
    "config",
    [
        AgentConfig(steps=2),  # the paper's step: random first prompt, exact Fisher traces, then bridges
        AgentConfig(steps=2, fisher="sampled", weighting="decay", bridge_method="paper"),
        AgentConfig(steps=2, window=2, gate=2.0, objective="entropy-kl", init="neutral"),
    ],
    ids=["paper", "sampled-decay", "window-gate-neutral"],
)
def test_the_agent_makes_every_tensor_on_the_policy_device(dtype, config):
    policy = strict_policy(dtype)
    with torch.device("cpu"):  # where the policy lives
        source = source_stats(policy, [[obs(s, dtype) for s in range(3)]])
    lib = library()
    neutral = np.zeros((4, DIM), np.float32)
    walk = [obs(100 + i, dtype, shift=2.0) for i in range(4)]  # the robot's observations, on its device
    with torch.device("meta"):  # a tensor made without the policy's device lands here and fails
        agent = IdeaAgent(policy, lib, source, config, neutral_prompt=neutral)
        traces = [agent.step(o).trace for o in walk]
    assert sum(t.optimised for t in traces) >= 1 and lib.library.size >= 1
    assert all(np.isfinite(t.d0) for t in traces)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_offline_fits_and_tent_follow_the_policy_device(dtype):
    policy = strict_policy(dtype)
    steps = [(obs(s, dtype), s % 3) for s in range(12)]
    one = obs(1, dtype)
    with torch.device("meta"):
        labelled = fit_labelled_asset(policy, steps[:8], steps[8:], 4, 2, epochs=2, batch_size=4)
        neutral = fit_neutral_asset(policy, [o for o, _ in steps], 4, 2, epochs=2)
        tent = TentAgent(policy, [policy.model], lr=1e-3)
        tent.step(one)
    for asset in (labelled, neutral):
        assert asset.prompt.shape == (4, DIM) and np.isfinite(asset.prompt).all() and asset.stats.shape == (2 * DIM,)
    assert LAYERS == policy.num_layers


def test_the_meta_default_catches_a_tensor_made_without_a_device():
    """The premise of the tests above: a factory call without device= lands on meta and cannot
    meet the policy's tensors."""
    policy = strict_policy(torch.float32)
    one = obs(0, torch.float32)
    with torch.device("meta"):
        stray = torch.zeros(4, DIM)
        with pytest.raises((RuntimeError, NotImplementedError, AssertionError)):
            float(policy(one, stray).logits.sum())

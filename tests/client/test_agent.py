"""The IDEA step loop end to end on a real torch policy, locally and against a live server."""

from __future__ import annotations

import pytest
import torch

from assetbridge.client import (
    AgentConfig,
    AssetBridgeClient,
    CachedRemoteLibrary,
    IdeaAgent,
    LocalLibrary,
    RemoteLibrary,
    SourceAgent,
    TentAgent,
)
from assetbridge.client.adapt import source_stats
from assetbridge.core import LibrarySpec
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.tiny_policy import DIM, LAYERS, cast, frozen_policy, observation

FAST = AgentConfig(steps=15, lr=3e-2)


@pytest.fixture(scope="module")
def policy_and_source():
    _, policy = frozen_policy()
    source = source_stats(policy, [[cast(observation(1000 + s, n=6))] for s in range(64)])
    return policy, source


def shifted(seed: int, n: int = 6) -> dict:
    return cast(observation(seed, n=n, shift=1.0, scale=1.8))


def local_library(k_max=8):
    # tau 0.9: four prompt tokens among a handful of candidates lower this tiny policy's
    # discrepancy by ~20% in 15 steps, so the paper's 0.7 would never count as covered.
    return LocalLibrary(LibrarySpec(dim=DIM, prompt_len=4, k_max=k_max, tau=0.9, feature_space="tiny@1"))


def test_first_step_builds_an_asset_and_a_repeat_is_covered(policy_and_source):
    policy, source = policy_and_source
    library = local_library()
    agent = IdeaAgent(policy, library, source, FAST, agent_id="r1")
    first = agent.step(shifted(1)).trace
    assert first.covered is False and first.optimised and first.submitted == "added"
    assert first.d_star < first.d0 and first.uncertainty > 0 and first.optimisation_s > 0
    assert library.library.size == 1 and library.library.assets[0].agent_id == "r1"
    again = agent.step(shifted(1)).trace  # same environment: the bridge is that asset
    assert again.dp < again.d0 and again.covered is True and not again.optimised
    assert list(again.bridge_weights.values()) == [1.0] and again.bridge_served_by == "local"
    assert library.library.size == 1


def test_alpha_follows_the_fisher_rule_and_persists(policy_and_source):
    policy, source = policy_and_source
    agent = IdeaAgent(policy, local_library(), source, FAST)
    before = agent.alpha.clone()
    trace = agent.step(shifted(2)).trace
    assert not torch.allclose(agent.alpha, before) and float(agent.alpha.sum()) == pytest.approx(1.0)
    assert trace.alpha == pytest.approx(agent.alpha.tolist())
    decay = IdeaAgent(policy, local_library(), source, AgentConfig(steps=2, weighting="decay"))
    fixed = decay.alpha.clone()
    decay.step(shifted(3))
    torch.testing.assert_close(decay.alpha, fixed)


def test_a_single_candidate_skips_adaptation(policy_and_source):
    policy, source = policy_and_source
    library = local_library()
    trace = IdeaAgent(policy, library, source, FAST).step(shifted(4, n=1)).trace
    assert trace.skipped and trace.action == 0 and library.library.size == 0


@pytest.mark.parametrize("method", ["paper", "nearest", "dpcore"])
def test_bridge_variants_run_through_the_same_loop(policy_and_source, method):
    policy, source = policy_and_source
    library = local_library()
    agent = IdeaAgent(policy, library, source, AgentConfig(steps=5, lr=3e-2, bridge_method=method))
    traces = [agent.step(shifted(s)).trace for s in range(4)]
    assert library.library.size >= 1 and all(t.d0 is not None for t in traces)


def test_library_only_agent_never_optimises(policy_and_source):
    policy, source = policy_and_source
    library = local_library()
    IdeaAgent(policy, library, source, FAST).step(shifted(5))
    frozen = IdeaAgent(policy, library, source, AgentConfig(adapt=False))
    traces = [frozen.step(shifted(s)).trace for s in range(5, 9)]
    assert not any(t.optimised for t in traces) and library.library.size == 1


def test_source_and_tent_baselines(policy_and_source):
    policy, _ = policy_and_source
    obs = shifted(6)
    assert SourceAgent(policy).step(obs).action == int(torch.argmax(policy(obs).logits))
    net, tent_policy = frozen_policy(seed=0)
    tent = TentAgent(tent_policy, [net.layers], lr=1e-2, reset_each_episode=True)
    before = [p.clone() for p in tent.params]
    for s in range(3):
        tent.step(shifted(s))
    assert any(not torch.equal(p, b) for p, b in zip(tent.params, before, strict=True))
    tent.reset()
    assert all(torch.equal(p, b) for p, b in zip(tent.params, before, strict=True))


def test_source_statistics_are_required_with_the_right_shape(policy_and_source):
    policy, source = policy_and_source
    with pytest.raises(ValueError, match="source statistics"):
        IdeaAgent(policy, local_library())
    with pytest.raises(ValueError, match="shape"):
        IdeaAgent(policy, local_library(), source[:2])
    library = local_library()
    library.set_source_stats(source)
    assert IdeaAgent(policy, library).source.shape == (LAYERS, 2 * DIM)


def test_an_agent_id_the_server_would_refuse_fails_when_the_agent_is_made(policy_and_source):
    """Not at the first upload, hours into a run: the server's own rule (schemas.asset.AgentId)."""
    policy, source = policy_and_source
    with pytest.raises(ValueError, match=r"U\+000A \(line feed\) at position 5"):
        IdeaAgent(policy, local_library(), source, agent_id="robot\n7")
    with pytest.raises(ValueError, match="at most 128 characters"):
        IdeaAgent(policy, local_library(), source, agent_id="r" * 129)
    assert (
        IdeaAgent(policy, local_library(), source, agent_id="robot-7 (bâtiment B)").agent_id == "robot-7 (bâtiment B)"
    )


def test_agents_share_a_live_library_and_survive_a_server_kill(policy_and_source, tmp_path):
    policy, source = policy_and_source
    server = ServerProcess(f"sqlite:///{tmp_path / 'fleet.db'}").start()
    with server.client() as admin:
        admin.post(
            "/v1/libraries",
            json={"name": "fleet", "feature_space": "tiny@1", "dim": DIM, "prompt_len": 4, "k_max": 8, "tau": 0.9},
        )
    client = AssetBridgeClient(server.url, api_key=ADMIN_KEY, retries=0, timeout=2.0)
    client.put_source_stats("fleet", source)
    library = CachedRemoteLibrary(client, "fleet", tmp_path / "spool", bridge_timeout=0.2, retry_after=0.3)
    agent = IdeaAgent(policy, library, config=FAST, agent_id="robot-1")  # source stats come from the library
    submitted = 0
    try:
        for s in range(3):
            submitted += agent.step(shifted(100 + s)).trace.optimised
        assert library.flush(10)
        server.proc.kill()
        server.proc.wait()
        offline = [agent.step(shifted(200 + s)).trace for s in range(3)]  # keeps navigating
        submitted += sum(t.optimised for t in offline)
        assert all(t.bridge_served_by in ("cache", "none") for t in offline)
        assert all(t.network_s < 1.0 for t in offline)
        server = ServerProcess(server.database_url, port=server.port).start()
        assert library.flush(30)
        with server.client() as admin:
            info = admin.get("/v1/libraries/fleet").json()
        assert info["submissions"] == submitted and submitted >= 2
        assert agent.step(shifted(100)).trace.bridge_served_by in ("remote", "cache")
    finally:
        library.close()
        client.close()
        server.stop()


def test_two_agents_over_an_in_process_server_share_assets(policy_and_source, server, lib_name):
    policy, source = policy_and_source
    with AssetBridgeClient(server.url, api_key=ADMIN_KEY) as client:
        client.create_library(lib_name, "tiny@1", dim=DIM, prompt_len=4, k_max=8, tau=0.9)
        first = IdeaAgent(policy, RemoteLibrary(client, lib_name, bridge_timeout=5.0), source, FAST, agent_id="a")
        trace = first.step(shifted(300)).trace
        assert trace.optimised and trace.submitted == "added"
        late = IdeaAgent(policy, RemoteLibrary(client, lib_name, bridge_timeout=5.0), source, FAST, agent_id="b")
        joined = late.step(shifted(300)).trace  # the late agent starts from the shared asset
        assert joined.bridge_served_by == "remote" and joined.covered and not joined.optimised
        assert client.get_library(lib_name).submissions == 1

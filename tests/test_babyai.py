"""BabyAI-C: the level wrapper, the shifts and their public contract, the bot and the expert, the policy, the runs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from assetbridge.babyai.env import ACTIONS, EVAL_SEEDS, LEVEL, bot_demo, encode_mission, make_env, quiet_reset, tiles
from assetbridge.babyai.policy import TILES, BabyAINet
from assetbridge.babyai.run import episode_seeds, labelled_steps, run_domains
from assetbridge.babyai.shifts import FAMILIES, Domain, checked
from assetbridge.babyai.train import Trajectory, _labelled, checkpoint_path, demos, fit, load_policy, observation_at
from assetbridge.client import SourceAgent

SHIPPED = checkpoint_path(LEVEL).exists()


def test_the_view_is_an_rgb_egocentric_image_and_a_mission():
    env = make_env("GoToLocal")
    obs, _ = quiet_reset(env, 3)
    assert obs["image"].shape == (56, 56, 3) and obs["image"].dtype == np.uint8
    ids = encode_mission(obs["mission"])
    assert ids.dtype == np.int64 and len(ids) >= 4
    assert tiles(obs["image"]).shape == (TILES, 192)
    with pytest.raises(ValueError, match="outside the vocabulary"):
        encode_mission("go to the pink elephant")
    with pytest.raises(ValueError, match="unknown level"):
        make_env("GoToTheMoon")


def test_episodes_are_reproducible_per_seed_and_new_per_seed():
    a, b, c = bot_demo("GoToLocal", 11), bot_demo("GoToLocal", 11), bot_demo("GoToLocal", 12)
    assert a.mission == b.mission and np.array_equal(a.views, b.views) and np.array_equal(a.actions, b.actions)
    assert not (a.mission == c.mission and a.views.shape == c.views.shape and np.array_equal(a.views, c.views))


def test_the_bot_demonstrations_replay_to_success():
    for seed in range(20):
        demo = bot_demo("GoToLocal", seed)
        env = make_env("GoToLocal")
        quiet_reset(env, seed)
        reward, done = 0.0, False
        for a in demo.actions:
            assert not done
            _, reward, terminated, truncated, _ = env.step(int(a))
            done = terminated or truncated
        assert demo.success and done and reward > 0, seed
        assert set(demo.actions.tolist()) <= set(range(len(ACTIONS)))


@pytest.mark.parametrize(("level", "floor"), [("GoToLocal", 0.95), ("GoToObjMazeS4R2", 0.75)])
def test_the_reactive_expert_solves_the_levels_and_replays(level, floor):
    from assetbridge.babyai.expert import expert_demo

    env = make_env(level)
    results = [expert_demo(level, seed, env) for seed in range(40)]
    assert np.mean([d.success for d in results]) >= floor
    again = expert_demo(level, 7, env)
    assert np.array_equal(again.actions, results[7].actions) and np.array_equal(again.views, results[7].views)
    for d in results[:10]:
        assert d.target_tiles is not None and d.target_tiles.shape == (d.steps, TILES)
        quiet_reset(env, d.seed)
        reward = 0.0
        for a in d.actions:
            _, reward, terminated, truncated, _ = env.step(int(a))
        assert (reward > 0) == d.success


def test_target_tiles_mark_where_the_mission_target_is_drawn():
    from assetbridge.babyai.expert import expert_demo, target_tiles, visible_targets

    env = make_env("GoToLocal")
    seen = unseen = 0
    for seed in range(30):
        obs, _ = quiet_reset(env, seed)
        mask = target_tiles(env)
        assert mask.any() == bool(visible_targets(env))
        if mask.any():
            seen += 1
            view = tiles(obs["image"])
            floor = view[~mask].min(axis=1).max()  # a drawn object has saturated colour pixels
            assert all(view[i].max() > 0.4 for i in np.flatnonzero(mask)), (seed, floor)
            u = env.unwrapped
            (x, y), (vx, vy) = visible_targets(env)[0], u.relative_coords(*visible_targets(env)[0])
            assert mask[vy * 7 + vx] and u.grid.get(x, y).type in u.instrs.desc.type
        else:
            unseen += 1
    assert seen and unseen  # both cases occur on GoToLocal's first layouts
    assert expert_demo("GoToLocal", 3).target_tiles[-1].any(), "an episode ends facing a visible target"


def test_every_level_has_a_protocol_and_an_unknown_one_is_refused():
    from assetbridge.babyai.env import LEVELS
    from assetbridge.babyai.protocol import LEVEL_DOMAINS, split_domains

    assert LEVEL in LEVEL_DOMAINS and set(LEVEL_DOMAINS) <= set(LEVELS)
    for level in LEVEL_DOMAINS:
        domains = split_domains(level)
        assert not {f for f, _ in domains["val"]} & {f for f, _ in domains["test"]}, (
            "val and test families are disjoint"
        )
    with pytest.raises(ValueError, match="no BabyAI-C protocol"):
        split_domains("GoToTheMoon")


def test_a_levels_run_settings_override_the_defaults_and_can_drop_the_costly_method():
    from assetbridge.babyai.bench import BenchConfig
    from assetbridge.babyai.protocol import LEVEL_RUN

    assert BenchConfig.for_level(LEVEL) == BenchConfig(level=LEVEL)
    for level, settings in LEVEL_RUN.items():
        config = BenchConfig.for_level(level, seed=3)
        assert config.level == level and config.seed == 3
        assert all(getattr(config, name) == value for name, value in settings.items())


@pytest.mark.parametrize("family", [f for f in FAMILIES if f != "clean"])
def test_every_shift_changes_the_view_is_deterministic_and_leaves_the_grid_alone(family):
    env = make_env("GoToLocal")
    obs, _ = quiet_reset(env, 5)
    grid_before = env.unwrapped.grid.encode().copy()
    domain = Domain(family, 4, seed=7)
    out = domain(obs["image"], np.random.default_rng(0))
    again = domain(obs["image"], np.random.default_rng(0))
    assert out.shape == obs["image"].shape and out.dtype == np.uint8
    assert not np.array_equal(out, obs["image"]) and np.array_equal(out, again)
    assert np.array_equal(env.unwrapped.grid.encode(), grid_before), "a shift acts on the view only"


def test_the_shifts_in_no_family_keep_the_contract_at_every_severity_and_the_frozen_policy_picks_one():
    """benchmarks/babyai_novel_shifts.py: each of its shifts returns the view's shape in uint8 at every
    ladder level, is the same for the same seed and level, changes the view; the severity taken is the
    level whose calibration SR is nearest 50%, the milder one on a tie."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "babyai_novel_shifts.py"
    spec = importlib.util.spec_from_file_location("babyai_novel_shifts", path)
    assert spec is not None and spec.loader is not None
    novel = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(novel)

    view = bot_demo("GoToLocal", 2).views[0]
    assert not set(novel.SHIFTS) & set(FAMILIES) and set(novel.CHOOSE).isdisjoint(novel.HELD_OUT)
    for name in novel.SHIFTS:
        for level in novel.LEVELS:
            out = checked(novel.shift("GoToLocal", 0, name, level), name)(view, np.random.default_rng(1))
            again = novel.shift("GoToLocal", 0, name, level)(view, np.random.default_rng(1))
            assert np.array_equal(out, again) and not np.array_equal(out, view), (name, level)
    assert novel.pick({1: 95.0, 2: 60.0, 3: 40.0, 4: 0.0}) == 2  # 60 and 40 tie at 10 from 50: the milder
    assert novel.pick({1: 100.0, 2: 100.0, 3: 90.0, 4: 95.0}) == 3


def test_the_entropy_checks_call_is_right_only_where_the_signs_agree_and_the_effect_is_large():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "babyai_entropy_check.py"
    spec = importlib.util.spec_from_file_location("babyai_entropy_check", path)
    assert spec is not None and spec.loader is not None
    check = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(check)
    assert check.verdict(True, 30.0) == "right" and check.verdict(False, -10.0) == "right"
    assert check.verdict(False, 25.0) == "wrong" and check.verdict(True, -20.0) == "wrong"
    assert check.verdict(True, 5.0) == "no call" and check.verdict(False, None) == "no call"


def test_the_probes_null_trip_rate_counts_how_often_noise_alone_fails_the_per_domain_clause(tmp_path):
    import importlib.util
    import json
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "babyai_align_probe.py"
    spec = importlib.util.spec_from_file_location("babyai_align_probe", path)
    assert spec is not None and spec.loader is not None
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    runs = tmp_path / "probe.jsonl"
    rows = [
        {"level": "L", "split": "val", "domain": "a", "methods": {"ours": {"success": [1, 0, 1, 1]}}},
        {"level": "L", "split": "val", "domain": "a", "methods": {"v": {"success": [1, 1, 0, 1]}}},
        {
            "level": "L",
            "split": "test",
            "domain": "a",
            "methods": {"v": {"success": [0] * 4}, "ours": {"success": [1] * 4}},
        },
    ]
    runs.write_text("".join(json.dumps(r) + "\n" for r in rows))
    assert probe.paired_domains(runs, "v") == {"L": [[0.0, 1.0, -1.0, 0.0]]}
    assert probe.null_trip_rate({"L": [[0.0] * 20] * 10}) == 0.0  # no discordant episode: never trips
    # half of 20 episodes discordant in each of 20 domains: some domain falls 15 or more below by chance
    noisy = {"L": [[1.0, -1.0] * 5 + [0.0] * 10] * 20}
    assert probe.null_trip_rate(noisy, bar=10.0, draws=500) > 0.9
    assert probe.null_trip_rate(noisy, bar=45.0, draws=500) < 0.1  # all ten against it: 1 in 1,024
    with pytest.raises(ValueError, match="no domain"):
        probe.null_trip_rate({})
    # judge: the pooled paired difference and the domains harmed beyond their own interval
    both = [
        {
            "level": "L",
            "split": "val",
            "domain": d,
            "methods": {"source": {"success": [0] * 20}, "ours": {"success": o}, "v": {"success": v}},
        }  # fmt: skip
        for d, o, v in (("a", [1] * 20, [0] * 20), ("b", [0] * 20, [0] * 10 + [1] * 10))
    ]
    runs.write_text("".join(json.dumps(r) + "\n" for r in both))
    (judged,) = probe.judge(runs, "v")
    line = probe.judged_line(judged)
    assert "+50.0 (ours), +25.0 (v)" in line and "v - ours -25.0" in line
    assert "harmed: a -100.0 [-100.0, -100.0]" in line and "b " not in line.split("harmed:")[1]
    # against another baseline than our default: the roles swap, and so does the domain harmed
    (swapped,) = probe.judge(runs, "ours", against="v")
    line = probe.judged_line(swapped)
    assert "+25.0 (v), +50.0 (ours)" in line and "ours - v +25.0" in line
    assert "harmed: b -50.0" in line and "a " not in line.split("harmed:")[1]
    assert probe.paired_domains(runs, "ours", against="v") == {"L": [[1.0] * 20, [0.0] * 10 + [-1.0] * 10]}


def test_the_fixed_parts_of_a_domain_come_from_its_seed():
    view = bot_demo("GoToLocal", 2).views[0]
    rng = np.random.default_rng(0)
    a, b = Domain("warp", 3, seed=1)(view, rng), Domain("warp", 3, seed=1)(view, rng)
    assert np.array_equal(a, b)
    assert any(not np.array_equal(a, Domain("warp", 3, seed=s)(view, rng)) for s in range(2, 6))


def test_the_public_shift_api_accepts_a_user_callable_and_rejects_a_broken_one():
    def fog(image, rng):
        return (0.5 * image + 100).astype(np.uint8)

    agent = SourceAgent(BabyAINetPolicy())
    rows = run_domains(agent, {"fog": fog}, visits=1, episodes_per_visit=2)
    assert len(rows) == 2 and {r["domain"] for r in rows} == {"fog"}
    assert set(rows[0]) >= {"success", "spl", "steps", "reference", "ms", "covered", "library"}

    with pytest.raises(ValueError, match="uint8"):
        run_domains(agent, {"float": lambda image, rng: image / 255.0}, visits=1, episodes_per_visit=1)
    with pytest.raises(ValueError, match="shape"):
        run_domains(agent, {"crop": lambda image, rng: image[:28]}, visits=1, episodes_per_visit=1)
    with pytest.raises(TypeError, match="numpy array"):
        run_domains(agent, {"list": lambda image, rng: image.tolist()}, visits=1, episodes_per_visit=1)
    with pytest.raises(TypeError, match="callable"):
        checked("not a function")


def test_our_default_aligns_on_a_users_own_shift_and_acts_only_on_what_passed():
    """make_agent("ours", BenchConfig()) and run_domains with a shift of the user's own, as an independent check
    would: the alignment is a candidate at every decision and the test's verdict is what acts."""
    from assetbridge.babyai.bench import BenchConfig, make_agent

    def dim(image, rng):  # a low-light camera: no family of ours
        return (image * 0.3 + rng.integers(0, 8, size=image.shape)).astype(np.uint8)

    agent = make_agent("ours", BenchConfig())
    # BabyAI-C's default judges by the prior test, against the frozen policy's action marginal on source steps
    from assetbridge.babyai.bench import source_action_prior

    assert agent.config.accept == "prior" and agent.source_actions is not None
    np.testing.assert_allclose(agent.source_actions, source_action_prior(BenchConfig().level))
    traces = []
    step = agent.step

    def traced(o):
        result = step(o)
        traces.append(result.trace)
        return result

    agent.step = traced
    rows = run_domains(agent, {"dim": dim}, visits=1, episodes_per_visit=4)
    assert len(rows) == 4
    decided = [t for t in traces if t.scores]
    assert decided and all({"identity", "align"} <= set(t.scores) for t in decided)
    for t in decided:
        others = {k: v for k, v in t.scores.items() if k != "identity"}
        best = min(others, key=others.get)
        assert t.chosen == (best if others[best] < t.bar else "identity")
    assert [t.chosen for t in traces[: agent.config.decide_every - 1]] == ["identity"] * (agent.config.decide_every - 1)
    # each row counts the steps that acted with the library's asset
    assert sum(r["library"] for r in rows) == sum(t.from_library for t in traces)


def test_a_fleet_member_takes_the_source_statistics_and_prior_from_the_servers_library():
    """run_fleet's members read the source's statistics and action prior from the fleet's library on a live
    server (from_library=True), as robots with no source data do, and then walk as an agent given them
    locally: the statistics exactly, the prior to float32's rounding (the wire's), the same decisions."""
    from assetbridge.babyai.bench import (
        DIM,
        BenchConfig,
        fresh_library,
        make_agent,
        source_action_prior,
        source_statistics_with_inputs,
        spec,
    )
    from assetbridge.client import RemoteLibrary
    from assetbridge.digitnav.harness import fleet_server

    config = BenchConfig()
    level = config.level
    moments, prior = source_statistics_with_inputs(level), source_action_prior(level)
    local = make_agent("ours", config, fresh_library(level, "input_map"))
    with pytest.raises(ValueError, match="action prior"):  # a library without the prior cannot serve the test
        make_agent("ours", config, library_without_prior(level), from_library=True)
    with fleet_server(
        spec(level, "input_map"), moments, np.zeros((4, DIM), np.float32), moments[0], source_actions=prior
    ) as client:
        member = make_agent("ours", config, RemoteLibrary(client, "fleet"), from_library=True)
        # (the wire carries tensors as float32: the prior arrives within float32's rounding, renormalised)
        assert member.source_actions is not None
        np.testing.assert_allclose(member.source_actions, local.source_actions, rtol=1e-6)
        assert np.array_equal(member.source_inputs, local.source_inputs)
        assert np.array_equal(member.source_stats, local.source_stats)
        shift = {"dark": lambda image, rng: (image * 0.35).astype(np.uint8)}
        walked = run_domains(member, shift, level, visits=1, episodes_per_visit=3)
    alone = run_domains(local, shift, level, visits=1, episodes_per_visit=3)
    assert [(r["success"], r["steps"]) for r in walked] == [(r["success"], r["steps"]) for r in alone]


def library_without_prior(level: str):
    """A library with this level's source statistics and no action prior."""
    from assetbridge.babyai.bench import source_statistics_with_inputs, spec
    from assetbridge.client import LocalLibrary

    library = LocalLibrary(spec(level, "input_map"))
    library.set_source_stats(source_statistics_with_inputs(level))
    return library


def BabyAINetPolicy():
    from assetbridge.babyai.policy import policy

    torch.manual_seed(0)
    return policy(BabyAINet())


def test_the_policy_overfits_a_tiny_set_of_demonstrations():
    torch.manual_seed(0)
    data = demos("GoToLocal", range(6))
    samples = _labelled(data)
    net = BabyAINet()
    fit(
        net,
        samples,
        epochs=150,
        lr=3e-3,
        batch_size=len(samples),
        rng=np.random.default_rng(0),
        log=lambda _: None,
        tag="t",
    )
    with torch.no_grad():
        from assetbridge.babyai.policy import batch

        scores = net(*batch([observation_at(t, k) for t, k in samples]))
    accuracy = float((scores.argmax(1) == torch.tensor([t.labels[k] for t, k in samples])).float().mean())
    assert accuracy >= 0.95, accuracy


def test_the_wrapped_policy_exposes_tile_statistics_and_takes_both_asset_kinds():
    from assetbridge.babyai.policy import policy

    torch.manual_seed(0)
    net = BabyAINet()
    traj = Trajectory(
        encode_mission("go to the red ball"),
        views=[np.zeros((49, 192), np.uint8)] * 3,
        taken=[2, 0, 1],
        labels=[2, 0, 1],
    )
    o = observation_at(traj, 2)
    for kind in ("prompt", "token_map"):
        p = policy(net, kind)
        out = p(o)
        assert out.logits.shape == (len(ACTIONS),) and len(out.layers) == 4 and out.layers[0].shape == (TILES, 64)
        zero = p(o, torch.zeros(4, 64)).logits
        if kind == "token_map":  # the identity
            assert torch.allclose(zero, out.logits, atol=1e-5)
        moved = p(o, torch.randn(4, 64)).logits
        assert not torch.allclose(moved, out.logits)


@pytest.mark.parametrize("dtype", [torch.float32, torch.bfloat16])
def test_the_wrapped_policy_computes_on_its_networks_device_and_dtype(dtype):
    """Observations come as the environment gives them (CPU tensors) and run on the network's device
    in its dtype: a tensor made without the device lands on the meta device here and fails, as it
    would on a GPU (the check tests/client/test_device.py makes of the client)."""
    from assetbridge.babyai.policy import policy

    torch.manual_seed(0)
    net = BabyAINet()
    views = [np.random.default_rng(i).integers(0, 255, (49, 192), dtype=np.uint8) for i in range(3)]
    traj = Trajectory(encode_mission("go to the red ball"), views=views, taken=[2, 0, 1], labels=[2, 0, 1])
    o = observation_at(traj, 2)
    reference = policy(net)(o).logits
    p = policy(BabyAINet().to(dtype))
    p.model.load_state_dict({k: v.to(dtype) for k, v in net.state_dict().items()})
    prompt = torch.randn(4, 64, dtype=torch.float64)  # the client's, in its own dtype
    with torch.device("meta"):
        out = p(o, prompt)
        plain = p(o)
    assert out.logits.device.type == "cpu" and out.logits.dtype == dtype and out.layers[0].dtype == dtype
    close = 1e-6 if dtype == torch.float32 else 0.1  # bfloat16 keeps 8 bits of mantissa
    torch.testing.assert_close(plain.logits.float(), reference, atol=close, rtol=close)


@pytest.mark.parametrize("kind", ["prompt", "token_map"])
def test_a_padded_batch_gives_each_observation_its_own_logits_and_gradient(kind):
    """The fits run a minibatch as one forward (HookedPolicy.batch_logits): missions of different lengths
    and histories of 0 to 4 actions, each observation's logits and the prompt's gradient as one call each."""
    from assetbridge.babyai.policy import policy

    torch.manual_seed(0)
    p = policy(BabyAINet(), kind)
    observations = []
    for mission in ("go to the red ball", "go to a key"):
        views = [
            np.random.default_rng(len(observations) + i).integers(0, 255, (49, 192), dtype=np.uint8) for i in range(6)
        ]
        traj = Trajectory(encode_mission(mission), views=views, taken=[2, 0, 1, 2, 1, 0], labels=[0] * 6)
        observations += [observation_at(traj, t) for t in range(6)]
    assert (
        len({int((o.mission != 0).sum()) for o in observations}) == 2
        and len({o.history.shape[0] for o in observations}) == 5
    )
    prompt = (0.3 * torch.randn(4, 64, dtype=torch.float64)).requires_grad_()
    one = [p(o, prompt).logits for o in observations]
    batched = p.batch_logits(observations, prompt)
    for b, s in zip(batched, one, strict=True):
        torch.testing.assert_close(b, s, atol=2e-5, rtol=1e-5)
    mix = torch.randn(len(one) * len(ACTIONS))
    (grad_one,) = torch.autograd.grad(torch.cat(one) @ mix, prompt)
    (grad_batched,) = torch.autograd.grad(torch.cat(batched) @ mix, prompt)
    torch.testing.assert_close(grad_batched, grad_one, atol=1e-6 * float(grad_one.abs().max()), rtol=1e-4)


@pytest.mark.parametrize("kind", ["prompt", "token_map", "input_map"])
def test_a_padded_batch_gives_each_observation_its_own_watched_tokens(kind):
    """The paper's objective over a window reads the tile rows of every step from one forward
    (HookedPolicy.batch_layers), as one call each gives them."""
    from assetbridge.babyai.policy import policy

    torch.manual_seed(1)
    p = policy(BabyAINet(), kind)
    observations = []
    for mission in ("go to the red ball", "go to a key"):
        views = [np.random.default_rng(9 + i).integers(0, 255, (49, 192), dtype=np.uint8) for i in range(4)]
        traj = Trajectory(encode_mission(mission), views=views, taken=[2, 0, 1, 2], labels=[0] * 4)
        observations += [observation_at(traj, t) for t in range(4)]
    prompt = 0.3 * torch.randn(4, 64, dtype=torch.float64)
    one = [p(o, prompt).layers for o in observations]
    batched = p.batch_layers(observations, prompt)
    for b, s in zip(batched, one, strict=True):
        assert [x.shape for x in b] == [x.shape for x in s]
        for x, y in zip(b, s, strict=True):
            torch.testing.assert_close(x, y, atol=2e-5, rtol=1e-5)


def test_evaluation_and_fit_episodes_never_reuse_training_layouts():
    seeds = episode_seeds("GoToLocal/blur-4-0/0", 0, 50)
    assert min(seeds) >= EVAL_SEEDS and len(set(seeds)) == 50
    assert seeds == episode_seeds("GoToLocal/blur-4-0/0", 0, 50) and seeds != episode_seeds(
        "GoToLocal/blur-4-0/0", 1, 50
    )
    steps = labelled_steps("GoToLocal", Domain("blur", 2, 1), [3])
    assert steps and all(0 <= a < len(ACTIONS) for _, a in steps)


def test_the_shipped_policy_is_good_when_clean():
    assert SHIPPED, f"the {LEVEL} checkpoint is part of the package"
    rows = run_domains(SourceAgent(load_policy()), {"clean": Domain()}, visits=1, episodes_per_visit=60, seed=1)
    assert sum(r["success"] for r in rows) / len(rows) >= 0.85  # 97.0% on 500 layouts (reports/babyai.md)


def test_the_shipped_multi_room_policy_solves_most_clean_episodes():
    from assetbridge.babyai.env import MULTI_ROOM

    assert checkpoint_path(MULTI_ROOM).exists(), f"the {MULTI_ROOM} checkpoint is part of the package"
    rows = run_domains(
        SourceAgent(load_policy(MULTI_ROOM)), {"clean": Domain()}, MULTI_ROOM, visits=1, episodes_per_visit=40, seed=1
    )
    # 82.6% on 500 layouts (the checkpoint's metadata); the expert it imitates solves 87.5%
    assert sum(r["success"] for r in rows) / len(rows) >= 0.65


@pytest.mark.slow
def test_a_quick_benchmark_run_writes_the_report(tmp_path):
    from assetbridge.babyai.bench import main

    assert main(["--quick", "--workers", "2", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "babyai-quick.md").read_text()
    for heading in ("Gates", "Main results", "Sharing, training-free", "Fleet", "Per family", "Labelled fits", "Goals"):
        assert heading in report, heading
    assert (
        "IDEA, the paper's settings but 2 AdamW steps" in report and "(2 AdamW steps on every uncovered step)" in report
    )
    assert (tmp_path / "babyai-quick_sr_difference.png").stat().st_size > 1000
    # the cost goal is read off the in-turn walk, which repeats the main rows' outcomes
    assert "the two walked in turn, episode by episode" in report
    assert "every episode's outcome repeats the main rows'" in report


def test_agents_walked_in_turn_see_their_own_run_domains_episodes():
    """run_domains_in_turn: each agent's rows are those its own run_domains gives on the same arguments
    (episodes, views, outcomes), whatever the other agent did in between."""
    from assetbridge.babyai.bench import BenchConfig, make_agent
    from assetbridge.babyai.run import run_domains_in_turn

    def dim(image, rng):  # randomness per view: each agent must draw its own stream
        return (image * 0.35 + rng.integers(0, 6, size=image.shape)).astype(np.uint8)

    def fresh():
        return {"source": SourceAgent(load_policy(LEVEL)), "ours": make_agent("ours", BenchConfig())}

    walked = run_domains_in_turn(fresh(), {"dim": dim}, LEVEL, visits=2, episodes_per_visit=2, seed=3)
    for name, agent in fresh().items():
        alone = run_domains(agent, {"dim": dim}, LEVEL, visits=2, episodes_per_visit=2, seed=3)
        assert [(r["visit"], r["episode"], r["success"], r["steps"]) for r in walked[name]] == [
            (r["visit"], r["episode"], r["success"], r["steps"]) for r in alone
        ], name
    assert all(r["ms"] > 0 for rows in walked.values() for r in rows)
    with pytest.raises(ValueError, match="at least one agent"):
        run_domains_in_turn({}, {"dim": dim}, LEVEL)


def test_the_cost_goal_reads_the_in_turn_walk_and_says_when_it_does_not_repeat_the_main_rows():
    from assetbridge.babyai.report import _cost_goal

    def rows(ms: float, steps: int, success: bool = True) -> list[dict]:
        return [{"visit": "d#0", "episode": i, "success": success, "steps": steps, "ms": ms} for i in range(4)]

    def verdict(ok: bool) -> str:
        return "met" if ok else "NOT met"

    source, ours = rows(50.0, 10), rows(400.0, 10)  # the main rows: 8x, timed apart
    cost = {"kind": "cost", "split": "test", "source": rows(50.0, 10), "ours": rows(140.0, 10)}
    line = _cost_goal([cost], ours, source, verdict)
    assert "14.00 ms per step" in line and "2.80x" in line and line.endswith(": met.")
    assert "walked in turn" in line and "repeats the main rows'" in line
    cost["ours"] = rows(140.0, 10, success=False)  # not the main rows' outcomes
    assert "differ from the main rows'" in _cost_goal([cost], ours, source, verdict)
    line = _cost_goal([], ours, source, verdict)  # an older run without the walk: the main rows, as before
    assert "8.00x" in line and "NOT met" in line and "timed in separate tasks" in line


def test_the_report_reads_the_check_on_shifts_in_no_family_and_names_a_shift_made_worse(tmp_path):
    import json

    from assetbridge.babyai.report import _novel_goal

    def rows(successes: dict[str, list[int]]) -> list[dict]:
        return [
            {"visit": f"{shift}#{i // 5}", "episode": i % 5, "domain": shift, "success": bool(s)}
            for shift, outcomes in successes.items()
            for i, s in enumerate(outcomes)
        ]

    frozen = {"gamma": [0] * 20, "smudge": [1] * 20}
    ours = {"gamma": [1] * 20, "smudge": [0] * 20}  # the smudge made worse on every episode
    (tmp_path / "babyai_novel_shifts.md").write_text("# check\n")
    payload = {"calibration": {}, "rows": {"source": rows(frozen), "ours": rows(ours)}}
    (tmp_path / "babyai_novel_shifts.json").write_text(json.dumps(payload))
    (line,) = _novel_goal(tmp_path / "babyai.md")
    assert "2 written" in line and "pooled +0.0" in line and "smudge -100.0" in line and "NOT met" in line
    assert _novel_goal(tmp_path / "babyai-gotoobjmazes4r2.md") == []  # that level's check was not run


def test_resuming_from_an_earlier_run_takes_only_what_our_settings_cannot_change(tmp_path):
    """bench --resume-from: an earlier run's rows enter the cache only for tasks that depend on no agent
    setting of ours; a changed default (ours, the unsupervised library, the fleet) runs again."""
    import json
    from dataclasses import asdict, replace

    from assetbridge.babyai.bench import BenchConfig, _key, fit_tasks, method_tasks, seed_cache

    config = BenchConfig()
    fits = [{"kind": "fit", "split": t[1][0], "domain": t[1][1], "asset": t[1][3]} for t in fit_tasks(config)]
    rows = [
        *fits,
        *({"kind": "main", "method": m, "split": s} for m in ("source", "ours", "tent") for s in ("val", "test")),
        {"kind": "shared", "protocol": "unsupervised", "split": "test", "gate": None},
        {"kind": "fleet", "split": "test"},
    ]
    cache = tmp_path / "runs.jsonl"
    seeded = seed_cache(config, {"config": asdict(config), "results": rows}, cache)
    keys = {json.loads(line)["key"] for line in cache.read_text().splitlines()}
    assert seeded == len(keys) == len(fits) + 4  # the fits, source and tent on both splits
    tasks = {t[0] + ":" + str(t[1][0]): _key(t) for t in method_tasks(config, [])}
    assert tasks["run_method:source"] in keys and tasks["run_method:tent"] in keys
    assert tasks["run_method:ours"] not in keys and tasks["run_fleet:test"] not in keys
    assert tasks["run_unsupervised_library:test"] not in keys
    # --rerun: the frozen policy's rows run again, even where the cache already holds them
    assert seed_cache(config, {"config": asdict(config), "results": rows}, cache, rerun=("source",)) == len(fits) + 2
    keys = [json.loads(line)["key"] for line in cache.read_text().splitlines()]
    assert tasks["run_method:source"] not in keys and tasks["run_method:tent"] in keys
    with pytest.raises(ValueError, match="other settings"):
        seed_cache(replace(config, visits=3), {"config": asdict(config), "results": rows}, cache)


def test_resuming_takes_the_tasks_whose_recorded_settings_are_unchanged(tmp_path):
    """A run's JSON records each task's agent settings (agent_configs): a later --resume-from takes the tasks
    of ours whose settings are unchanged, runs the changed ones again, and --rerun names a task kind too."""
    import json
    from dataclasses import asdict

    from assetbridge.babyai.bench import BenchConfig, _key, agent_configs, method_tasks, seed_cache

    config = BenchConfig()
    rows = [
        *({"kind": "main", "method": m, "split": s} for m in ("source", "ours") for s in ("val", "test")),
        {"kind": "fleet", "split": "test"},
        {"kind": "cost", "split": "test"},
    ]
    recorded = agent_configs(config, [])
    payload = {"config": asdict(config), "results": rows, "agent_configs": recorded}
    tasks = {t[0] + ":" + str(t[1][0]): _key(t) for t in method_tasks(config, [])}

    def seeded_keys(payload, rerun=()):
        cache = tmp_path / f"runs-{len(list(tmp_path.iterdir()))}.jsonl"
        seed_cache(config, payload, cache, rerun)
        return {json.loads(line)["key"] for line in cache.read_text().splitlines()}

    keys = seeded_keys(payload)
    assert {tasks["run_method:ours"], tasks["run_fleet:test"], tasks["run_cost:test"]} <= keys
    keys = seeded_keys(payload, rerun=("cost",))  # the cost walk timed again, the rest resumed
    assert tasks["run_cost:test"] not in keys and tasks["run_method:ours"] in keys
    changed = {k: [{**c, "align_shrink": 0.75} for c in v] for k, v in recorded.items()}  # another default
    keys = seeded_keys({**payload, "agent_configs": changed})
    assert tasks["run_method:ours"] not in keys and tasks["run_fleet:test"] not in keys
    assert tasks["run_method:source"] in keys


def test_rerun_refuses_a_name_that_is_neither_a_method_nor_a_task_kind(tmp_path, capsys):
    from assetbridge.babyai.bench import main

    earlier = tmp_path / "earlier.json"
    earlier.write_text("{}")
    with pytest.raises(SystemExit):
        main(["--resume-from", str(earlier), "--rerun", "ours", "costs", "--out", str(tmp_path)])
    assert "--rerun: unknown names ['costs']" in capsys.readouterr().err
    assert not (tmp_path / ".runs-babyai.jsonl").exists()  # nothing was seeded


def test_the_kernel_spread_counts_the_episodes_a_path_changed_and_checks_each_walk_against_the_stored_report():
    """benchmarks/babyai_tent_spread.py's table, from the maze report's own rows: the native walk repeats the
    report; a path whose walk differs in one episode says so, is not the report's, and widens the range."""
    import copy
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "babyai_tent_spread.py"
    spec = importlib.util.spec_from_file_location("babyai_tent_spread", path)
    assert spec is not None and spec.loader is not None
    spread = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(spread)
    level = "GoToObjMazeS4R2"
    stored = spread.stored(level, ["test"])
    native, other = next(iter(spread.KERNEL_PATHS)), list(spread.KERNEL_PATHS)[1]
    rows = {(m, "test", native): stored[(m, "test")] for m in ("source", "tent")}
    moved = copy.deepcopy(stored[("tent", "test")])
    failed = next(i for i, r in enumerate(moved) if r["success"])
    moved[failed]["success"] = False
    rows[("tent", "test", other)] = moved
    rows[("source", "test", other)] = stored[("source", "test")]
    text = spread.render(level, ["test"], rows, 1.0, ["--level", level])
    lines = {line.split(" | ")[2]: line for line in text.splitlines() if line.startswith("| tent | test |")}
    assert lines[native].endswith("| 0 of 72 | yes |") and lines[other].endswith("| 1 of 72 | no |")
    base = 100.0 * (sum(r["success"] for r in moved) + 1 - sum(r["success"] for r in stored[("source", "test")])) / 72
    assert f"- tent, test: {base - 100 / 72:+.1f} to {base:+.1f} (2 paths)" in text


def test_the_novel_shift_seeds_pool_every_seeds_episodes_without_their_visits_colliding():
    """benchmarks/babyai_novel_seeds.py over the two stored GoToLocal runs: every seed's episodes count
    once in the pooled difference (the visits' names repeat across seeds), the pooled difference is the
    episode-weighted mean of the seeds', and a shift made worse in one seed alone is listed as such."""
    import importlib.util
    import json
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    spec = importlib.util.spec_from_file_location("babyai_novel_seeds", root / "benchmarks" / "babyai_novel_seeds.py")
    assert spec is not None and spec.loader is not None
    seeds = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(seeds)
    runs = {s: json.loads((root / "reports" / f).read_text()) for s, f in
            ((0, "babyai_novel_shifts.json"), (1, "babyai_novel_shifts-seed1.json"))}  # fmt: skip
    text, pooled_summary = seeds.render("GoToLocal", runs, {0: "a.json", 1: "b.json"}, "cmd")
    ours = text.split("## ours")[1].split("## ")[0]
    row = next(line for line in ours.splitlines() if line.startswith("| salt_pepper |")).split(" | ")
    per_seed = [float(cell.split(" ")[0]) for cell in row[3:5]]
    pooled = float(row[5].split(" ")[0])
    assert row[7] == "120" and abs(pooled - sum(per_seed) / 2) < 0.06, row  # 60 episodes a seed
    assert next(line for line in ours.splitlines() if line.startswith("| **pooled** | all |")).split(" | ")[6] == "1200"
    assert "seed 0: none; seed 1: salt_pepper." in ours
    summary = pooled_summary["methods"]["ours"]  # what the benchmark report quotes: the same pooled episodes
    assert summary["pooled"][3] == 1200 and summary["made_worse"] == [] and f"{summary['pooled'][0]:+.1f}" in ours
    # another method's run on one stream merges in; a run of another stream (other frozen episodes) does not
    align = json.loads((root / "reports" / "babyai_novel_shifts-align.json").read_text())
    assert set(seeds.merged([runs[0], align])["rows"]) == {"source", "ours", "tent", "align"}
    with pytest.raises(ValueError, match="not of one stream"):
        seeds.merged([runs[0], runs[1]])
    with pytest.raises(ValueError, match="two runs hold 'ours'"):
        seeds.merged([runs[0], runs[0]])


def test_the_robustness_table_over_seeds_keeps_seed_zero_as_stored_and_pools_fresh_seeds_apart(tmp_path, monkeypatch):
    """benchmarks/babyai_align_probe.py --seed / --robust-seeds: seed 0 draws the stored domains and
    episodes (the reports' table), a fresh seed other ones, whose rows go to a file of their own; the table
    over seeds pools every seed's episodes, keeps only domains every seed ran, and flags a domain made worse
    on one seed alone apart from the pooled verdict."""
    import importlib.util
    import json
    import zlib
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "benchmarks" / "babyai_align_probe.py"
    spec = importlib.util.spec_from_file_location("babyai_align_probe", path)
    assert spec is not None and spec.loader is not None
    probe = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(probe)
    stored = zlib.crc32(b"babyai/robust/GoToLocal/test/dark/4") % 100_000
    assert (
        probe.domain_seed("GoToLocal", "test", "dark", 4)
        == stored
        == probe.domain_seed("GoToLocal", "test", "dark", 4, 0)
    )
    assert probe.domain_seed("GoToLocal", "test", "dark", 4, 1) != stored
    assert (
        probe.episode_seed("test", "dark-4")
        == zlib.crc32(b"test/dark-4") % 10_000
        != probe.episode_seed("test", "dark-4", 2)
    )
    monkeypatch.setattr(probe, "OUT", tmp_path)
    assert (
        probe.probe_path(0).name == "babyai_align_probe.jsonl"
        and probe.probe_path(3).name == "babyai_align_probe-seed3.jsonl"
    )

    def row(domain: str, source: list[int], ours: list[int]) -> str:
        methods = {"source": {"success": source}, "ours": {"success": ours}}
        return json.dumps({"level": "L", "split": "test", "domain": domain, "methods": methods}) + "\n"

    probe.probe_path(0).write_text(
        row("a", [0] * 10, [1] * 10) + row("b", [1] * 10, [1] * 10) + row("c", [1] * 4, [0] * 4)
    )
    probe.probe_path(1).write_text(row("a", [1] * 10, [1] * 10) + row("b", [1] * 10, [0] * 6 + [1] * 4))
    text, summary = probe.robust_seeds("L", [0, 1])
    assert summary["domains"] == 2 and "| c |" not in text  # c ran on seed 0 only
    assert summary["pooled"][3] == 40 and abs(summary["pooled"][0] - 100.0 * (10 - 6) / 40) < 1e-9
    assert "seed 0: none; seed 1: b." in text and summary["made_worse"] == ["b"]  # b: -30 over 20 episodes

    # --domain-seeds: one domain over every stored seed that ran a variant there, with its test's pass rate
    probe.probe_path(2).write_text(
        json.dumps(
            {
                "level": "L",
                "split": "test",
                "domain": "a",
                "methods": {"source": {"success": [0, 0]}, "x": {"success": [1, 0], "decisions": 4, "accepted": 1}},
            }
        )
        + "\n"
    )
    assert probe.stored_seeds() == [0, 1, 2]
    text, summary = probe.domain_seeds("L", "test", ["a"])
    rows = {r["variant"]: r for r in summary["rows"]}
    assert rows["ours"]["seeds"] == [0, 1] and rows["x"]["seeds"] == [2]
    assert rows["ours"]["difference"][0] == 50.0 and rows["ours"]["difference"][3] == 20  # +10 of 20 episodes
    assert "| a | x | 2 | 2 | 0.0 | 50.0 |" in text and text.rstrip().endswith("| 25% |")


def test_the_novel_seeds_goal_line_quotes_tent_beside_ours_only_where_it_ran(tmp_path):
    """babyai.report: the goal line of the shifts in no family over seeds reads the companion's JSON; Tent's
    pooled difference is quoted beside ours where the pooled runs hold it, and the verdict is ours alone."""
    import json

    from assetbridge.babyai import report

    main = tmp_path / "babyai.md"
    main.write_text("")
    assert report._novel_seeds_line(main) == []  # no companion written
    (tmp_path / "babyai_novel_seeds.md").write_text("")
    summary = {"seeds": [0, 1], "methods": {"ours": {"pooled": [9.5, 7.6, 11.4, 3600], "made_worse": []}}}
    (tmp_path / "babyai_novel_seeds.json").write_text(json.dumps(summary))
    (line,) = report._novel_seeds_line(main)
    assert "+9.5 [+7.6, +11.4] SR over 3600 paired episodes; shifts" in line and "Tent" not in line
    assert line.endswith("none (the same bar): met.")
    summary["methods"]["tent"] = {"pooled": [-20.0, -25.0, -15.0, 3600], "made_worse": ["gamma", "invert"]}
    (tmp_path / "babyai_novel_seeds.json").write_text(json.dumps(summary))
    (line,) = report._novel_seeds_line(main)
    assert "episodes (Tent -20.0 [-25.0, -15.0], 2 shifts made worse); shifts" in line and line.endswith(": met.")


def test_the_forest_plot_draws_every_row_and_circles_only_what_was_made_worse(tmp_path):
    """babyai.report.forest_plot, the figure of the tables over seeds: a red circle on each difference made
    worse, none on the same figure where that difference's interval reaches zero."""
    from PIL import Image

    from assetbridge.babyai import report

    rows = {"a": {"ours": (5.0, 1.0, 9.0, 20), "tent": (-10.0, -15.0, -5.0, 20)}, "b": {"ours": (0.0, -2.0, 2.0, 20)}}
    report.forest_plot(rows, tmp_path / "f.png", "t")
    image = np.asarray(Image.open(tmp_path / "f.png").convert("RGB")).astype(int)
    red = (image[..., 0] > 200) & (image[..., 1] < 60) & (image[..., 2] < 60)
    report.forest_plot({**rows, "a": {**rows["a"], "tent": (-10.0, -15.0, 1.0, 20)}}, tmp_path / "g.png", "t")
    calm = np.asarray(Image.open(tmp_path / "g.png").convert("RGB")).astype(int)
    calm_red = (calm[..., 0] > 200) & (calm[..., 1] < 60) & (calm[..., 2] < 60)
    assert red.sum() > calm_red.sum() + 20  # the circle around tent's -10 on a (the dashed bar is in both)
    assert image.shape == calm.shape

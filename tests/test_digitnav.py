"""DigitNav-C: images and domains, houses and episodes, metrics, a tiny benchmark run, the demo."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from assetbridge.client import SourceAgent, StepResult, StepTrace
from assetbridge.digitnav.images import FAMILIES, Domain, digits, split_pools
from assetbridge.digitnav.navigate import run_episode, summarise
from assetbridge.digitnav.policy import observe
from assetbridge.digitnav.train import load_policy
from assetbridge.digitnav.world import StreamConfig, make_house, make_stream

TINY = StreamConfig(environments=2, rounds=2, episodes_per_visit=1)


def test_the_digits_are_real_and_the_pools_disjoint():
    images, labels = digits()
    assert images.shape == (1797, 8, 8) and images.min() == 0 and images.max() == 1
    pools = split_pools(0)
    assert sum(len(p) for p in pools.values()) == 1797
    assert not set(pools["train"]) & set(pools["unseen"]) and not set(pools["seen"]) & set(pools["unseen"])
    assert set(labels[pools["unseen"]]) == set(range(10))


@pytest.mark.parametrize("family", [f for f in FAMILIES if f not in ("clean", "camera")])
def test_every_corruption_changes_images_and_stays_in_range(family):
    images = digits()[0][:20]
    out = Domain(family, 4, seed=1).render(images, np.random.default_rng(0))
    assert out.shape == images.shape and out.dtype == np.float32
    assert 0 <= out.min() and out.max() <= 1 and not np.allclose(out, images)


def test_camera_is_a_fixed_affine_map_on_visual_tokens():
    a, b = Domain("camera", 3, seed=2).token_map(64)
    a2, b2 = Domain("camera", 3, seed=2).token_map(64)
    assert a.shape == (64, 64) and b.shape == (64,) and np.array_equal(a, a2) and np.array_equal(b, b2)
    assert Domain("blur", 3).token_map(64) is None


def test_episodes_are_unambiguous_shortest_paths():
    stream = make_stream("val_unseen", split_pools(0), seed=3, config=TINY)
    again = make_stream("val_unseen", split_pools(0), seed=3, config=TINY)
    assert [(e.path, e.instruction) for e in stream] == [(e.path, e.instruction) for e in again]  # seeded
    for ep in stream:
        house = ep.house
        assert 2 <= len(ep.instruction) <= 4
        assert house.distances_from(ep.start)[ep.goal] == len(ep.instruction)
        for u, v, digit in zip(ep.path, ep.path[1:], ep.instruction, strict=False):
            assert v in house.adjacency[u] and [house.labels[w] for w in house.adjacency[u]].count(digit) == 1
    assert {ep.house.domain.family for ep in stream} <= {"salt_pepper", "blur", "occlusion"}
    from assetbridge.digitnav.world import SPLIT_FAMILIES

    seen, unseen, test = (set(SPLIT_FAMILIES[s]) for s in ("val_seen", "val_unseen", "test_unseen"))
    assert not seen & unseen and not test & (seen | unseen)  # every split has its own corruption families


class Scripted:
    """An agent that follows the described path (oracle) or stops at once."""

    def __init__(self, episode, oracle: bool):
        self.episode, self.oracle, self.t = episode, oracle, 0

    def reset(self):
        self.t = 0

    def step(self, observation):
        ep = self.episode
        if not self.oracle or self.t >= len(ep.instruction):
            action = observation.candidates - 1  # STOP
        else:
            action = ep.house.adjacency[ep.path[self.t]].index(ep.path[self.t + 1])
        self.t += 1
        return StepResult(action, StepTrace(self.t, action, observation.candidates))


def test_metrics_of_an_oracle_and_of_stopping_at_once():
    ep = make_stream("val_seen", split_pools(0), seed=0, config=TINY)[0]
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


def test_the_shipped_policy_navigates_clean_houses():
    policy = load_policy()
    rng = np.random.default_rng(0)
    house = make_house(split_pools(0)["unseen"], Domain(), rng, "clean")
    from assetbridge.digitnav.world import episodes_in

    results = [run_episode(SourceAgent(policy), ep) for ep in episodes_in(house, 10, rng)]
    assert summarise(results)["SR"] >= 80
    out = policy(observe(episodes_in(house, 1, rng)[0], 0, 0))
    assert len(out.layers) == 4 and out.layers[0].shape[1] == 64


def test_a_tiny_benchmark_run_writes_the_report_and_plots(tmp_path):
    from assetbridge.digitnav.bench import main

    assert main(["--quick", "--workers", "2", "--quiet", "--out", str(tmp_path)]) == 0
    report = (tmp_path / "digitnav.md").read_text()
    for heading in ("Main results", "Asset transfer", "Component ablation", "Where the prompts help and hurt"):
        assert heading in report
    for plot in ("digitnav_library_coverage.png", "digitnav_d0_dp.png", "digitnav_sr_per_corruption.png"):
        assert (tmp_path / plot).stat().st_size > 1000
    assert "merged on the server" in report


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
            "--no-wait",
            "--report-dir",
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    assert "robot-2 (late)" in out.stdout and "footprint" in out.stdout and "admin key" in out.stdout
    assert (tmp_path / "demo.md").exists() and (tmp_path / "demo_coverage.png").exists()

"""The in-memory Library: budget, merge rules, counts, version, cached bridges."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from assetbridge.core import Library, LibrarySpec, gaussian_w2, merge_into, merge_libraries, solve_bridge, stack_stats
from assetbridge.core import library as library_module


def spec(**kw):
    return LibrarySpec(**{"dim": 6, "prompt_len": 2, "k_max": 4, **kw})


def random_asset(rng, dim=6, length=2):
    mean, std = rng.normal(size=dim), rng.uniform(0.5, 1.5, size=dim)
    return rng.normal(size=(length, dim)), stack_stats(mean, std), float(rng.uniform(0, 2))


def test_below_budget_submissions_are_added():
    lib = Library(spec())
    rng = np.random.default_rng(0)
    actions = [lib.submit(*random_asset(rng)).action for _ in range(4)]
    assert actions == ["added"] * 4
    assert lib.size == 4 and lib.submissions == 4 and lib.version == 4


def test_full_library_merges_into_the_nearest_asset_half_half():
    lib = Library(spec(k_max=2))
    far = stack_stats(np.full(6, 10.0), np.ones(6))
    near = stack_stats(np.zeros(6), np.ones(6))
    lib.submit(np.ones((2, 6)), far, 1.0)
    lib.submit(np.zeros((2, 6)), near, 0.0)
    query = stack_stats(np.full(6, 0.5), np.ones(6))
    out = lib.submit(np.full((2, 6), 4.0), query, 2.0)
    assert out.action == "merged" and out.asset.id == lib.assets[1].id
    merged = lib.assets[1]
    np.testing.assert_allclose(merged.prompt, 2.0)
    np.testing.assert_allclose(merged.stats[:6], 0.25)
    assert merged.uncertainty == pytest.approx(1.0) and merged.count == 2
    assert lib.size == 2 and lib.submissions == 3


def test_count_weighted_rule_weights_by_carried_submissions():
    lib = Library(spec(k_max=1, merge_rule="count_weighted"))
    lib.submit(np.zeros((2, 6)), stack_stats(np.zeros(6), np.ones(6)), 0.0, count=3)
    lib.submit(np.full((2, 6), 4.0), stack_stats(np.zeros(6), np.ones(6)), 4.0)
    asset = lib.assets[0]
    np.testing.assert_allclose(asset.prompt, 1.0)  # 3/4 * 0 + 1/4 * 4
    assert asset.uncertainty == pytest.approx(1.0) and asset.count == 4


def test_counts_sum_to_submissions_and_size_stays_within_budget():
    lib = Library(spec(k_max=3))
    rng = np.random.default_rng(2)
    for i in range(50):
        lib.submit(*random_asset(rng), count=1 + i % 3)
        assert lib.size <= 3
        assert sum(a.count for a in lib.assets) == lib.submissions
    assert lib.version == 50


def test_lowering_k_max_merges_nearest_pairs():
    lib = Library(spec(k_max=5))
    rng = np.random.default_rng(3)
    for _ in range(5):
        lib.submit(*random_asset(rng))
    stats = lib.stats_matrix()
    d = np.array(
        [
            [gaussian_w2(a[:6], a[6:], b[:6], b[6:]) if i != j else np.inf for j, b in enumerate(stats)]
            for i, a in enumerate(stats)
        ]
    )
    i, j = np.unravel_index(np.argmin(d), d.shape)
    survivor, absorbed = lib.assets[min(i, j)].id, lib.assets[max(i, j)].id
    assert lib.set_k_max(4) == 1
    ids = [a.id for a in lib.assets]
    assert survivor in ids and absorbed not in ids
    assert lib.set_k_max(2) == 2 and lib.size == 2
    assert sum(a.count for a in lib.assets) == 5


@pytest.mark.parametrize(("k_max", "stacked_max"), [(8, 128), (200, 128), (200, 4)])
def test_bridged_prompts_follow_every_change_of_the_library(k_max, stacked_max, monkeypatch):
    """The prompts a bridge mixes are the current assets' after submissions that add, merge and
    delete, and in a copy made by applied(): no stale stack of an earlier version. stacked_max = 4:
    a library past the size that keeps a stack, which mixes its support's prompts per bridge."""
    monkeypatch.setattr(library_module, "STACKED_PROMPTS_MAX_K", stacked_max)
    lib = Library(spec(k_max=k_max))
    rng = np.random.default_rng(7)
    for _ in range(6):
        lib.submit(*random_asset(rng))
    target = stack_stats(rng.normal(size=6), rng.uniform(0.5, 1.5, size=6))

    def mixed(library):
        bridge = library.bridge(target)
        return bridge.prompt, sum(
            w * a.prompt.astype(np.float64) for w, a in zip(bridge.weight_vector, library.assets, strict=True)
        )

    lib.bridge(target)  # stacks this version's prompts
    for change in range(12):
        if change % 4 == 3:
            lib.remove(lib.assets[int(rng.integers(lib.size))].id)
        else:
            prompt, stats, u = random_asset(rng)
            lib.submit(prompt * 10, stats, u)  # merges too once the budget is reached (k_max = 8)
        got, expected = mixed(lib)
        np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)
    fresh = dataclasses.replace(lib.assets[1], id="fresh", prompt=(lib.assets[1].prompt * -3).astype(np.float32))
    copy = lib.applied([(0, fresh)])
    got, expected = mixed(copy)
    np.testing.assert_allclose(got, expected, rtol=1e-6, atol=1e-6)


def test_every_answer_lists_the_current_assets_ids_after_merges_appends_and_replacements():
    """The answer's weight mapping (every asset's id, zeros included) is kept across a merge, which keeps
    the ids, and made anew after anything that changes them: an append, a deletion, a replacement
    with another id in applied()."""
    lib = Library(spec(k_max=4))
    rng = np.random.default_rng(8)
    target = stack_stats(rng.normal(size=6), rng.uniform(0.5, 1.5, size=6))

    def check(library):
        bridge = library.bridge(target)
        assert list(bridge.weights) == [a.id for a in library.assets]
        np.testing.assert_allclose(sum(bridge.weights.values()), 1.0)

    for _ in range(9):  # four appends, then merges
        lib.submit(*random_asset(rng))
        check(lib)
    lib.remove(lib.assets[2].id)
    check(lib)
    merged = dataclasses.replace(lib.assets[0], prompt=lib.assets[0].prompt * 2)
    copy = lib.applied([(0, merged), (None, dataclasses.replace(lib.assets[1], id="appended"))])
    check(copy)
    check(lib.applied([(1, dataclasses.replace(lib.assets[1], id="another"))]))
    check(lib.applied([(1, lib.assets[1])]))
    check(lib)


def test_library_bridge_equals_solve_bridge_and_mixes_prompts():
    lib = Library(spec(k_max=8))
    rng = np.random.default_rng(4)
    for _ in range(6):
        lib.submit(*random_asset(rng))
    target = stack_stats(rng.normal(size=6), rng.uniform(0.5, 1.5, size=6))
    bridge = lib.bridge(target)
    direct = solve_bridge(lib.stats_matrix(), target, [a.uncertainty for a in lib.assets], lib.spec.lam)
    np.testing.assert_allclose(bridge.weight_vector, direct.weights, atol=1e-12)
    expected_prompt = sum(
        w * a.prompt.astype(np.float64) for w, a in zip(bridge.weight_vector, lib.assets, strict=True)
    )
    np.testing.assert_allclose(bridge.prompt, expected_prompt, rtol=1e-6, atol=1e-6)
    assert bridge.objective == pytest.approx(direct.objective)
    assert bridge.version == lib.version
    assert set(bridge.weights) == {a.id for a in lib.assets}
    mixed = lib.bridge(target, weights="support")  # the assets it mixes only, in the library's order
    assert mixed.weights == {i: w for i, w in bridge.weights.items() if w > 0} and len(mixed.weights) < lib.size
    np.testing.assert_array_equal(mixed.prompt, bridge.prompt)
    assert mixed.objective == bridge.objective and not mixed.empty


def test_bridge_cache_follows_the_version():
    lib = Library(spec(k_max=8))
    rng = np.random.default_rng(5)
    lib.submit(*random_asset(rng))
    target = random_asset(rng)[1]
    first = lib.bridge(target)
    assert first.weight_vector.tolist() == [1.0]
    lib.submit(*random_asset(rng))
    second = lib.bridge(target)
    assert len(second.weights) == 2 and second.version == first.version + 1


def test_empty_library_answers_no_bridge():
    bridge = Library(spec()).bridge(np.zeros(12))
    assert bridge.empty and bridge.prompt is None and bridge.weight_vector.size == 0


def test_removing_an_asset_bumps_the_version():
    lib = Library(spec())
    rng = np.random.default_rng(6)
    asset = lib.submit(*random_asset(rng)).asset
    lib.remove(asset.id)
    assert lib.size == 0 and lib.version == 2
    with pytest.raises(KeyError):
        lib.remove(asset.id)


def test_merging_libraries_submits_heaviest_first_under_the_budget():
    rng = np.random.default_rng(7)
    a, b = Library(spec(k_max=3)), Library(spec(k_max=8))
    for i in range(5):
        b.submit(*random_asset(rng), count=i + 1)
    tally = merge_libraries(a, [b])
    assert tally == {"added": 3, "merged": 2}
    assert sorted(x.count for x in a.assets)[-1] >= 5
    assert sum(x.count for x in a.assets) == 15 == a.submissions


def test_spec_refuses_nonsense():
    with pytest.raises(ValueError):
        LibrarySpec(dim=0, prompt_len=4)
    with pytest.raises(ValueError):
        LibrarySpec(dim=4, prompt_len=4, merge_rule="average")
    with pytest.raises(ValueError):
        LibrarySpec(dim=4, prompt_len=4, lam=float("nan"))


@pytest.mark.parametrize("method", ["exact", "paper", "nearest", "dpcore"])
@pytest.mark.parametrize("bad", [float("nan"), float("inf")])
def test_a_non_finite_target_is_refused_by_every_bridge_method(method, bad):
    rng = np.random.default_rng(0)
    lib = Library(LibrarySpec(dim=4, prompt_len=2, k_max=8))
    for _ in range(3):
        lib.submit(rng.normal(size=(2, 4)), np.r_[rng.normal(size=4), rng.uniform(0.5, 1, size=4)], 0.5)
    target = np.r_[np.zeros(4), np.ones(4)]
    target[2] = bad
    with pytest.raises(ValueError, match="finite"):
        lib.bridge(target, method)
    with pytest.raises(ValueError, match="finite"):
        Library(lib.spec).bridge(target, method)  # empty library: refused too, not "empty"
    with pytest.raises(ValueError, match="finite"):
        solve_bridge(lib.stats_matrix(), target, np.full(3, 0.5), 0.4, method)


def test_star_import_of_core_gives_every_name_it_lists():
    import assetbridge.core as core

    missing = [name for name in core.__all__ if not hasattr(core, name)]
    assert missing == []


def _cut_by_brute_force(library: Library, k_max: int) -> list:
    """The k_max rule spelt out: merge the closest pair (W2, first in row-major order), repeat."""
    assets = list(library.assets)
    while len(assets) > k_max:
        stats = np.stack([a.stats for a in assets]).astype(np.float64)
        dist = np.array([[np.sum((x - y) ** 2) for y in stats] for x in stats])
        dist[np.tril_indices(len(assets))] = np.inf
        i, j = divmod(int(np.argmin(dist)), len(assets))
        absorbed = assets.pop(j)
        assets[i] = merge_into(assets[i], absorbed, library.spec.merge_rule)
    return assets


@pytest.mark.parametrize("rule", ["paper", "count_weighted"])
def test_lowering_k_max_merges_the_closest_pairs_in_turn(rule):
    rng = np.random.default_rng(12)
    lib = Library(spec(k_max=40, merge_rule=rule))
    for _ in range(40):
        lib.submit(*random_asset(rng))
    expected = _cut_by_brute_force(lib, 9)
    assert lib.set_k_max(9) == 31
    assert [(a.id, a.count) for a in lib.assets] == [(a.id, a.count) for a in expected]
    np.testing.assert_allclose(lib.stats_matrix(), np.stack([a.stats for a in expected]), rtol=1e-6)


def test_lowering_k_max_on_a_large_library_needs_no_k_by_k_by_2c_array():
    """3,000 assets of width 64: a K x K x 2C array would be 4.6 GB; the cut keeps K x K only."""
    rng = np.random.default_rng(13)
    big = LibrarySpec(dim=32, prompt_len=1, k_max=3000)
    lib = Library(big)
    for row in rng.normal(size=(3000, 64)):
        lib.submit(rng.normal(size=(1, 32)), row, 0.5)
    assert lib.set_k_max(2990) == 10 and lib.size == 2990
    assert sum(a.count for a in lib.assets) == 3000


@pytest.mark.parametrize("warm", [True, False])
def test_changes_applied_to_a_copy_match_the_same_submissions_and_leave_the_original(warm):
    """Library.applied (the server carries its committed submissions into its cache this way) gives
    the library that submitting them would, hull included, and never touches the one it copies."""
    rng = np.random.default_rng(11)
    seed = Library(spec(k_max=5))
    for _ in range(3):
        seed.submit(*random_asset(rng))
    lib = Library(seed.spec, assets=list(seed.assets), version=seed.version, submissions=seed.submissions)  # as loaded
    target = random_asset(rng)[1]
    if warm:
        lib.bridge(target)  # the hull exists and is current: the copy keeps it current
    before = (lib.version, lib.submissions, [a.stats.copy() for a in lib.assets])
    twin = Library(lib.spec, assets=list(lib.assets), version=lib.version, submissions=lib.submissions)
    changes = []
    for _ in range(6):  # two added, then four merged
        outcome = twin.submit(*random_asset(rng))
        index = None if outcome.action == "added" else twin.assets.index(outcome.asset)
        changes.append((index, outcome.asset))
    copy = lib.applied(changes)
    assert [i is None for i, _ in changes] == [True, True, False, False, False, False]
    assert (copy.version, copy.submissions, copy.size) == (twin.version, twin.submissions, twin.size)
    assert [a.id for a in copy.assets] == [a.id for a in twin.assets]
    assert (copy._hull is not None) == warm
    assert np.array_equal(copy.hull().stats, twin.hull().stats)
    assert np.array_equal(copy.hull().uncertainty, twin.hull().uncertainty)
    a, b = copy.bridge(target), twin.bridge(target)
    assert a.weights.keys() == b.weights.keys()
    np.testing.assert_allclose(a.weight_vector, b.weight_vector, atol=1e-9)
    assert a.objective == pytest.approx(b.objective, rel=1e-9)
    assert lib.version == before[0] and lib.submissions == before[1] and lib.size == 3
    assert all(np.array_equal(x.stats, y) for x, y in zip(lib.assets, before[2], strict=True))
    assert np.array_equal(
        lib.hull().stats, np.stack(before[2])
    )  # its hull too (the merges wrote rows 0-4 of the copy's)
    assert len(lib.bridge(target).weights) == 3


def test_an_action_prior_is_checked_and_renormalised_and_set_only_when_given():
    from assetbridge.core import check_action_prior

    got = check_action_prior(np.array([0.3, 0.09, 0.61], np.float32))  # off 1 by float32 rounding: renormalised
    assert got.dtype == np.float64 and got.sum() == pytest.approx(1.0, abs=1e-15)
    for bad, says in (
        ([0.5, 0.5, 0.0], "positive"),
        ([0.5, float("nan")], "finite"),
        ([0.5, 0.6], "sum to 1"),
        ([1.0], "2 to"),
        ([[0.5, 0.5]], "2 to"),
    ):
        with pytest.raises(ValueError, match=says):
            check_action_prior(bad)
    library = Library(LibrarySpec(dim=2, prompt_len=1, k_max=2))
    library.set_source_stats(np.ones((1, 4)), [0.25, 0.75])
    version = library.version
    library.set_source_stats(np.zeros((1, 4)))  # no prior given: the library keeps its own
    assert library.source_actions is not None and library.source_actions.tolist() == [0.25, 0.75]
    assert library.version == version + 1
    with pytest.raises(ValueError, match="positive"):
        library.set_source_stats(np.full((1, 4), 2.0), [1.0, 0.0])
    assert library.source_stats is not None and library.source_stats.tolist() == [[0.0] * 4]  # unchanged

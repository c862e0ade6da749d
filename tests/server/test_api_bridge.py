"""Bridges over HTTP equal core.solve_bridge on the stored assets."""

from __future__ import annotations

import re
import time

import numpy as np
import pytest

from assetbridge.core import Library, LibrarySpec, solve_bridge
from assetbridge.schemas.library_file import LibraryFile
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body, b64, decode, make_library
from tests.support.live import ADMIN_KEY, LiveServer, ServerProcess
from tests.support.stores import make_database_url


def stored(admin, library, limit=100):
    items, cursor = [], None
    while True:
        params = {"include": "tensors", "limit": limit, **({"cursor": cursor} if cursor else {})}
        page = admin.get(f"/v1/libraries/{library}/assets", params=params).json()
        items += page["items"]
        cursor = page["next_cursor"]
        if not cursor:
            break
    stats = np.stack([np.r_[decode(a["mean"]), decode(a["std"])] for a in items]).astype(np.float64)
    prompts = np.stack([decode(a["prompt"]) for a in items]).astype(np.float64)
    return [a["id"] for a in items], stats, prompts, np.array([a["uncertainty"] for a in items])


@pytest.mark.parametrize("method", ["exact", "paper"])
def test_bridge_matches_the_core_solver_and_mixes_prompts(admin, library, rng, method):
    for _ in range(4):
        admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
    mean, std = rng.normal(size=8), rng.uniform(0.5, 1.5, size=8)
    r = admin.post(f"/v1/libraries/{library}/bridge", json={"mean": b64(mean), "std": b64(std), "method": method})
    assert r.status_code == 200, r.text
    body = r.json()
    ids, stats, prompts, u = stored(admin, library)
    target = np.r_[mean.astype(np.float32), std.astype(np.float32)].astype(np.float64)
    direct = solve_bridge(stats, target, u, 0.4, method)
    weights = np.array([body["weights"][i] for i in ids])
    np.testing.assert_allclose(weights, direct.weights, atol=1e-12)
    np.testing.assert_allclose(decode(body["prompt"]), np.tensordot(weights, prompts, axes=1), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(np.r_[decode(body["mean"]), decode(body["std"])], direct.stats, rtol=1e-5, atol=1e-6)
    assert body["objective"] == pytest.approx(direct.objective, rel=1e-9)
    assert body["residual"] == pytest.approx(direct.residual, rel=1e-9)
    assert body["library_version"] == admin.get(f"/v1/libraries/{library}").json()["version"]
    assert isinstance(body["prompt"], dict)  # answered in the encoding it was asked in


def test_bridge_answers_lists_to_list_requests_and_follows_new_versions(admin, library, rng):
    admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
    q = {"mean": [0.0] * 8, "std": [1.0] * 8}
    first = admin.post(f"/v1/libraries/{library}/bridge", json=q).json()
    assert isinstance(first["prompt"], list) and len(first["weights"]) == 1
    admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
    second = admin.post(f"/v1/libraries/{library}/bridge", json={**q, "encoding": "b64"}).json()
    assert len(second["weights"]) == 2 and second["library_version"] > first["library_version"]
    assert isinstance(second["prompt"], dict)


def test_empty_library_says_so(admin, library):
    body = admin.post(f"/v1/libraries/{library}/bridge", json={"mean": [0.0] * 8, "std": [1.0] * 8}).json()
    assert body["empty"] is True and body["weights"] == {} and body["prompt"] is None


def test_bad_bridge_requests_are_422(admin, library):
    for body, field in [
        ({"mean": [0.0] * 7, "std": [1.0] * 7}, "mean"),
        ({"mean": [0.0] * 8, "std": [-1.0] * 8}, "std"),
        ({"mean": [0.0] * 8, "std": [1.0] * 8, "method": "clip"}, "method"),
        ({"mean": [0.0] * 8}, "std"),
        ({"mean": [0.0] * 8, "std": [1.0] * 8, "weights": "some"}, "weights"),
    ]:
        r = admin.post(f"/v1/libraries/{library}/bridge", json=body)
        assert r.status_code == 422 and field in map(str, r.json()["detail"][0]["loc"]), r.text


def fast_path_counts(server) -> tuple[dict[str, float], str]:
    with server.client(None) as anon:
        text = anon.get("/metrics").text
    found = dict(re.findall(r'assetbridge_bridge_fast_path_total\{outcome="(\w+)"\} ([\d.e+]+)', text))
    return {outcome: float(found.get(outcome, 0)) for outcome in ("answered", "handed_on")}, text


def one_asset_server(tmp_path, name: str, freshness: float, rng) -> LiveServer:
    """A live server on SQLite with the given BRIDGE_FRESHNESS_SECONDS and a library `name` of one asset."""
    url = f"sqlite:///{tmp_path / (name + '.db')}"
    live = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY, bridge_freshness_seconds=freshness)).start()
    try:
        with live.client() as admin:
            make_library(admin, name)
            assert admin.post(f"/v1/libraries/{name}/assets", json=asset_body(rng)).status_code == 201
    except BaseException:
        live.stop()
        raise
    return live


def test_bridges_take_the_fast_path_and_every_refusal_is_the_routes_own(tmp_path, rng):
    """server/routes/bridge.py BridgeFastPath: a bridge whose key and library version are cached
    is answered there; a refusal (a bad body, a key scoped to another library), a key that needs
    a lookup and a library version to confirm go on to the FastAPI route, whose answers they get;
    both count in the request metrics under the route's template. (A long freshness window here,
    so a slow machine cannot turn a cached version into a lookup between two requests.)"""
    live = one_asset_server(tmp_path, "fast", 60, rng)
    try:
        with live.client() as admin:
            agent = admin.post("/v1/keys", json={"role": "agent"}).json()["key"]
            other = admin.post("/v1/keys", json={"role": "agent", "libraries": ["elsewhere"]}).json()["key"]
            query = {"mean": [0.0] * 8, "std": [1.0] * 8}
            before, _ = fast_path_counts(live)
            assert admin.post("/v1/libraries/fast/bridge", json=query).status_code == 200  # confirms the version
            assert admin.post("/v1/libraries/fast/bridge", json=query).status_code == 200
            bad = admin.post("/v1/libraries/fast/bridge", json={**query, "method": "clip"})
            assert bad.status_code == 422 and bad.json()["detail"][0]["loc"] == ["body", "method"], bad.text
        with live.client(agent) as client:  # looked up once, then from the authenticator's cache
            first, second = (client.post("/v1/libraries/fast/bridge", json=query) for _ in range(2))
        assert first.status_code == second.status_code == 200 and first.json() == second.json()
        with live.client(other) as client:
            for _ in range(2):
                refused = client.post("/v1/libraries/fast/bridge", json=query)
                assert refused.status_code == 403, refused.text
        after, text = fast_path_counts(live)
    finally:
        live.stop()
    assert after["answered"] - before["answered"] == 2  # the admin's second bridge and the agent's second
    # the first bridge (version confirmed), the bad body, the keys' first requests and the cached refusal
    assert after["handed_on"] - before["handed_on"] == 5
    assert 'route="/v1/libraries/{name}/bridge",status="200"' in text
    assert 'route="/v1/libraries/{name}/bridge",status="422"' in text


def test_steady_bridges_never_wait_for_a_version_check(tmp_path, rng):
    """Past half its freshness window a cached library's version is checked in the background
    (server/service/bridges.py Bridges.ahead), so bridges arriving steadily are all answered on
    the fast path: only the first, which loads the library, goes to the route, however many
    windows the stream spans. (A window of 1.5 s: the check made ahead has 0.75 s to finish; with
    0.6 s, a check that waited 0.3 s for a thread once failed this test while the machine was busy.)"""
    live = one_asset_server(tmp_path, "steady", 1.5, rng)
    try:
        with live.client() as admin:
            query = {"mean": [0.0] * 8, "std": [1.0] * 8}
            before, _ = fast_path_counts(live)
            start, answered = time.monotonic(), 0
            while time.monotonic() - start < 4.5:  # three windows
                assert admin.post("/v1/libraries/steady/bridge", json=query).status_code == 200
                answered += 1
                time.sleep(0.02)
            after, _ = fast_path_counts(live)
    finally:
        live.stop()
    assert after["handed_on"] - before["handed_on"] == 1
    assert after["answered"] - before["answered"] == answered - 1


def test_a_large_library_bridges_exactly_and_refuses_the_papers_huge_solve(admin, lib_name, rng):
    """1,100 assets arrive in one import; exact answers on a working set (equal to the full
    solve), the paper's K x K closed form is refused with a 422 naming `method`."""
    k = 1100
    make_library(admin, lib_name, dim=4, prompt_len=2, k_max=k)
    source = Library(LibrarySpec(dim=4, prompt_len=2, k_max=k, feature_space="test@1"))
    for _ in range(k):
        source.submit(rng.normal(size=(2, 4)), np.r_[rng.normal(size=4), rng.uniform(0.5, 1.5, size=4)], 0.5)
    data = LibraryFile.from_library(source, {"library": "elsewhere"}).encode()
    assert admin.post(f"/v1/libraries/{lib_name}/import", content=data).status_code == 200
    mean, std = rng.normal(size=4) * 0.1, np.ones(4)
    body = {"mean": b64(mean), "std": b64(std)}
    r = admin.post(f"/v1/libraries/{lib_name}/bridge", json=body)
    assert r.status_code == 200, r.text
    ids, stats, _, u = stored(admin, lib_name, limit=500)
    target = np.r_[mean.astype(np.float32), std.astype(np.float32)].astype(np.float64)
    assert r.json()["objective"] == pytest.approx(solve_bridge(stats, target, u, 0.4).objective, rel=1e-9)
    before = admin.get(f"/v1/libraries/{lib_name}").json()
    refused = admin.post(f"/v1/libraries/{lib_name}/bridge", json={**body, "method": "paper"})
    assert refused.status_code == 422 and refused.json()["detail"][0]["loc"] == ["body", "method"], refused.text
    assert admin.get(f"/v1/libraries/{lib_name}").json() == before


def test_a_workers_own_writes_show_at_once_and_anothers_within_the_freshness_window(request, tmp_path, rng):
    """Two server processes on one PostgreSQL. A bridge within BRIDGE_FRESHNESS_SECONDS (0.25)
    of the last version check is answered without asking the database; a write invalidates that
    at once in the process that made it, and shows in the other within the window."""
    url = make_database_url("postgresql", tmp_path, request)
    a, b = ServerProcess(url).start(), ServerProcess(url).start()
    try:
        with a.client() as on_a, b.client() as on_b:
            make_library(on_a, "fresh")
            on_a.post("/v1/libraries/fresh/assets", json=asset_body(rng))
            query = {"mean": b64(rng.normal(size=8)), "std": b64(np.ones(8))}
            for side in (on_a, on_b):  # both cache it, version confirmed just now
                assert side.post("/v1/libraries/fresh/bridge", json=query).status_code == 200
            added = on_a.post("/v1/libraries/fresh/assets", json=asset_body(rng)).json()["library_version"]
            assert on_a.post("/v1/libraries/fresh/bridge", json=query).json()["library_version"] == added
            start = time.monotonic()
            while on_b.post("/v1/libraries/fresh/bridge", json=query).json()["library_version"] != added:
                assert time.monotonic() - start < 3.0, "the other worker never saw the write"
                time.sleep(0.02)
            assert on_a.delete("/v1/libraries/fresh").status_code == 204
            assert on_a.post("/v1/libraries/fresh/bridge", json=query).status_code == 404  # at once, here
    finally:
        a.stop()
        b.stop()


def test_a_batch_of_targets_gets_the_answers_each_would_get_alone(admin, library, rng):
    for _ in range(4):
        admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
    targets = [{"mean": b64(rng.normal(size=8)), "std": b64(rng.uniform(0.5, 1.5, size=8))} for _ in range(5)]
    r = admin.post(f"/v1/libraries/{library}/bridges", json={"targets": targets})
    assert r.status_code == 200, r.text
    batch = r.json()
    assert len(batch["answers"]) == 5
    for target, answer in zip(targets, batch["answers"], strict=True):
        alone = admin.post(f"/v1/libraries/{library}/bridge", json=target).json()
        assert answer == alone and answer["library_version"] == batch["library_version"]


def test_a_bridge_may_list_only_the_assets_it_mixes(admin, lib_name, rng):
    """weights=support: the answer lists the assets of positive weight, with the weights, prompt and J
    that the full answer has; a batch does the same for every target, and the default is every asset."""
    library = make_library(admin, lib_name, k_max=12)["name"]
    for _ in range(12):
        admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
    # the mean of two stored environments: inside the hull, mixed by few of the 12
    _, stats, _, _ = stored(admin, library)
    inside = (stats[0] + stats[1]) / 2
    targets = [{"mean": b64(inside[:8]), "std": b64(inside[8:])}] + [
        {"mean": b64(rng.normal(size=8)), "std": b64(rng.uniform(0.5, 1.5, size=8))} for _ in range(2)
    ]
    for target in targets:
        full = admin.post(f"/v1/libraries/{library}/bridge", json=target).json()
        support = admin.post(f"/v1/libraries/{library}/bridge", json={**target, "weights": "support"}).json()
        assert len(full["weights"]) == 12
        assert support["weights"] == {i: w for i, w in full["weights"].items() if w > 0}
        assert 0 < len(support["weights"]) < 12
        assert {k: v for k, v in support.items() if k != "weights"} == {k: v for k, v in full.items() if k != "weights"}
    batch = admin.post(f"/v1/libraries/{library}/bridges", json={"targets": targets, "weights": "support"}).json()
    for target, answer in zip(targets, batch["answers"], strict=True):
        assert answer == admin.post(f"/v1/libraries/{library}/bridge", json={**target, "weights": "support"}).json()
    r = admin.post(f"/v1/libraries/{library}/bridges", json={"targets": targets, "weights": ["support"]})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "weights"], r.text


@pytest.mark.parametrize(
    "change, loc",
    [
        (lambda t: [], ["body", "targets"]),
        (lambda t: t * 13, ["body", "targets"]),  # 65 targets, over MAX_BATCH
        (lambda t: [t[0], t[1], {**t[2], "mean": [0.0] * 7, "std": [1.0] * 7}], ["body", "targets", 2, "mean"]),
        (lambda t: [t[0], {**t[1], "std": [-1.0] * 8}], ["body", "targets", 1, "std"]),
    ],
    ids=["none", "too-many", "wrong-width", "negative-std"],
)
def test_a_bad_batch_is_refused_naming_the_target(admin, library, rng, change, loc):
    admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
    targets = [{"mean": [0.0] * 8, "std": [1.0] * 8} for _ in range(5)]
    r = admin.post(f"/v1/libraries/{library}/bridges", json={"targets": change(targets)})
    assert r.status_code == 422, r.text
    assert r.json()["detail"][0]["loc"][: len(loc)] == loc, r.json()


def test_the_client_bridges_a_batch(server, library, rng):
    from assetbridge.client import AssetBridgeClient
    from tests.support.live import ADMIN_KEY

    with AssetBridgeClient(server.url, api_key=ADMIN_KEY) as client:
        assert all(b.empty for b in client.bridges(library, np.ones((2, 16))))  # an empty library
        for _ in range(3):
            client.submit_asset(library, rng.normal(size=(2, 8)), rng.normal(size=8), np.ones(8), 0.3)
        rows = np.hstack([rng.normal(size=(4, 8)), rng.uniform(0.5, 1.5, size=(4, 8))])
        batch = client.bridges(library, rows)
        for row, answer in zip(rows, batch, strict=True):
            alone = client.bridge(library, row[:8], row[8:])
            assert answer.weights == alone.weights and answer.version == alone.version and answer.served_by == "remote"
            mixed = client.bridge(library, row[:8], row[8:], weights="support")
            assert mixed.weights == {i: w for i, w in alone.weights.items() if w > 0}
        supports = client.bridges(library, rows, weights="support")
        assert [b.weights for b in supports] == [{i: w for i, w in b.weights.items() if w > 0} for b in batch]

"""Libraries over REST: create, list with cursors, read, settings changes, delete, source stats."""

from __future__ import annotations

import json

import numpy as np

from tests.support.bodies import asset_body, make_library


def test_create_echoes_every_field_with_spec_defaults(admin, lib_name):
    r = admin.post("/v1/libraries", json={"name": lib_name, "feature_space": "duet@abc", "dim": 768, "prompt_len": 4})
    assert r.status_code == 201
    body = r.json()
    assert {
        k: body[k] for k in ("name", "feature_space", "dim", "prompt_len", "k_max", "lam", "tau", "merge_rule")
    } == {
        "name": lib_name,
        "feature_space": "duet@abc",
        "dim": 768,
        "prompt_len": 4,
        "k_max": 32,
        "lam": 0.4,
        "tau": 0.7,
        "merge_rule": "paper",
    }
    assert body["size"] == 0 and body["submissions"] == 0 and body["version"] >= 1
    assert body["created_at"].endswith("Z") or "+00:00" in body["created_at"]


def test_duplicate_name_is_a_conflict(admin, library):
    r = admin.post("/v1/libraries", json={"name": library, "feature_space": "x", "dim": 8, "prompt_len": 2})
    assert r.status_code == 409 and library in r.json()["detail"]


def test_bad_names_and_fields_are_422_naming_the_field(admin):
    for name in ["a/b", "x" * 65, "drop table;", "ünïcode"]:
        r = admin.post("/v1/libraries", json={"name": name, "feature_space": "x", "dim": 8, "prompt_len": 2})
        assert r.status_code == 422, name
        assert r.json()["detail"][0]["loc"] == ["body", "name"]
    r = admin.post("/v1/libraries", json={"name": "ok", "feature_space": "x", "dim": 0, "prompt_len": 2})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "dim"]
    # PostgreSQL's text cannot hold U+0000: refused on every store, before anything is written (the full
    # run's API fuzz found this as a 500 on PostgreSQL)
    r = admin.post("/v1/libraries", json={"name": "nul-space", "feature_space": "duet\x00x", "dim": 8, "prompt_len": 2})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "feature_space"], r.text
    assert "NUL" in r.json()["detail"][0]["msg"]
    assert admin.get("/v1/libraries/nul-space").status_code == 404
    # nor any other control character: names are printed on operators' terminals
    for space, named in (
        ("duet\x1b[2J", "U+001B (escape) at position 4"),
        ("duet\nx", "line feed"),
        ("a\x85", "U+0085"),
        ("\u202e1-tobor", "U+202E (right-to-left override) at position 0"),  # shows as "robot-1"
        ("duet\u2066x", "left-to-right isolate"),
    ):
        r = admin.post("/v1/libraries", json={"name": "ctl-space", "feature_space": space, "dim": 8, "prompt_len": 2})
        assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "feature_space"], r.text
        assert named in r.json()["detail"][0]["msg"], r.text
    assert admin.get("/v1/libraries/ctl-space").status_code == 404


def test_unknown_library_is_404_and_bad_name_in_path_is_422(admin):
    assert admin.get("/v1/libraries/no-such-library").status_code == 404
    assert admin.get("/v1/libraries/" + "x" * 65).status_code == 422


def test_list_pages_with_cursors_until_the_end(admin):
    prefix = "page-" + np.random.default_rng().integers(1 << 30).astype(str)
    names = sorted(f"{prefix}-{i}" for i in range(5))
    for n in names:
        make_library(admin, n)
    seen, cursor = [], None
    while True:
        params = {"limit": 2, **({"cursor": cursor} if cursor else {})}
        page = admin.get("/v1/libraries", params=params).json()
        seen += [item["name"] for item in page["items"]]
        cursor = page["next_cursor"]
        if cursor is None:
            break
    assert [n for n in seen if n.startswith(prefix)] == names
    assert admin.get("/v1/libraries", params={"cursor": "!!!"}).status_code == 400


def test_patch_changes_settings_and_bumps_the_version(admin, library):
    before = admin.get(f"/v1/libraries/{library}").json()
    r = admin.patch(f"/v1/libraries/{library}", json={"tau": 0.5, "lam": 0.1})
    assert r.status_code == 200
    after = r.json()
    assert (after["tau"], after["lam"]) == (0.5, 0.1) and after["version"] > before["version"]
    assert admin.patch(f"/v1/libraries/{library}", json={}).status_code == 422
    assert admin.patch(f"/v1/libraries/{library}", json={"k_max": 0}).status_code == 422


def test_lowering_k_max_merges_nearest_pairs_down_to_the_budget(admin, library, rng):
    for _ in range(4):
        assert admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng)).status_code == 201
    r = admin.patch(f"/v1/libraries/{library}", json={"k_max": 2})
    assert r.status_code == 200 and r.json()["size"] == 2 and r.json()["k_max"] == 2
    items = admin.get(f"/v1/libraries/{library}/assets").json()["items"]
    assert sum(a["count"] for a in items) == 4


def test_delete_removes_the_library_and_keeps_its_events(admin, library):
    assert admin.delete(f"/v1/libraries/{library}").status_code == 204
    assert admin.get(f"/v1/libraries/{library}").status_code == 404
    kinds = [e["kind"] for e in admin.get(f"/v1/libraries/{library}/events").json()["items"]]
    assert kinds[0] == "library_created" and kinds[-1] == "library_deleted"


def test_source_stats_round_trip_and_are_checked_against_dim(admin, library, rng):
    layers = [{"mean": rng.normal(size=8).tolist(), "std": rng.uniform(0.5, 1, size=8).tolist()} for _ in range(4)]
    assert admin.get(f"/v1/libraries/{library}/source-stats").status_code == 404
    r = admin.put(f"/v1/libraries/{library}/source-stats", json={"layers": layers})
    assert r.status_code == 200 and r.json()["layers"] == 4
    back = admin.get(f"/v1/libraries/{library}/source-stats", params={"encoding": "list"}).json()["layers"]
    np.testing.assert_array_equal(np.array(back[2]["mean"], np.float32), np.array(layers[2]["mean"], np.float32))
    bad = layers[:1] + [{"mean": [0.0] * 7, "std": [1.0] * 7}]
    r = admin.put(f"/v1/libraries/{library}/source-stats", json={"layers": bad})
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["body", "layers", 1, "mean"]
    assert "actions" not in admin.get(f"/v1/libraries/{library}/source-stats").json()  # none put: as before


def test_the_source_action_prior_rides_with_the_source_stats_and_is_checked(admin, library, rng):
    layers = [{"mean": rng.normal(size=8).tolist(), "std": rng.uniform(0.5, 1, size=8).tolist()}]
    prior = [0.3, 0.09, 0.61]
    r = admin.put(f"/v1/libraries/{library}/source-stats", json={"layers": layers, "actions": prior})
    assert r.status_code == 200 and r.json()["actions"] == 3
    got = admin.get(f"/v1/libraries/{library}/source-stats", params={"encoding": "list"}).json()["actions"]
    np.testing.assert_allclose(got, prior, rtol=1e-6)
    version = admin.get(f"/v1/libraries/{library}").json()["version"]
    for bad, says in (
        ([0.5, 0.5, 0.0], "positive"),
        ([0.5, 0.6], "sum to 1"),
        ([1.0], "2 to"),
        ([0.5, float("nan")], None),  # not JSON: refused by the parser before any check of ours
        ("none", None),
    ):
        body = json.dumps({"layers": layers, "actions": bad}, allow_nan=True)
        r = admin.put(
            f"/v1/libraries/{library}/source-stats", content=body, headers={"content-type": "application/json"}
        )
        assert r.status_code == 422, (bad, r.text)
        detail = r.json()["detail"][0]
        assert says is None or ("actions" in detail["loc"] and says in detail["msg"]), (bad, detail)
    # nothing changed: the version and the prior are as they were
    assert admin.get(f"/v1/libraries/{library}").json()["version"] == version
    again = admin.get(f"/v1/libraries/{library}/source-stats", params={"encoding": "list"}).json()["actions"]
    assert again == got
    # statistics put again without the field keep the prior
    assert "actions" not in admin.put(f"/v1/libraries/{library}/source-stats", json={"layers": layers}).json()
    assert admin.get(f"/v1/libraries/{library}/source-stats", params={"encoding": "list"}).json()["actions"] == got

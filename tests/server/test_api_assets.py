"""Asset submissions: budget, idempotency, listing, and bad input that changes nothing."""

from __future__ import annotations

import numpy as np
import pytest

from assetbridge.schemas.tensor import MAX_VALUE
from tests.support.bodies import asset_body, b64, decode


def state(client, name):
    lib = client.get(f"/v1/libraries/{name}").json()
    assets = client.get(f"/v1/libraries/{name}/assets", params={"include": "tensors"}).json()["items"]
    return lib["version"], lib["size"], lib["submissions"], [(a["id"], a["count"], a["prompt"]["b64"]) for a in assets]


def test_submissions_are_added_then_merged_into_the_nearest(admin, library, rng):
    actions = [admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng)).json()["action"] for _ in range(6)]
    assert actions == ["added"] * 4 + ["merged"] * 2
    lib = admin.get(f"/v1/libraries/{library}").json()
    assert lib["size"] == 4 and lib["submissions"] == 6
    items = admin.get(f"/v1/libraries/{library}/assets").json()["items"]
    assert sum(a["count"] for a in items) == 6


def test_merge_averages_prompt_stats_and_uncertainty(admin, lib_name, rng):
    admin.post("/v1/libraries", json={"name": lib_name, "feature_space": "t", "dim": 8, "prompt_len": 2, "k_max": 1})
    a, b = asset_body(rng), asset_body(rng)
    admin.post(f"/v1/libraries/{lib_name}/assets", json=a)
    merged = admin.post(f"/v1/libraries/{lib_name}/assets", json=b).json()
    assert merged["action"] == "merged" and merged["asset"]["count"] == 2
    full = admin.get(
        f"/v1/libraries/{lib_name}/assets/{merged['asset']['id']}", params={"include": "tensors", "encoding": "list"}
    ).json()
    expected = (np.array(a["prompt"], np.float32).astype(np.float64) + np.array(b["prompt"], np.float32)) / 2
    np.testing.assert_allclose(full["prompt"], expected, rtol=1e-6)
    assert full["uncertainty"] == pytest.approx((a["uncertainty"] + b["uncertainty"]) / 2)


def test_idempotent_replay_returns_the_first_answer_and_changes_nothing(admin, library, rng):
    body = asset_body(rng)
    headers = {"Idempotency-Key": "agent-7/step-42"}
    first = admin.post(f"/v1/libraries/{library}/assets", json=body, headers=headers)
    before = state(admin, library)
    again = admin.post(f"/v1/libraries/{library}/assets", json=body, headers=headers)
    assert again.status_code == 201 and again.json() == first.json()
    assert again.headers.get("Idempotent-Replay") == "true"
    assert state(admin, library) == before


def test_same_idempotency_key_with_another_body_is_422(admin, library, rng):
    headers = {"Idempotency-Key": "k1"}
    admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng), headers=headers)
    before = state(admin, library)
    r = admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng), headers=headers)
    assert r.status_code == 422 and r.json()["detail"][0]["loc"] == ["header", "Idempotency-Key"]
    assert state(admin, library) == before


def test_list_with_tensors_in_both_encodings_and_cursor(admin, library, rng):
    bodies = [asset_body(rng, agent_id=f"robot-{i}") for i in range(3)]
    for body in bodies:
        admin.post(f"/v1/libraries/{library}/assets", json=body)
    page = admin.get(f"/v1/libraries/{library}/assets", params={"limit": 2, "include": "tensors"}).json()
    assert len(page["items"]) == 2 and page["next_cursor"]
    rest = admin.get(
        f"/v1/libraries/{library}/assets",
        params={"cursor": page["next_cursor"], "include": "tensors", "encoding": "list"},
    ).json()
    items = page["items"] + rest["items"]
    assert [a["agent_id"] for a in items] == ["robot-0", "robot-1", "robot-2"]
    for item, body in zip(items, bodies, strict=True):
        np.testing.assert_array_equal(decode(item["prompt"]), np.array(body["prompt"], np.float32))
        np.testing.assert_array_equal(decode(item["std"]), np.array(body["std"], np.float32))
    plain = admin.get(f"/v1/libraries/{library}/assets").json()["items"][0]
    assert "prompt" not in plain and plain["agent_id"] == "robot-0"


def test_base64_submission_is_stored_bit_for_bit(admin, library, rng):
    prompt = rng.normal(size=(2, 8)).astype(np.float32)
    body = {"prompt": b64(prompt), "mean": b64(np.zeros(8)), "std": b64(np.ones(8)), "uncertainty": 0.25}
    asset = admin.post(f"/v1/libraries/{library}/assets", json=body).json()["asset"]
    back = admin.get(f"/v1/libraries/{library}/assets/{asset['id']}", params={"include": "tensors"}).json()
    np.testing.assert_array_equal(decode(back["prompt"]), prompt)


def test_delete_asset(admin, library, rng):
    asset = admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng)).json()["asset"]
    assert admin.delete(f"/v1/libraries/{library}/assets/{asset['id']}").status_code == 204
    assert admin.get(f"/v1/libraries/{library}/assets/{asset['id']}").status_code == 404
    assert admin.delete(f"/v1/libraries/{library}/assets/{asset['id']}").status_code == 404


def bad_bodies(rng):
    good = asset_body(rng)
    nan_prompt = [row[:] for row in good["prompt"]]
    nan_prompt[0][0] = float("nan")
    yield "prompt", {**good, "prompt": np.zeros((3, 8)).tolist()}, 422
    yield "prompt", {**good, "prompt": np.zeros((2, 7)).tolist()}, 422
    yield "mean", {**good, "mean": [0.0] * 7, "std": [1.0] * 7}, 422
    yield "std", {**good, "std": [1.0] * 7}, 422
    yield "std", {**good, "std": [-1.0] + [1.0] * 7}, 422
    yield "uncertainty", {**good, "uncertainty": -0.5}, 422
    # finite, but a library holding them overflowed on its first distance (the asset map answered 500)
    yield "prompt", {**good, "prompt": np.full((2, 8), 3e38).tolist()}, 422
    yield "mean", {**good, "mean": [-2e8] + [0.0] * 7}, 422
    yield "std", {**good, "std": [1e9] * 8}, 422
    yield "prompt", {**good, "prompt": {"dtype": "float32", "shape": [2, 8], "b64": "not base64!"}}, 422
    yield "prompt", {**good, "prompt": {"dtype": "int64", "shape": [2, 8], "b64": ""}}, 422
    yield "mean", {**good, "mean": "zeros"}, 422
    yield "agent_id", {**good, "agent_id": "x" * 200}, 422
    yield "agent_id", {**good, "agent_id": "robot\x00one"}, 422  # PostgreSQL's text holds no U+0000
    # printed on operators' terminals; the bidirectional ones reorder the name as it is shown
    for control in ("\x1b[31m", "\n", "\r", "\t", "\x7f", "\x9b", "\u202e", "\u200f", "\u2067"):
        yield "agent_id", {**good, "agent_id": f"robot{control}one"}, 422
    yield "extra", {**good, "extra": 1}, 422


def test_bad_submissions_are_4xx_naming_the_field_and_change_nothing(admin, library, rng):
    admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
    before = state(admin, library)
    for field, body, status in bad_bodies(rng):
        r = admin.post(f"/v1/libraries/{library}/assets", json=body)
        assert r.status_code == status, (field, r.text)
        assert any(field in map(str, item["loc"]) for item in r.json()["detail"]), (field, r.json())
    # NaN cannot be written in strict JSON; send it raw the way a careless client would
    raw = '{"prompt": [[NaN, 0, 0, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0, 0, 0]], "mean": [0,0,0,0,0,0,0,0], "std": [1,1,1,1,1,1,1,1], "uncertainty": 0}'
    r = admin.post(f"/v1/libraries/{library}/assets", content=raw, headers={"Content-Type": "application/json"})
    assert r.status_code == 422
    assert (
        admin.post(
            f"/v1/libraries/{library}/assets", content=b"{not json", headers={"Content-Type": "application/json"}
        ).status_code
        == 422
    )
    assert admin.post("/v1/libraries/missing-lib/assets", json=asset_body(rng)).status_code == 404
    assert state(admin, library) == before


def test_oversized_body_is_413_and_changes_nothing(admin, library, rng):
    before = state(admin, library)
    huge = {**asset_body(rng), "prompt": np.zeros((2, 8)).tolist(), "agent_id": "a", "padding": "x" * (2 << 20)}
    r = admin.post(f"/v1/libraries/{library}/assets", json=huge)
    assert r.status_code == 413
    chunked = admin.post(
        f"/v1/libraries/{library}/assets",
        content=iter([b"x" * (1 << 19)] * 4),
        headers={"Content-Type": "application/json"},
    )
    assert chunked.status_code == 413
    assert state(admin, library) == before


def test_idempotency_answers_expire_and_are_swept(tmp_path, rng):
    """After the TTL a key is new again (its answer swept on the library's next keyed write), so the
    table holds at most a TTL's worth of keys per library."""
    import time

    from sqlalchemy import create_engine, text

    from assetbridge.server.settings import Settings
    from tests.support.bodies import make_library
    from tests.support.live import ADMIN_KEY, LiveServer

    url = f"sqlite:///{tmp_path}/ttl.db"
    live = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY, idempotency_ttl_seconds=1.0)).start()
    try:
        with live.client() as admin:
            make_library(admin, "ttl", k_max=8)
            for i in range(5):
                admin.post("/v1/libraries/ttl/assets", json=asset_body(rng), headers={"Idempotency-Key": f"old-{i}"})
            body = asset_body(rng)
            admin.post("/v1/libraries/ttl/assets", json=body, headers={"Idempotency-Key": "k"})
            time.sleep(1.2)
            again = admin.post("/v1/libraries/ttl/assets", json=body, headers={"Idempotency-Key": "k"})
            assert again.status_code == 201 and "Idempotent-Replay" not in again.headers  # applied anew
            assert admin.get("/v1/libraries/ttl").json()["submissions"] == 7
        with create_engine(url).connect() as conn:
            assert conn.execute(text("select key from idempotency_keys")).scalars().all() == ["k"]
    finally:
        live.stop()


def test_a_library_at_the_value_bound_still_maps_bridges_and_details(admin, library):
    """±MAX_VALUE is the edge of what a request may send; every read over such assets answers (the
    asset map's eigensolver failed with a 500 on a library holding 3e38, before the bound)."""
    for v in (MAX_VALUE, -MAX_VALUE, 1.0):
        body = {"prompt": [[v] * 8] * 2, "mean": [v] * 8, "std": [abs(v)] * 8, "uncertainty": 0.1}
        assert admin.post(f"/v1/libraries/{library}/assets", json=body).status_code == 201
    assert admin.get(f"/v1/libraries/{library}/map").status_code == 200
    r = admin.post(f"/v1/libraries/{library}/bridge", json={"mean": [1.0] * 8, "std": [1.0] * 8})
    assert r.status_code == 200 and not r.json()["empty"]
    first = admin.get(f"/v1/libraries/{library}/assets").json()["items"][0]["id"]
    assert admin.get(f"/v1/libraries/{library}/assets/{first}/detail").status_code == 200

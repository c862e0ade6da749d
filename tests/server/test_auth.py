"""Who may do what: the role and scope matrix, key management, hashed storage."""

from __future__ import annotations

import hashlib

import pytest
import sqlalchemy as sa
from bodies import asset_body, make_library


@pytest.fixture
def keys(admin, lib_name):
    other = lib_name + "-other"
    make_library(admin, lib_name)
    make_library(admin, other)
    agent = admin.post("/v1/keys", json={"role": "agent"}).json()
    scoped = admin.post("/v1/keys", json={"role": "agent", "libraries": [other]}).json()
    return {"lib": lib_name, "other": other, "agent": agent, "scoped": scoped}


def routes(lib, rng):
    body = asset_body(rng)
    q = {"mean": [0.0] * 8, "std": [1.0] * 8}
    # (method, path, json, allowed for agents)
    return [
        ("GET", "/v1/libraries", None, True),
        ("GET", f"/v1/libraries/{lib}", None, True),
        ("POST", f"/v1/libraries/{lib}/bridge", q, True),
        ("POST", f"/v1/libraries/{lib}/assets", body, True),
        ("GET", f"/v1/libraries/{lib}/assets", None, True),
        ("PATCH", f"/v1/libraries/{lib}", {"tau": 0.5}, False),
        ("PUT", f"/v1/libraries/{lib}/source-stats", {"layers": [q]}, False),
        ("GET", f"/v1/libraries/{lib}/export", None, False),
        ("POST", f"/v1/libraries/{lib}/merge", {"sources": ["x"]}, False),
        ("GET", f"/v1/libraries/{lib}/events", None, False),
        ("POST", "/v1/keys", {"role": "agent"}, False),
        ("GET", "/v1/keys", None, False),
        ("POST", "/v1/libraries", {"name": "zz", "feature_space": "f", "dim": 8, "prompt_len": 2}, False),
        ("DELETE", f"/v1/libraries/{lib}", None, False),
    ]


def test_auth_matrix(server, keys, rng):
    with (
        server.client(None) as anon,
        server.client("ab_wrong") as wrong,
        server.client(keys["agent"]["key"]) as agent,
        server.client(keys["scoped"]["key"]) as scoped,
    ):
        for method, path, body, agent_ok in routes(keys["lib"], rng):
            assert anon.request(method, path, json=body).status_code == 401, path
            r = wrong.request(method, path, json=body)
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", path
            r = agent.request(method, path, json=body)
            assert (r.status_code < 400) if agent_ok else r.status_code == 403, (method, path, r.status_code, r.text)
            if path != "/v1/libraries" and "/v1/keys" not in path:
                assert scoped.request(method, path, json=body).status_code == 403, (method, path)
        assert scoped.post(f"/v1/libraries/{keys['other']}/assets", json=asset_body(rng)).status_code == 201
        names = [x["name"] for x in scoped.get("/v1/libraries").json()["items"]]
        assert names == [keys["other"]]


def test_health_needs_no_key_and_metrics_are_prometheus_text(server, admin, library, rng):
    with server.client(None) as anon:
        assert anon.get("/healthz").json() == {"status": "ok"}
        admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
        admin.post(f"/v1/libraries/{library}/bridge", json={"mean": [0.0] * 8, "std": [1.0] * 8})
        text = anon.get("/metrics").text
    assert f'assetbridge_library_size{{library="{library}"}} 1.0' in text
    assert "assetbridge_bridges_total" in text and "assetbridge_request_seconds_bucket" in text
    assert 'route="/v1/libraries/{name}/bridge"' in text


def test_keys_are_listed_without_secrets_revoked_and_stored_hashed(server, admin):
    created = admin.post("/v1/keys", json={"role": "agent", "libraries": ["a", "b"]}).json()
    assert created["key"].startswith("ab_") and created["libraries"] == ["a", "b"]
    listed = {k["id"]: k for k in admin.get("/v1/keys").json()}
    assert created["id"] in listed and "key" not in listed[created["id"]]
    engine = sa.create_engine(server.settings.database_url)
    with engine.connect() as conn:
        stored = conn.execute(sa.text("select key_hash from api_keys where id = :i"), {"i": created["id"]}).scalar_one()
        everything = " ".join(str(v) for row in conn.execute(sa.text("select * from api_keys")) for v in row)
    engine.dispose()
    assert stored == hashlib.sha256(created["key"].encode()).hexdigest()
    assert created["key"] not in everything
    with server.client(created["key"]) as agent:
        assert agent.get("/v1/libraries").status_code == 200
        assert admin.delete(f"/v1/keys/{created['id']}").status_code == 204
        assert agent.get("/v1/libraries").status_code == 401
    assert admin.post("/v1/keys", json={"role": "root"}).status_code == 422

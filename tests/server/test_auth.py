"""Who may do what: the role and scope matrix, key management, hashed storage."""

from __future__ import annotations

import hashlib
import importlib.metadata
import uuid

import pytest
import sqlalchemy as sa

from tests.support.bodies import asset_body, make_library


@pytest.fixture
def keys(admin, lib_name, rng):
    other = lib_name + "-other"
    make_library(admin, lib_name)
    make_library(admin, other)
    agent = admin.post("/v1/keys", json={"role": "agent"}).json()
    scoped = admin.post("/v1/keys", json={"role": "agent", "libraries": [other]}).json()
    q = {"mean": [0.0] * 8, "std": [1.0] * 8}
    assert admin.put(f"/v1/libraries/{lib_name}/source-stats", json={"layers": [q]}).status_code == 200
    asset = admin.post(f"/v1/libraries/{lib_name}/assets", json=asset_body(rng)).json()["asset"]["id"]
    doomed = admin.post("/v1/keys", json={"role": "agent"}).json()["id"]
    export = admin.get(f"/v1/libraries/{lib_name}/export").content
    snapshot = admin.post(f"/v1/libraries/{lib_name}/snapshots").json()["id"]
    return {"lib": lib_name, "other": other, "agent": agent, "scoped": scoped, "asset": asset, "doomed": doomed,
            "export": export, "snapshot": snapshot}  # fmt: skip


# The intended table: who may call what. "public" needs no key; "agent" is any key whose scope
# covers the library; "admin" only admin keys. Destructive routes come last (admins run them).
MATRIX = [
    ("GET", "/healthz", "public"),
    ("GET", "/readyz", "public"),
    ("GET", "/metrics", "public"),
    ("GET", "/v1/libraries", "agent"),
    ("GET", "/v1/libraries/{name}", "agent"),
    ("GET", "/v1/libraries/{name}/source-stats", "agent"),
    ("POST", "/v1/libraries/{name}/bridge", "agent"),
    ("POST", "/v1/libraries/{name}/bridges", "agent"),
    ("POST", "/v1/libraries/{name}/assets", "agent"),
    ("GET", "/v1/libraries/{name}/assets", "agent"),
    ("GET", "/v1/libraries/{name}/assets/{asset_id}", "agent"),
    ("GET", "/v1/libraries/{name}/map", "agent"),
    ("GET", "/v1/libraries/{name}/assets/{asset_id}/detail", "agent"),
    ("POST", "/v1/libraries", "admin"),
    ("PATCH", "/v1/libraries/{name}", "admin"),
    ("PUT", "/v1/libraries/{name}/source-stats", "admin"),
    ("GET", "/v1/libraries/{name}/export", "admin"),
    ("POST", "/v1/libraries/{name}/import", "admin"),
    ("POST", "/v1/libraries/{name}/merge", "admin"),
    ("GET", "/v1/libraries/{name}/events", "admin"),
    ("GET", "/v1/libraries/{name}/activity", "admin"),
    ("GET", "/v1/libraries/{name}/contributions", "admin"),
    ("POST", "/v1/libraries/{name}/snapshots", "admin"),
    ("GET", "/v1/libraries/{name}/snapshots", "admin"),
    ("GET", "/v1/libraries/{name}/snapshots/{snapshot_id}", "admin"),
    ("POST", "/v1/libraries/{name}/snapshots/{snapshot_id}/restore", "admin"),
    ("GET", "/v1/keys/me", "agent"),
    ("POST", "/v1/keys", "admin"),
    ("GET", "/v1/keys", "admin"),
    ("DELETE", "/v1/keys/{key_id}", "admin"),
    ("DELETE", "/v1/libraries/{name}/contributions", "admin"),
    ("DELETE", "/v1/libraries/{name}/snapshots/{snapshot_id}", "admin"),
    ("DELETE", "/v1/libraries/{name}/assets/{asset_id}", "admin"),
    ("DELETE", "/v1/libraries/{name}", "admin"),
]


def request_args(method: str, template: str, keys: dict, rng) -> dict:
    """A valid request for the route, so that only the key decides the answer."""
    q = {"mean": [0.0] * 8, "std": [1.0] * 8}
    bodies = {
        ("POST", "/v1/libraries/{name}/bridge"): {"json": q},
        ("POST", "/v1/libraries/{name}/bridges"): {"json": {"targets": [q, q]}},
        ("POST", "/v1/libraries/{name}/assets"): {"json": asset_body(rng)},
        ("POST", "/v1/libraries"): {
            "json": {"name": f"zz-{uuid.uuid4().hex[:8]}", "feature_space": "test@1", "dim": 8, "prompt_len": 2}
        },
        ("PATCH", "/v1/libraries/{name}"): {"json": {"tau": 0.5}},
        ("PUT", "/v1/libraries/{name}/source-stats"): {"json": {"layers": [q]}},
        ("POST", "/v1/libraries/{name}/import"): {
            "content": keys["export"],
            "headers": {"Content-Type": "application/octet-stream"},
        },
        ("POST", "/v1/libraries/{name}/merge"): {"json": {"sources": [keys["other"]]}},
        ("POST", "/v1/keys"): {"json": {"role": "agent"}},
        ("GET", "/v1/libraries/{name}/contributions"): {"params": {"key_id": keys["agent"]["id"]}},
        ("DELETE", "/v1/libraries/{name}/contributions"): {"params": {"key_id": keys["agent"]["id"]}},
    }
    return bodies.get((method, template), {})


def test_the_matrix_lists_every_route_of_the_api(server):
    with server.client(None) as anon:
        paths = anon.get("/openapi.json").json()["paths"]
    served = {(method.upper(), path) for path, ops in paths.items() for method in ops}
    assert served == {(method, template) for method, template, _ in MATRIX}


def test_auth_matrix(server, keys, rng):
    """Every route x (no key, wrong key, agent, agent scoped to another library, admin)."""
    with (
        server.client(None) as anon,
        server.client("ab_wrong") as wrong,
        server.client(keys["agent"]["key"]) as agent,
        server.client(keys["scoped"]["key"]) as scoped,
        server.client() as admin,
    ):
        for method, template, access in MATRIX:
            path = template.format(
                name=keys["lib"], asset_id=keys["asset"], key_id=keys["doomed"], snapshot_id=keys["snapshot"]
            )
            call = (method, path)
            if access == "public":
                for who in (anon, wrong, agent, scoped, admin):
                    assert who.request(method, path).status_code == 200, call
                continue
            assert anon.request(method, path, **request_args(method, template, keys, rng)).status_code == 401, call
            r = wrong.request(method, path, **request_args(method, template, keys, rng))
            assert r.status_code == 401 and r.headers["www-authenticate"] == "Bearer", call
            r = agent.request(method, path, **request_args(method, template, keys, rng))
            assert (r.status_code < 400) if access == "agent" else r.status_code == 403, (*call, r.status_code, r.text)
            r = scoped.request(method, path, **request_args(method, template, keys, rng))
            scoped_ok = access == "agent" and "{name}" not in template
            assert (r.status_code < 400) if scoped_ok else r.status_code == 403, (*call, r.status_code, r.text)
            r = admin.request(method, path, **request_args(method, template, keys, rng))
            assert r.status_code < 400, (*call, r.status_code, r.text)
        assert scoped.post(f"/v1/libraries/{keys['other']}/assets", json=asset_body(rng)).status_code == 201
        names = [x["name"] for x in scoped.get("/v1/libraries").json()["items"]]
        assert names == [keys["other"]]


def test_health_needs_no_key_and_metrics_are_prometheus_text(server, admin, library, rng):
    with server.client(None) as anon:
        assert anon.get("/healthz").json() == {"status": "ok", "version": importlib.metadata.version("assetbridge")}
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


def test_a_scoped_admin_cannot_gain_rights_through_keys_merges_or_new_libraries(server, admin, lib_name, rng):
    """The escalation a scoped admin key had: minting an unscoped admin key, and copying
    another library into its own by a merge. Each refused request changes nothing."""
    mine, theirs = lib_name, lib_name + "-theirs"
    make_library(admin, mine)
    make_library(admin, theirs)
    secret_asset = admin.post(f"/v1/libraries/{theirs}/assets", json=asset_body(rng)).json()["asset"]["id"]
    scoped = admin.post("/v1/keys", json={"role": "admin", "libraries": [mine]}).json()
    unscoped_agent = admin.post("/v1/keys", json={"role": "agent"}).json()
    with server.client(scoped["key"]) as me:
        before = {k["id"] for k in admin.get("/v1/keys").json()}
        for body in (
            {"role": "admin"},  # unscoped
            {"role": "agent"},  # unscoped, even as an agent
            {"role": "admin", "libraries": [mine, theirs]},
            {"role": "agent", "libraries": [theirs]},
        ):
            r = me.post("/v1/keys", json=body)
            assert r.status_code == 403 and "within its own role and scope" in r.json()["detail"], (body, r.text)
        assert {k["id"] for k in admin.get("/v1/keys").json()} == before
        assert me.post("/v1/keys", json={"role": "agent", "libraries": [mine]}).status_code == 201
        assert me.post("/v1/keys", json={"role": "admin", "libraries": [mine]}).status_code == 201
        # it sees and revokes only keys within its scope
        listed = {k["id"] for k in me.get("/v1/keys").json()}
        assert scoped["id"] in listed and unscoped_agent["id"] not in listed
        assert me.delete(f"/v1/keys/{unscoped_agent['id']}").status_code == 404
        with server.client(unscoped_agent["key"]) as still:
            assert still.get("/v1/libraries").status_code == 200
        # merging another library into its own would copy assets it may not read
        r = me.post(f"/v1/libraries/{mine}/merge", json={"sources": [theirs]})
        assert r.status_code == 403 and theirs in r.json()["detail"]
        assert admin.get(f"/v1/libraries/{mine}").json()["size"] == 0
        ids = [a["id"] for a in admin.get(f"/v1/libraries/{mine}/assets").json()["items"]]
        assert secret_asset not in ids
        # and it creates libraries only inside its scope
        assert me.post("/v1/libraries", json={"name": lib_name + "-new", "feature_space": "x", "dim": 8,
                                              "prompt_len": 2}).status_code == 403  # fmt: skip
    assert admin.get(f"/v1/libraries/{lib_name}-new").status_code == 404


# Every request-body field that names a library (typed LibraryRef, marked in the schema), with a body
# naming a given library. The test below finds these fields from /openapi.json, so a new field or
# route that names a library fails it until it has an entry here (and the server checks it).
LIBRARY_FIELDS = {
    ("POST", "/v1/libraries", "name"): lambda lib: {"name": lib, "feature_space": "test@1", "dim": 8, "prompt_len": 2},
    ("POST", "/v1/libraries/{name}/merge", "sources"): lambda lib: {"sources": [lib]},
    ("POST", "/v1/keys", "libraries"): lambda lib: {"role": "agent", "libraries": [lib]},
}


def _body_schema(spec, op):
    content = op.get("requestBody", {}).get("content", {}).get("application/json", {})
    schema = content.get("schema", {})
    if "$ref" in schema:
        schema = spec["components"]["schemas"][schema["$ref"].rsplit("/", 1)[1]]
    return schema


def _names_library(schema) -> bool:
    if isinstance(schema, dict):
        return bool(schema.get("x-names-library")) or any(_names_library(v) for v in schema.values())
    if isinstance(schema, list):
        return any(_names_library(v) for v in schema)
    return False


def test_every_body_field_that_names_a_library_has_an_entry(server):
    with server.client(None) as anon:
        spec = anon.get("/openapi.json").json()
    found = set()
    for path, ops in spec["paths"].items():
        for method, op in ops.items():
            for field, schema in _body_schema(spec, op).get("properties", {}).items():
                if _names_library(schema):
                    found.add((method.upper(), path, field))
    assert found == set(LIBRARY_FIELDS)


def test_scoped_admin_and_agent_keys_on_every_route_and_every_library_field(server, admin, keys, rng, figures):
    """Scoped keys on every route of the matrix, then on every body field that names a library:
    a key acts only inside its scope and never gains a right. Counts the cases tried."""
    lib, other = keys["lib"], keys["other"]
    fresh = lib + "-fresh"  # in the scoped admin's scope, not created yet
    mine = admin.post("/v1/keys", json={"role": "admin", "libraries": [lib, fresh]}).json()
    theirs = admin.post("/v1/keys", json={"role": "admin", "libraries": [other]}).json()
    agent = admin.post("/v1/keys", json={"role": "agent", "libraries": [lib]}).json()
    tried = 0
    with (
        server.client(mine["key"]) as a_lib,
        server.client(theirs["key"]) as a_other,
        server.client(agent["key"]) as g_lib,
    ):
        # each lists only its own libraries and the keys it covers
        assert [x["name"] for x in g_lib.get("/v1/libraries").json()["items"]] == [lib]
        assert [x["name"] for x in a_other.get("/v1/libraries").json()["items"]] == [other]
        assert {k["id"] for k in a_other.get("/v1/keys").json()} == {theirs["id"], keys["scoped"]["id"]}
        for method, template, access in MATRIX:
            if access == "public":
                continue
            path = template.format(
                name=lib, asset_id=keys["asset"], key_id=keys["doomed"], snapshot_id=keys["snapshot"]
            )
            args = request_args(method, template, keys, rng)
            if template == "/v1/libraries/{name}/merge":  # sources in the scoped admin's scope
                args = {"json": {"sources": [lib]}} if method == "POST" else args
            expected = {}
            if "{name}" in template:
                expected[g_lib] = "ok" if access == "agent" else 403
                expected[a_other] = 403
                expected[a_lib] = "ok"
            elif template == "/v1/libraries" and method == "GET":
                expected = {g_lib: "ok", a_other: "ok", a_lib: "ok"}  # each sees only its own (checked below)
            elif template == "/v1/libraries":  # creating a library outside the scope
                expected = {g_lib: 403, a_other: 403, a_lib: 403}
            elif template == "/v1/keys/me":  # every key may ask who it is
                expected = {g_lib: "ok", a_other: "ok", a_lib: "ok"}
            elif template == "/v1/keys" and method == "GET":
                expected = {g_lib: 403, a_other: "ok", a_lib: "ok"}  # each lists only keys it covers
            elif template == "/v1/keys":  # an unscoped key: more than any scoped key holds
                expected = {g_lib: 403, a_other: 403, a_lib: 403}
            elif template == "/v1/keys/{key_id}":  # the doomed key is unscoped: not revealed to scoped admins
                expected = {g_lib: 403, a_other: 404, a_lib: 404}
            assert expected, (method, template)
            if template == "/v1/libraries/{name}/merge":
                admin.post(f"/v1/libraries/{lib}/assets", json=asset_body(rng))
            for who, want in expected.items():
                if template == "/v1/libraries/{name}/merge" and who is a_lib:
                    args = {"json": {"sources": [lib]}}
                r = who.request(method, path, **args)
                if template == "/v1/libraries/{name}/merge" and who is a_lib:
                    assert r.status_code == 422, r.text  # authorised (a library cannot merge into itself)
                elif want == "ok":
                    assert r.status_code < 400, (method, template, r.status_code, r.text)
                else:
                    assert r.status_code == want, (method, template, want, r.status_code, r.text)
                tried += 1
    # every body field that names a library: outside the scope 403 and nothing changes; inside, it works
    make_library(admin, lib + "-2")
    scoped = admin.post("/v1/keys", json={"role": "admin", "libraries": [lib + "-2", lib + "-3", lib + "-4"]}).json()
    with server.client(scoped["key"]) as me:
        for (method, template, field), body in LIBRARY_FIELDS.items():
            path = template.format(name=lib + "-2")
            before = (admin.get("/v1/keys").json(), admin.get("/v1/libraries", params={"limit": 500}).json())
            r = me.request(method, path, json=body(other))
            assert r.status_code == 403 and other in r.json()["detail"], (template, field, r.text)
            assert (admin.get("/v1/keys").json(), admin.get("/v1/libraries", params={"limit": 500}).json()) == before
            inside = {"name": lib + "-3", "sources": lib + "-4", "libraries": lib + "-2"}[field]
            if field == "sources":
                make_library(admin, inside)
            r = me.request(method, path, json=body(inside))
            assert r.status_code < 400, (template, field, r.text)
            tried += 2
    figures("auth_matrix", scoped_cases=tried)


def test_an_imported_file_of_this_deployment_needs_rights_on_the_library_it_came_from(server, admin, keys, rng):
    """A file exported from another library of this deployment is a merge by another route: a key
    scoped to the target alone gets 403 naming the source, and nothing changes. A file from another
    deployment names libraries that are not ours, so only the target is checked."""
    from assetbridge.schemas.library_file import LibraryFile

    lib, other = keys["lib"], keys["other"]
    admin.post(f"/v1/libraries/{other}/assets", json=asset_body(rng))
    data = admin.get(f"/v1/libraries/{other}/export").content
    scoped = admin.post("/v1/keys", json={"role": "admin", "libraries": [lib]}).json()
    before = admin.get(f"/v1/libraries/{lib}").json()
    with server.client(scoped["key"]) as me:
        r = me.post(f"/v1/libraries/{lib}/import", content=data)
        assert r.status_code == 403 and other in r.json()["detail"], r.text
        assert admin.get(f"/v1/libraries/{lib}").json() == before
        assert not [e for e in admin.get(f"/v1/libraries/{lib}/events").json()["items"] if e["kind"] == "imported"]
        foreign = LibraryFile.decode(data)
        foreign.provenance["deployment"] = "dep_elsewhere"
        r = me.post(f"/v1/libraries/{lib}/import", content=foreign.encode())
        assert r.status_code == 200, r.text
    assert admin.get(f"/v1/libraries/{lib}").json()["size"] == before["size"] + 1


def test_a_key_that_may_not_make_a_request_is_refused_before_its_body_is_read(server, keys):
    """403 before 422: a refusal tells an agent nothing about a body it could not send anyway, so an
    agent's malformed settings change is a 403, as its well-formed one is."""
    bad = {"admission": {"min_uncertainty": 2.0, "max_uncertainty": 1.0}}
    with server.client(keys["agent"]["key"]) as agent, server.client() as admin:
        for method, path, body in [
            ("PATCH", f"/v1/libraries/{keys['lib']}", bad),
            ("POST", "/v1/libraries", {"name": "x", "dim": "wide"}),
            ("PUT", f"/v1/libraries/{keys['lib']}/source-stats", {"layers": "none"}),
            ("POST", f"/v1/libraries/{keys['lib']}/merge", {"sources": 3}),
            ("POST", "/v1/keys", {"role": "root"}),
        ]:
            assert agent.request(method, path, json=body).status_code == 403, (method, path)
            assert admin.request(method, path, json=body).status_code == 422, (method, path)
    with server.client(keys["scoped"]["key"]) as scoped:  # the path's library is outside its scope
        assert scoped.post(f"/v1/libraries/{keys['lib']}/assets", json={"prompt": "?"}).status_code == 403

"""Security checks beyond the auth matrix (test_auth.py): what reaches storage, what reaches the logs,
how keys are compared, and that nothing in the product can unpickle.

The storage-facing checks run the server over a private PostgreSQL that logs every
statement with its parameters, so "never reaches storage" is read off the database itself.
"""

from __future__ import annotations

import ast
import hmac
import pickle
import urllib.parse
from pathlib import Path

import httpx
import pytest

from assetbridge.server import auth
from assetbridge.server.db import open_database
from assetbridge.server.schema_version import ensure_schema
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.private_postgres import PrivatePostgres

ROOT = Path(__file__).resolve().parents[2]
PRODUCT = ["core", "schemas", "server", "client", "digitnav", "migrations"]

# Each carries a marker that must never show up in the database's statement log.
TRICKS = [
    "../TRICKA",
    "TRICKB/../../etc/passwd",
    "TRICKC'; drop table libraries; --",
    'TRICKD" or "1"="1',
    ".TRICKE",
    "-TRICKF",
    "TRICKG with spaces",
    "TRICKH\x00nul",
    "TRICKI%00",
    "TRICKJ\\..\\windows",
    "TRICKK" + "x" * 60,
    "TRICKLé",
    "TRICKM;select",
]
MARKERS = [t[:6] for t in TRICKS]
NAMED_ROUTES = [
    ("GET", "/v1/libraries/{name}"),
    ("PATCH", "/v1/libraries/{name}"),
    ("DELETE", "/v1/libraries/{name}"),
    ("GET", "/v1/libraries/{name}/source-stats"),
    ("PUT", "/v1/libraries/{name}/source-stats"),
    ("POST", "/v1/libraries/{name}/assets"),
    ("GET", "/v1/libraries/{name}/assets"),
    ("GET", "/v1/libraries/{name}/assets/0123abcd"),
    ("DELETE", "/v1/libraries/{name}/assets/0123abcd"),
    ("POST", "/v1/libraries/{name}/bridge"),
    ("POST", "/v1/libraries/{name}/bridges"),
    ("GET", "/v1/libraries/{name}/export"),
    ("POST", "/v1/libraries/{name}/import"),
    ("POST", "/v1/libraries/{name}/merge"),
    ("GET", "/v1/libraries/{name}/events"),
]


@pytest.fixture(scope="module")
def logged():
    """A server (debug log, access log on) over a private PostgreSQL logging every statement."""
    cluster = PrivatePostgres({"log_statement": "all", "log_min_error_statement": "info"}).start()
    server = ServerProcess(cluster.url, log_level="debug", access_log=True).start()
    yield cluster, server
    server.stop()
    cluster.destroy()


def test_tricky_names_are_refused_before_they_reach_storage(logged, rng):
    cluster, server = logged
    body = {"json": asset_body(rng)}
    with server.client() as admin:
        make_library(admin, "CONTROL-name")  # a valid name, which must appear in the log (the control)
        before = admin.get("/v1/libraries").json()["items"]
        for trick in TRICKS:
            quoted = urllib.parse.quote(trick, safe="")
            for method, template in NAMED_ROUTES:
                r = admin.request(method, template.replace("{name}", quoted), **body)
                assert r.status_code in (404, 405, 422), (trick, method, template, r.status_code, r.text)
                if r.status_code == 422:
                    assert any(item["loc"][-1] == "name" for item in r.json()["detail"]), r.text
            for path, payload, field in [
                ("/v1/libraries", {"name": trick, "feature_space": "f", "dim": 8, "prompt_len": 2}, "name"),
                ("/v1/libraries/CONTROL-name/merge", {"sources": [trick]}, "sources"),
                ("/v1/keys", {"role": "agent", "libraries": [trick]}, "libraries"),
            ]:
                r = admin.post(path, json=payload)
                assert r.status_code == 422, (trick, path, r.text)
                assert field in r.json()["detail"][0]["loc"], r.text
        after = admin.get("/v1/libraries").json()["items"]
    assert after == before
    statements = cluster.log_text()
    assert "CONTROL-name" in statements  # the log does show names that reach storage
    leaked = [m for m in MARKERS if m in statements]
    assert leaked == [], f"reached PostgreSQL: {leaked}"


def test_no_secret_reaches_a_log(logged, rng):
    """Admin key, agent keys and wrong keys, through successes, 4xx and a database outage:
    none appears in the server's log or the database's statement log (hashes may)."""
    cluster, server = logged
    wrong = "ab_WRONGKEY" + "z" * 30
    with server.client() as admin:
        make_library(admin, "secrets")
        created = admin.post("/v1/keys", json={"role": "agent", "libraries": ["secrets"]}).json()
        late = admin.post("/v1/keys", json={"role": "agent"}).json()
    with server.client(created["key"]) as agent, server.client(wrong) as stranger:
        assert agent.post("/v1/libraries/secrets/assets", json=asset_body(rng)).status_code == 201
        assert agent.post("/v1/libraries/secrets/bridge", json={"mean": [0.0] * 8, "std": [1.0] * 8}).is_success
        assert agent.get("/v1/keys").status_code == 403
        assert agent.post("/v1/libraries/secrets/assets", json={"prompt": "x"}).status_code == 422
        assert stranger.get("/v1/libraries").status_code == 401
    cluster.stop("fast")  # a key seen for the first time while the database is down: its lookup fails
    try:
        with server.client(late["key"]) as newcomer:
            assert newcomer.get("/v1/libraries").status_code == 503
    finally:
        cluster.start()
    with server.client(late["key"]) as newcomer:
        assert newcomer.get("/v1/libraries").status_code == 200
    server_log, statements = server.log_text(), cluster.log_text()
    assert "GET /v1/libraries" in server_log and "database unavailable" in server_log  # the logs are live
    assert auth.hash_key(created["key"]) in statements  # lookups go by hash, and the log shows parameters
    for secret in (ADMIN_KEY, created["key"], late["key"], wrong):
        assert secret not in server_log, "a key reached the server log"
        assert secret not in statements, "a key reached the database"


def test_keys_are_compared_in_constant_time(tmp_path, monkeypatch):
    """Every key check ends in hmac.compare_digest over digests, never ==."""
    calls: list[tuple[str, str]] = []
    real = hmac.compare_digest

    def spy(a, b):
        calls.append((a, b))
        return real(a, b)

    settings = Settings(database_url=f"sqlite:///{tmp_path / 'k.db'}")
    db = open_database(settings)
    ensure_schema(db.write_engine, settings.database_url)
    with db.write() as session:
        _, secret = auth.create_key(session, "agent", None)
    authenticator = auth.Authenticator(db, env_admin_key="env-secret", ttl=0)
    monkeypatch.setattr(auth.hmac, "compare_digest", spy)
    assert authenticator.authenticate("Bearer env-secret").role == "admin"
    assert authenticator.authenticate(f"Bearer {secret}").role == "agent"
    with pytest.raises(auth.Unauthorized):
        authenticator.authenticate("Bearer ab_not-a-key")
    db.dispose()
    digests = {auth.hash_key(k) for k in ("env-secret", secret, "ab_not-a-key")}
    assert {a for a, _ in calls} == digests  # each presented key, as its digest, went through compare_digest
    assert all(len(a) == len(b) == 64 for a, b in calls)


UNPICKLERS = {"pickle", "cPickle", "_pickle", "dill", "joblib", "shelve", "marshal", "cloudpickle"}


def test_nothing_in_the_product_can_unpickle():
    """No import of a pickle-like module; no torch.load, numpy.load, yaml.load, eval or exec."""
    found = []
    for package in PRODUCT:
        for path in (ROOT / package).rglob("*.py"):
            tree = ast.parse(path.read_text(), str(path))
            for node in ast.walk(tree):
                names = []
                if isinstance(node, ast.Import):
                    names = [a.name.split(".")[0] for a in node.names]
                elif isinstance(node, ast.ImportFrom) and node.module:
                    names = [node.module.split(".")[0]]
                if UNPICKLERS & set(names):
                    found.append(f"{path.relative_to(ROOT)}:{node.lineno} imports {names}")
                if isinstance(node, ast.Call):
                    func = ast.unparse(node.func)
                    if func in {"eval", "exec"} or func.endswith(("torch.load", "np.load", "numpy.load", "yaml.load")):
                        found.append(f"{path.relative_to(ROOT)}:{node.lineno} calls {func}")
    assert found == []


def test_a_pickle_posted_as_a_library_file_is_refused_and_not_run(server, admin, lib_name, tmp_path):
    make_library(admin, lib_name)
    canary = tmp_path / "pwned"

    class Payload:  # a pickle that creates the canary file when anything unpickles it
        def __reduce__(self):
            return (exec, (f"open({str(canary)!r}, 'w').write('x')",))

    payload = pickle.dumps(Payload())
    r = admin.post(
        f"/v1/libraries/{lib_name}/import", content=payload, headers={"Content-Type": "application/octet-stream"}
    )
    assert r.status_code == 422 and not canary.exists()
    assert admin.get(f"/v1/libraries/{lib_name}").json()["size"] == 0


def test_oversized_bodies_are_refused_on_every_write_route(server, admin, lib_name):
    make_library(admin, lib_name)
    big = b"0" * (server.settings.max_body_bytes + 1)
    for method, path in [
        ("POST", "/v1/libraries"),
        ("PATCH", f"/v1/libraries/{lib_name}"),
        ("PUT", f"/v1/libraries/{lib_name}/source-stats"),
        ("POST", f"/v1/libraries/{lib_name}/assets"),
        ("POST", f"/v1/libraries/{lib_name}/bridge"),
        ("POST", f"/v1/libraries/{lib_name}/merge"),
        ("POST", "/v1/keys"),
    ]:
        r = admin.request(method, path, content=big, headers={"Content-Type": "application/json"})
        assert r.status_code == 413, (method, path, r.status_code)
    assert admin.get(f"/v1/libraries/{lib_name}").json()["size"] == 0


def test_unknown_hosts_paths_and_methods_do_not_500(server):
    with server.client() as admin:
        for method, path in [("GET", "/v1/nowhere"), ("PUT", "/v1/libraries"), ("TRACE", "/v1/keys")]:
            assert admin.request(method, path).status_code in (404, 405), (method, path)
    with httpx.Client(base_url=server.url, headers={"Authorization": "Basic Zm9vOmJhcg=="}) as basic:
        assert basic.get("/v1/libraries").status_code == 401

"""Schema revisions, the migration itself, and the `assetbridge` command."""

from __future__ import annotations

import os
import subprocess
import sys
import traceback

import pytest
import sqlalchemy as sa
from alembic.autogenerate import compare_metadata
from alembic.migration import MigrationContext

from assetbridge.server.app import create_app
from assetbridge.server.db import open_database
from assetbridge.server.models import Base
from assetbridge.server.schema_version import SchemaMismatch, ensure_schema, head_revision
from assetbridge.server.settings import Settings
from tests.support.live import LiveServer


def cli(*args, url=None):
    env = {**os.environ, **({"ASSETBRIDGE_DATABASE_URL": url} if url else {})}
    return subprocess.run(
        [sys.executable, "-m", "assetbridge.server.cli", *args], capture_output=True, text=True, env=env, cwd="/"
    )


def test_migration_creates_exactly_the_models(database_url):
    db = open_database(Settings(database_url=database_url))
    ensure_schema(db.write_engine, database_url)
    with db.write_engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    db.dispose()
    assert diff == []


@pytest.mark.parametrize(
    ("revision", "says"),
    [("0004", "assetbridge db upgrade"), ("ffff", "newer than this server's")],
    ids=["older", "unknown"],
)
def test_server_refuses_a_database_at_another_revision(database_url, revision, says):
    """An older schema asks for `db upgrade`; one this version does not know, and whose version
    wrote down no compatibility (tests/server/test_upgrades.py has the ones that did), is refused."""
    db = open_database(Settings(database_url=database_url))
    ensure_schema(db.write_engine, database_url)
    with db.write_engine.begin() as conn:
        conn.execute(sa.text("update alembic_version set version_num = :r"), {"r": revision})
        conn.execute(sa.text("delete from schema_compatibility"))
    db.dispose()
    with pytest.raises(SchemaMismatch, match=says):
        create_app(Settings(database_url=database_url))
    out = cli("serve", "--port", "1", url=database_url)
    assert out.returncode == 2 and says in out.stderr


def test_server_refuses_a_foreign_non_empty_database(tmp_path):
    url = f"sqlite:///{tmp_path / 'other.db'}"
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.execute(sa.text("create table customers (id integer)"))
    engine.dispose()
    with pytest.raises(SchemaMismatch, match="customers"):
        create_app(Settings(database_url=url))


def test_db_upgrade_current_and_keys_create_from_the_command_line(tmp_path):
    url = f"sqlite:///{tmp_path / 'cli.db'}"
    up = cli("db", "upgrade", "--database-url", url)
    assert up.returncode == 0 and head_revision() in up.stdout
    current = cli("db", "current", "--database-url", url)
    assert current.stdout.split() == ["database:", head_revision(), "code:", head_revision()]
    created = cli("keys", "create", "--role", "admin", "--database-url", url)
    assert created.returncode == 0, created.stderr
    secret = next(line.split()[1] for line in created.stdout.splitlines() if line.startswith("key:"))
    live = LiveServer(Settings(database_url=url)).start()
    try:
        with live.client(secret) as admin:
            assert (
                admin.post(
                    "/v1/libraries", json={"name": "x", "feature_space": "f", "dim": 4, "prompt_len": 1}
                ).status_code
                == 201
            )
        with live.client("ab_" + "x" * 43) as other:
            assert other.get("/v1/libraries").status_code == 401
    finally:
        live.stop()


def test_openapi_docs_are_served_without_a_cdn(tmp_path):
    """An offline fleet LAN must still get working /docs and /redoc: every script and style
    they load comes from this server."""
    import re

    live = LiveServer(Settings(database_url=f"sqlite:///{tmp_path / 'docs.db'}")).start()
    try:
        with live.client(None) as anon:
            spec = anon.get("/openapi.json").json()
            for page in ("/docs", "/redoc"):
                html = anon.get(page)
                assert html.status_code == 200
                policy = html.headers["content-security-policy"]
                assert "default-src 'self'" in policy and "http" not in policy, policy
                urls = re.findall(r'(?:src|href)="([^"]+)"', html.text)
                assert any(u.endswith(".js") for u in urls), (page, urls)
                for url in urls:
                    assert url.startswith("/"), f"{page} loads {url} from outside the server"
                    assert anon.get(url).status_code == 200, url
    finally:
        live.stop()
    assert "/v1/libraries/{name}/bridge" in spec["paths"]
    assert "B64Tensor" in str(spec)


def test_serve_speaks_https_with_a_given_certificate(tmp_path):
    """`assetbridge serve --ssl-certfile/--ssl-keyfile`: a self-signed certificate on loopback."""
    import time

    import httpx

    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    made = subprocess.run(
        ["openssl", "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
         "-addext", "subjectAltName=IP:127.0.0.1", "-keyout", str(key), "-out", str(cert)],
        capture_output=True, text=True,
    )  # fmt: skip
    assert made.returncode == 0, made.stderr
    half = cli("serve", "--ssl-certfile", str(cert), "--database-url", f"sqlite:///{tmp_path / 'x.db'}")
    assert half.returncode == 2 and "go together" in half.stderr
    import ssl

    from tests.support.live import free_port

    trusted = ssl.create_default_context(cafile=str(cert))
    port = free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "assetbridge.server.cli", "serve", "--port", str(port), "--log-level", "warning",
         "--database-url", f"sqlite:///{tmp_path / 'tls.db'}", "--ssl-certfile", str(cert), "--ssl-keyfile", str(key)],
    )  # fmt: skip
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                r = httpx.get(f"https://127.0.0.1:{port}/healthz", verify=trusted, timeout=2)
                break
            except httpx.TransportError:
                assert time.monotonic() < deadline and proc.poll() is None, "the HTTPS server did not come up"
                time.sleep(0.3)
        assert r.status_code == 200
        from assetbridge.client import AssetBridgeClient

        with AssetBridgeClient(f"https://127.0.0.1:{port}", verify=trusted) as client:
            assert client.healthz()["status"] == "ok"
        with pytest.raises(httpx.TransportError):  # plain HTTP on the TLS port is not answered as HTTP
            httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=2).raise_for_status()
    finally:
        proc.terminate()
        proc.wait(timeout=20)


def test_postgres_connections_carry_statement_and_lock_timeouts_and_keep_the_urls_options(database_url):
    if database_url.startswith("sqlite"):
        pytest.skip("PostgreSQL settings")
    db = open_database(Settings(database_url=database_url, db_statement_timeout_ms=1234))
    try:
        with db.read() as session:
            shown = [
                session.execute(sa.text(f"show {name}")).scalar_one() for name in ("statement_timeout", "lock_timeout")
            ]
            path = session.execute(sa.text("show search_path")).scalar_one()
    finally:
        db.dispose()
    assert shown == ["1234ms", "1234ms"]
    assert "t_" in path  # the test URL's own options (its schema) survive


def test_fastapis_opentelemetry_is_off_unless_the_setting_asks_for_it(tmp_path):
    """Off by default (no provider lookups per request); ASSETBRIDGE_OPENTELEMETRY=true leaves
    FastAPI's own defaults in force, as they were before the setting existed."""
    import inspect

    from fastapi import FastAPI

    if "telemetry" not in inspect.signature(FastAPI.__init__).parameters:
        pytest.skip("this FastAPI has no native telemetry")
    url = f"sqlite:///{tmp_path / 'otel.db'}"
    plain = create_app(Settings(database_url=url))
    assert not plain._native_telemetry.enabled()
    assert not any(plain._telemetry[part] for part in ("tracing", "metrics", "logs"))
    traced = create_app(Settings(database_url=url, opentelemetry=True))
    assert all(traced._telemetry[part] for part in ("tracing", "metrics", "logs"))


@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_workers_starting_together_on_an_empty_database_all_start(kind, tmp_path, request):
    """Workers that start at the same moment on one empty database: one migrates, the others find the
    schema in place; none mistakes the migration committing under it for a foreign schema (a check of
    the revision and the tables outside the migration's lock did, now and then, under load), and on
    SQLite none fails to open the new file while another switches it to WAL."""
    import threading

    from tests.support.stores import make_database_url

    for trial in range(8):
        url = make_database_url(kind, tmp_path / str(trial), request) if kind == "postgresql" else None
        if url is None:
            (tmp_path / str(trial)).mkdir()
            url = f"sqlite:///{tmp_path / str(trial) / 'assetbridge.db'}"
        dbs = [open_database(Settings(database_url=url)) for _ in range(6)]
        barrier, outcomes = threading.Barrier(len(dbs)), []

        def start(db, url=url, barrier=barrier, outcomes=outcomes):
            barrier.wait()
            try:
                outcomes.append(ensure_schema(db.write_engine, url))
            except Exception as exc:  # noqa: BLE001 - recorded (with where it came from), asserted below
                outcomes.append("".join(traceback.format_exception(exc)))

        threads = [threading.Thread(target=start, args=(db,)) for db in dbs]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for db in dbs:
            db.dispose()
        assert outcomes == [head_revision()] * len(dbs), outcomes

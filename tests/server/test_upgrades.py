"""Upgrades: the schema's compatibility record, `db downgrade`, migrations without the request
timeouts, and a rolling upgrade from the previous release with both versions running on one
PostgreSQL database (docs/deployment.md, "Upgrades")."""

from __future__ import annotations

import subprocess
import sys
import threading
import time

import httpx
import numpy as np
import pytest
import sqlalchemy as sa

from assetbridge.schemas import __version__
from assetbridge.server.app import create_app
from assetbridge.server.db import open_database
from assetbridge.server.schema_version import (
    SchemaMismatch,
    current_revision,
    ensure_schema,
    head_revision,
    migration_settings,
    serves_from,
)
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.stores import make_database_url


def cli(*args: str, url: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "assetbridge.server.cli", *args, "--database-url", url],
        capture_output=True,
        text=True,
    )


def _set_revision(url: str, revision: str, oldest: str | None) -> None:
    """Make the database look as a newer version left it: at `revision`, serving code from `oldest` on."""
    engine = sa.create_engine(url)
    with engine.begin() as conn:
        conn.execute(sa.text("update alembic_version set version_num = :r"), {"r": revision})
        if oldest is not None:
            conn.execute(
                sa.text("insert into schema_compatibility (revision, serves_from) values (:r, :o)"),
                {"r": revision, "o": oldest},
            )
    engine.dispose()


def test_every_migration_says_which_code_serves_its_schema():
    known = serves_from()
    assert head_revision() in known and all(oldest in known for oldest in known.values())
    assert known["0006"] == "0005"  # additive: 0.1.0 servers keep serving through it
    assert known["0007"] == "0005"  # additive (the source action prior): 0.1.0 and 0.2.0 servers keep serving


def test_a_server_runs_on_a_newer_schema_that_still_serves_its_code(database_url):
    db = open_database(Settings(database_url=database_url))
    ensure_schema(db.write_engine, database_url)
    db.dispose()
    _set_revision(database_url, "9001", oldest=head_revision())  # a newer version's additive migration
    app = create_app(Settings(database_url=database_url))
    assert app.version == __version__


def test_a_server_refuses_a_newer_schema_that_no_longer_serves_it(database_url):
    db = open_database(Settings(database_url=database_url))
    ensure_schema(db.write_engine, database_url)
    db.dispose()
    _set_revision(database_url, "9002", oldest="9002")  # a newer version's contract migration
    with pytest.raises(SchemaMismatch, match=r"'9002' \(it serves code from revision '9002' on\), newer"):
        create_app(Settings(database_url=database_url))
    refused = cli("db", "upgrade", url=database_url)  # nor may this version migrate what it does not know
    assert refused.returncode == 2 and "does not know" in refused.stderr, refused.stderr


def test_db_downgrade_takes_every_migration_back_and_upgrade_brings_them_again(database_url):
    up = cli("db", "upgrade", url=database_url)
    assert up.returncode == 0 and f"schema at revision {head_revision()}" in up.stdout, up.stderr
    one = cli("db", "downgrade", url=database_url)
    previous = f"{int(head_revision()) - 1:04d}"  # revisions are numbered in order
    assert one.returncode == 0 and f"schema at revision {previous}" in one.stdout, one.stderr
    with pytest.raises(SchemaMismatch, match="assetbridge db upgrade"):
        create_app(Settings(database_url=database_url))
    to_base = cli("db", "downgrade", "--to", "base", url=database_url)
    assert to_base.returncode == 0 and "base (empty)" in to_base.stdout, to_base.stderr
    engine = sa.create_engine(database_url)
    assert set(sa.inspect(engine).get_table_names()) <= {"alembic_version"}
    engine.dispose()
    again = cli("db", "upgrade", url=database_url)
    assert again.returncode == 0, again.stderr
    db = open_database(Settings(database_url=database_url))
    assert current_revision(db.read_engine) == head_revision()
    db.dispose()
    nowhere = cli("db", "downgrade", "--to", "0042", url=database_url)
    assert nowhere.returncode == 2 and "cannot downgrade to '0042'" in nowhere.stderr


@pytest.mark.postgres
def test_migrations_run_without_the_request_timeouts(postgres_url):
    settings = Settings(database_url=postgres_url, db_statement_timeout_ms=1234)
    timeouts = []
    for given in (settings, migration_settings(settings)):
        db = open_database(given)
        with db.write_engine.connect() as conn:
            timeouts.append(conn.execute(sa.text("show statement_timeout")).scalar_one())
        db.dispose()
    assert timeouts == ["1234ms", "0"]


class Load:
    """Submissions and bridges, one after another, against whichever server `target` names (a load
    balancer moving its traffic); every answer is kept."""

    def __init__(self, library: str) -> None:
        self.library = library
        self.target: str | None = None
        self.answers: list[tuple[str, str, int]] = []  # (server, request, status)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.submitted = 0

    def start(self, target: str) -> Load:
        self.target = target
        self._thread.start()
        return self

    def _run(self) -> None:
        rng = np.random.default_rng(0)
        headers = {"Authorization": f"Bearer {ADMIN_KEY}"}
        with httpx.Client(headers=headers, timeout=30) as client:
            while not self._stop.is_set():
                target = self.target
                assert target is not None
                for kind, method, path, body in (
                    ("submit", "POST", f"/v1/libraries/{self.library}/assets", asset_body(rng)),
                    ("bridge", "POST", f"/v1/libraries/{self.library}/bridge", {"mean": [0.0] * 8, "std": [1.0] * 8}),
                ):
                    try:
                        status = client.request(method, target + path, json=body).status_code
                    except httpx.HTTPError as exc:
                        status = -1
                        self.answers.append((target, f"{kind}: {exc!r}", status))
                        continue
                    self.answers.append((target, kind, status))
                    self.submitted += kind == "submit" and status == 201

    def wait_for(self, server: str, count: int, timeout: float = 30) -> None:
        deadline = time.monotonic() + timeout
        while sum(a[0] == server for a in self.answers) < count:
            assert time.monotonic() < deadline, f"the load made fewer than {count} requests to {server}"
            time.sleep(0.05)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=30)


@pytest.mark.slow
@pytest.mark.postgres
def test_a_rolling_upgrade_from_the_previous_release_loses_no_request(previous_release, request, tmp_path):
    """The previous release serves; `db upgrade` (this version) migrates under it while it keeps
    answering; this version starts beside it; the traffic moves over, and only then does the old
    one stop. Every request in all of it is answered with success."""
    url = make_database_url("postgresql", tmp_path, request)
    old = ServerProcess(url, interpreter=tuple(previous_release.interpreter), env=previous_release.env).start()
    new = None
    try:
        with httpx.Client(base_url=old.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}) as admin:
            assert "version" not in admin.get("/healthz").json()  # 0.1.0 did not say its version
            body = {"name": "fleet", "feature_space": "test@1", "dim": 8, "prompt_len": 2, "k_max": 1024}
            assert admin.post("/v1/libraries", json=body).status_code == 201
        load = Load("fleet").start(old.url)
        load.wait_for(old.url, 20)

        upgraded = cli("db", "upgrade", url=url)
        assert upgraded.returncode == 0 and f"schema at revision {head_revision()}" in upgraded.stdout, upgraded.stderr
        served = sum(a[0] == old.url for a in load.answers)
        load.wait_for(old.url, served + 20)  # the old server goes on serving on the new schema

        new = ServerProcess(url).start()
        assert httpx.get(new.url + "/healthz").json() == {"status": "ok", "version": __version__}
        load.target = new.url  # the balancer moves the traffic, then the old one stops
        load.wait_for(new.url, 20)
        old.stop()
        on_new = sum(a[0] == new.url for a in load.answers)
        load.wait_for(new.url, on_new + 20)
        load.stop()

        failed = [a for a in load.answers if not 200 <= a[2] < 300]
        assert not failed, failed[:5]
        assert {a[0] for a in load.answers} == {old.url, new.url}
        with httpx.Client(base_url=new.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}) as admin:
            assert admin.get("/v1/libraries/fleet").json()["size"] == load.submitted

        # 0.1.0 knew no compatibility record: once stopped, it does not start on the new schema
        refused = previous_release.run("serve", "--port", "1", env={"ASSETBRIDGE_DATABASE_URL": url})
        assert refused.returncode == 2 and head_revision() in refused.stderr, refused.stderr
    finally:
        old.stop()
        if new is not None:
            new.stop()

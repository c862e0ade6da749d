"""Backups with PostgreSQL's own tools, as docs/deployment.md ("Backups") says: pg_dump of a serving
deployment, pg_restore into a new database, and a server on the copy that holds the same libraries,
assets, snapshots and keys, and takes new submissions (its id sequences came along)."""

from __future__ import annotations

import shutil
import subprocess
import uuid

import numpy as np
import pytest
import sqlalchemy as sa
from sqlalchemy.engine import make_url

from assetbridge.schemas.library_file import LibraryFile
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, LiveServer
from tests.support.stores import IN_CI


def _tool(name: str) -> str:
    found = shutil.which(name)
    if found is None:
        if IN_CI:
            pytest.fail(f"{name} (PostgreSQL's client tools) is not installed")
        pytest.skip(f"{name} is not installed")
    return found


@pytest.fixture
def two_databases(postgres_url):
    """(original, restored): two new, empty databases on the test server, dropped afterwards."""
    names = [f"ab_backup_{uuid.uuid4().hex[:8]}", f"ab_restored_{uuid.uuid4().hex[:8]}"]
    admin = sa.create_engine(postgres_url, isolation_level="AUTOCOMMIT")
    with admin.connect() as conn:
        for name in names:
            conn.execute(sa.text(f'create database "{name}"'))
    base = make_url(postgres_url)
    yield [base.set(database=name).render_as_string(hide_password=False) for name in names]
    with admin.connect() as conn:
        for name in names:
            conn.execute(sa.text(f'drop database if exists "{name}" with (force)'))
    admin.dispose()


def _libpq(url: str) -> str:
    """The SQLAlchemy URL as PostgreSQL's tools take it (no +driver)."""
    return make_url(url).set(drivername="postgresql").render_as_string(hide_password=False)


@pytest.mark.postgres
def test_pg_dump_of_a_serving_deployment_restores_into_a_working_copy(two_databases, tmp_path):
    pg_dump, pg_restore = _tool("pg_dump"), _tool("pg_restore")
    original, restored = two_databases
    rng = np.random.default_rng(0)
    server = LiveServer(Settings(database_url=original, admin_key=ADMIN_KEY)).start()
    try:
        with server.client() as admin:
            make_library(admin, "kept", k_max=4)
            for _ in range(6):
                assert admin.post("/v1/libraries/kept/assets", json=asset_body(rng)).status_code == 201
            snapshot = admin.post("/v1/libraries/kept/snapshots").json()
            agent = admin.post("/v1/keys", json={"role": "agent", "libraries": ["kept"]}).json()
            before = admin.get("/v1/libraries/kept").json()
            exported = LibraryFile.decode(admin.get("/v1/libraries/kept/export").content)
            # the dump is taken while the server serves (pg_dump reads one consistent snapshot)
            dump = tmp_path / "assetbridge.dump"
            out = subprocess.run(
                [pg_dump, "--format=custom", "--file", str(dump), _libpq(original)], capture_output=True, text=True
            )
            assert out.returncode == 0, out.stderr
    finally:
        server.stop()

    out = subprocess.run(
        [pg_restore, "--no-owner", "--exit-on-error", "--dbname", _libpq(restored), str(dump)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr
    copy = LiveServer(Settings(database_url=restored, admin_key=ADMIN_KEY)).start()
    try:
        with copy.client() as admin:
            after = admin.get("/v1/libraries/kept").json()
            for field in ("size", "version", "submissions", "k_max", "admission", "created_at"):
                assert after[field] == before[field], field
            again = LibraryFile.decode(admin.get("/v1/libraries/kept/export").content)
            assert np.array_equal(again.prompts, exported.prompts) and np.array_equal(again.stats, exported.stats)
            assert [s["id"] for s in admin.get("/v1/libraries/kept/snapshots").json()] == [snapshot["id"]]
            assert admin.post("/v1/libraries/kept/assets", json=asset_body(rng)).status_code == 201  # sequences too
        with copy.client(agent["key"]) as robot:  # the keys came along
            assert (
                robot.post("/v1/libraries/kept/bridge", json={"mean": [0.0] * 8, "std": [1.0] * 8}).status_code == 200
            )
    finally:
        copy.stop()

"""Database URLs under test: SQLite files and fresh PostgreSQL schemas.

Database tests run on SQLite (a file in tmp_path) and on PostgreSQL. The
PostgreSQL URL comes from ASSETBRIDGE_TEST_POSTGRES_URL, default the machine's
local server. Unreachable PostgreSQL skips those tests on a laptop, but fails
them when CI=true, so CI can never go green without having run them.
"""

from __future__ import annotations

import os
import uuid

import pytest

POSTGRES_URL = os.environ.get("ASSETBRIDGE_TEST_POSTGRES_URL", "postgresql+psycopg://postgres@127.0.0.1:5432/test")
IN_CI = os.environ.get("CI", "").lower() in {"1", "true", "yes"}


def _postgres_or_bail() -> str:
    sqlalchemy = pytest.importorskip("sqlalchemy")
    try:
        engine = sqlalchemy.create_engine(POSTGRES_URL, connect_args={"connect_timeout": 3})
        with engine.connect() as conn:
            conn.execute(sqlalchemy.text("select 1"))
        engine.dispose()
    except Exception as exc:  # any driver error means: no usable PostgreSQL
        message = f"PostgreSQL unreachable at {POSTGRES_URL}: {exc.__class__.__name__}: {exc}"
        if IN_CI:
            pytest.fail(message + " (CI=true: database tests must run)")
        pytest.skip(message)
    return POSTGRES_URL


@pytest.fixture(scope="session")
def postgres_url() -> str:
    return _postgres_or_bail()


def make_database_url(kind: str, directory, request) -> str:
    """An empty database of the given kind; PostgreSQL gets a fresh schema dropped at teardown."""
    if kind == "sqlite":
        return f"sqlite:///{directory / 'assetbridge.db'}"
    import sqlalchemy

    base = request.getfixturevalue("postgres_url")
    schema = f"t_{uuid.uuid4().hex[:12]}"
    admin = sqlalchemy.create_engine(base)
    with admin.begin() as conn:
        conn.execute(sqlalchemy.text(f'create schema "{schema}"'))
    request.addfinalizer(lambda: _drop_schema(admin, schema))
    separator = "&" if "?" in base else "?"
    return f"{base}{separator}options=-csearch_path%3D{schema}"


@pytest.fixture(params=["sqlite", "postgresql"])
def database_url(request, tmp_path) -> str:
    return make_database_url(request.param, tmp_path, request)


@pytest.fixture
def db(database_url):
    """An opened server Database (assetbridge.server.db) at the current schema, on each kind."""
    from assetbridge.server.db import open_database
    from assetbridge.server.schema_version import ensure_schema
    from assetbridge.server.settings import Settings

    database = open_database(Settings(database_url=database_url))
    ensure_schema(database.write_engine, database_url)
    yield database
    database.dispose()


def _drop_schema(engine, schema: str) -> None:
    import sqlalchemy

    with engine.begin() as conn:
        conn.execute(sqlalchemy.text(f'drop schema if exists "{schema}" cascade'))
    engine.dispose()

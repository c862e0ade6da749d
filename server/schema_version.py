"""The database schema revision: migrate an empty database once, refuse a foreign one.

Several workers may start at once against one empty database; the migration
runs under a lock (a PostgreSQL advisory lock, or an exclusive SQLite
transaction), and whoever gets the lock second finds the schema in place.
"""

from __future__ import annotations

from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from sqlalchemy import Connection, Engine, inspect, text

import assetbridge.migrations as migrations_package

_ADVISORY_LOCK = 0x61737362  # "assb"


class SchemaMismatch(RuntimeError):
    """The database's schema revision is not the one this code expects."""


def alembic_config(url: str) -> Config:
    config = Config()
    config.set_main_option("script_location", str(Path(migrations_package.__file__).parent))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def head_revision() -> str:
    head = ScriptDirectory.from_config(alembic_config("sqlite://")).get_current_head()
    if head is None:  # the package ships its migrations: only a broken install has none
        raise RuntimeError("assetbridge's migrations are missing from this install")
    return head


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def upgrade(engine: Engine, url: str) -> str:
    """Bring the database to head (what `assetbridge db upgrade` runs)."""
    with engine.begin() as conn:
        _lock(conn)
        _upgrade(conn, url)
    return head_revision()


def _upgrade(conn: Connection, url: str) -> None:
    config = alembic_config(url)
    config.attributes["connection"] = conn
    command.upgrade(config, "head")


def ensure_schema(engine: Engine, url: str, *, migrate_empty: bool = True) -> str:
    """Migrate an empty database; refuse one at another revision. Returns the revision."""
    head = head_revision()
    revision = current_revision(engine)
    if revision == head:
        return head
    if revision is None and migrate_empty:
        # Decided again under the lock: a worker migrating at the same moment may commit between a read of
        # the revision and a look at the tables, which would make its fresh schema look foreign.
        with engine.begin() as conn:
            _lock(conn)
            revision = MigrationContext.configure(conn).get_current_revision()
            if revision == head:
                return head
            if revision is None:
                tables = set(inspect(conn).get_table_names()) - {"alembic_version"}
                if tables:
                    raise SchemaMismatch(
                        f"the database at {_safe(url)} holds tables {sorted(tables)[:5]} but no assetbridge schema "
                        "revision; point the server at an empty database or an assetbridge one"
                    )
                _upgrade(conn, url)
                return head
    raise SchemaMismatch(
        f"the database at {_safe(url)} is at schema revision {revision!r} but this server needs {head!r}; "
        f"run `assetbridge db upgrade --database-url ...` (after a backup) and start again"
    )


def _lock(conn: Connection) -> None:
    if conn.dialect.name == "postgresql":
        conn.execute(text("select pg_advisory_xact_lock(:k)"), {"k": _ADVISORY_LOCK})


def _safe(url: str) -> str:
    """The URL without its password, for messages."""
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)

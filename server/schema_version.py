"""The database schema revision: migrate an empty database once, refuse a foreign one, and let
two versions share one database during a rolling upgrade.

Several workers may start at once against one empty database; the migration
runs under a lock (a PostgreSQL advisory lock, or an exclusive SQLite
transaction), and whoever gets the lock second finds the schema in place.

Rolling upgrades: every migration names `serves_from`, the oldest code revision (a server's head)
that can serve the schema it leaves: the previous head for an additive ("expand") migration, itself
for one that removes or changes what older code reads ("contract", the default). `upgrade` writes
them into the schema_compatibility table, so a server that finds the database at a newer revision,
one its own migrations do not know, can still tell whether it may serve it.
"""

from __future__ import annotations

import logging
from pathlib import Path

from alembic import command
from alembic.config import Config
from alembic.runtime.migration import MigrationContext
from alembic.script import ScriptDirectory
from alembic.util import CommandError
from sqlalchemy import Connection, Engine, column, inspect, text
from sqlalchemy import table as table_clause

import assetbridge.migrations as migrations_package

from .settings import Settings

_ADVISORY_LOCK = 0x61737362  # "assb"
COMPATIBILITY_TABLE = "schema_compatibility"

log = logging.getLogger("assetbridge.server")


class SchemaMismatch(RuntimeError):
    """The database's schema revision is not the one this code expects."""


def alembic_config(url: str) -> Config:
    config = Config()
    config.set_main_option("script_location", str(Path(migrations_package.__file__).parent))
    config.set_main_option("sqlalchemy.url", url.replace("%", "%%"))
    return config


def _scripts() -> ScriptDirectory:
    return ScriptDirectory.from_config(alembic_config("sqlite://"))


def head_revision() -> str:
    head = _scripts().get_current_head()
    if head is None:  # the package ships its migrations: only a broken install has none
        raise RuntimeError("assetbridge's migrations are missing from this install")
    return head


def serves_from() -> dict[str, str]:
    """Each revision this code knows -> the oldest code revision that can serve its schema."""
    return {
        script.revision: str(getattr(script.module, "serves_from", script.revision))
        for script in _scripts().walk_revisions()
    }


def current_revision(engine: Engine) -> str | None:
    with engine.connect() as conn:
        return MigrationContext.configure(conn).get_current_revision()


def migration_settings(settings: Settings) -> Settings:
    """The settings a migration's connection uses: the server's, without its statement and lock
    timeouts (which bound a request, and would stop a long migration halfway)."""
    return settings.model_copy(update={"db_statement_timeout_ms": 0})


def upgrade(engine: Engine, url: str) -> str:
    """Bring the database to head (what `assetbridge db upgrade` runs)."""
    with engine.begin() as conn:
        _lock(conn)
        _known_or_refuse(conn, url, "upgrade")
        _upgrade(conn, url)
    return head_revision()


def downgrade(engine: Engine, url: str, target: str = "-1") -> str | None:
    """Take the database back to `target` (a revision, or -N for N steps; what `assetbridge db
    downgrade` runs). Returns the revision it is at after."""
    with engine.begin() as conn:
        _lock(conn)
        _known_or_refuse(conn, url, "downgrade")
        config = alembic_config(url)
        config.attributes["connection"] = conn
        try:
            command.downgrade(config, target)
        except CommandError as exc:
            raise SchemaMismatch(f"cannot downgrade to {target!r}: {exc}") from None
        return MigrationContext.configure(conn).get_current_revision()


def _known_or_refuse(conn: Connection, url: str, what: str) -> None:
    revision = MigrationContext.configure(conn).get_current_revision()
    if revision is not None and revision not in serves_from():
        raise SchemaMismatch(
            f"the database at {_safe(url)} is at schema revision {revision!r}, which this version "
            f"(its newest is {head_revision()!r}) does not know; {what} it with the version that made it"
        )


def _upgrade(conn: Connection, url: str) -> None:
    config = alembic_config(url)
    config.attributes["connection"] = conn
    command.upgrade(config, "head")
    if inspect(conn).has_table(COMPATIBILITY_TABLE):
        table = table_clause(COMPATIBILITY_TABLE, column("revision"), column("serves_from"))
        rows = serves_from()
        conn.execute(table.delete().where(table.c.revision.in_(list(rows))))
        conn.execute(table.insert(), [{"revision": r, "serves_from": oldest} for r, oldest in rows.items()])


def oldest_served(engine: Engine, revision: str) -> str | None:
    """The oldest code revision that can serve the database's schema `revision`, as the version that
    made it wrote down (None: it wrote nothing)."""
    with engine.connect() as conn:
        if not inspect(conn).has_table(COMPATIBILITY_TABLE):
            return None
        value = conn.execute(
            text(f"select serves_from from {COMPATIBILITY_TABLE} where revision = :r"), {"r": revision}
        ).scalar()
    return None if value is None else str(value)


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
    known = serves_from()
    if revision is not None and revision not in known:  # a newer version upgraded it
        oldest = oldest_served(engine, revision)
        if oldest is not None and oldest in known:
            log.info(
                "the database is at schema revision %s, newer than this server's %s; it serves code from %s on, "
                "so this server runs (a rolling upgrade: stop it once the new version serves)",
                revision,
                head,
                oldest,
            )
            return revision
        needs = f" (it serves code from revision {oldest!r} on)" if oldest else ""
        raise SchemaMismatch(
            f"the database at {_safe(url)} is at schema revision {revision!r}{needs}, newer than this server's "
            f"{head!r}; run the version that upgraded it"
        )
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

"""The `assetbridge` command: serve, db, keys, snapshots, demo, and the fleet commands over
REST (remote, libraries, library, events: assetbridge.client.cli; docs/cli.md).

Subcommands import what they need lazily, so `assetbridge --help` works with
only the core installed.
"""

from __future__ import annotations

import argparse
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

DEFAULT_DATABASE = "sqlite:///./assetbridge.db"

if TYPE_CHECKING:
    from .settings import Settings

try:  # the fleet commands need httpx (the [cli] extra); without it the others still work
    from assetbridge.client import cli as fleet
except ImportError:  # pragma: no cover - depends on the install
    fleet = None  # type: ignore[assignment]  # the module where it imports, None where it cannot


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["demo"]:  # the demo parses its own options
        return _run_demo(argparse.Namespace(demo_args=argv[1:]))
    parser = argparse.ArgumentParser(
        prog="assetbridge", description="Shared test-time-adaptation assets for embodied agents."
    )
    parser.add_argument("--version", action="version", version=f"assetbridge {_version()}")
    commands = parser.add_subparsers(dest="command", required=True)

    serve = commands.add_parser(
        "serve",
        help="run the asset-library server",
        description="Run the asset-library server. Every option can also come from the environment "
        "(ASSETBRIDGE_HOST, ASSETBRIDGE_PORT, ...; docs/deployment.md has the table); a flag wins.",
    )
    serve.add_argument("--host", default=None, help="address to listen on (default $ASSETBRIDGE_HOST or 127.0.0.1)")
    serve.add_argument("--port", type=int, default=None, help="TCP port (default $ASSETBRIDGE_PORT or 8000)")
    serve.add_argument(
        "--database-url", default=None, help=f"SQLAlchemy URL (default $ASSETBRIDGE_DATABASE_URL or {DEFAULT_DATABASE})"
    )
    serve.add_argument("--workers", type=int, default=None, help="worker processes (default $ASSETBRIDGE_WORKERS or 1)")
    serve.add_argument("--log-level", default=None, help="default $ASSETBRIDGE_LOG_LEVEL or info")
    serve.add_argument(
        "--access-log",
        action="store_const",
        const=True,
        default=None,
        help="log every request (method, path, status); off by default for speed",
    )
    serve.add_argument("--ssl-certfile", default=None, help="serve HTTPS with this PEM certificate (chain)")
    serve.add_argument("--ssl-keyfile", default=None, help="the certificate's PEM private key")
    serve.add_argument(
        "--root-path", default=None, help="the path prefix a reverse proxy serves this server under (e.g. /assetbridge)"
    )
    serve.add_argument(
        "--forwarded-allow-ips",
        default=None,
        help="addresses whose X-Forwarded-* headers are trusted (default 127.0.0.1)",
    )
    serve.set_defaults(run=_serve)

    db = commands.add_parser("db", help="database schema")
    db_commands = db.add_subparsers(dest="db_command", required=True)
    for name, helptext in (
        ("upgrade", "migrate the database to this version's schema (no statement timeout applies)"),
        ("downgrade", "take the schema back one migration, or to --to REVISION (after a backup)"),
        ("current", "print the schema revision"),
    ):
        sub = db_commands.add_parser(name, help=helptext)
        sub.add_argument("--database-url", default=None)
        if name == "downgrade":
            sub.add_argument(
                "--to", default="-1", metavar="REVISION", help="a revision (e.g. 0005), -N for N steps, or base"
            )
        sub.set_defaults(run=_db)

    keys = commands.add_parser("keys", help="API keys")
    key_commands = keys.add_subparsers(dest="keys_command", required=True)
    create = key_commands.add_parser(
        "create",
        help="create a key and print its secret (shown once): over REST, or straight in the database "
        "with --database-url (the first admin key)",
    )
    create.add_argument("--role", choices=["admin", "agent"], required=True)
    create.add_argument("--libraries", default=None, help="comma-separated scope (default: all libraries)")
    create.add_argument("--database-url", default=None, help="write the key into this database, not over REST")
    create.add_argument("-r", "--remote", default=None, help="a remote's name (default: $ASSETBRIDGE_URL)")
    create.add_argument("--json", action="store_true", help="print JSON for scripts")
    create.set_defaults(run=_keys_create)
    if fleet is not None:
        fleet.add_key_commands(key_commands)

    snapshots = commands.add_parser("snapshots", help="a library's snapshots on a running server (admin key)")
    snap_commands = snapshots.add_subparsers(dest="snapshots_command", required=True)
    for name, helptext, takes_id in (
        ("create", "keep a point-in-time copy of LIBRARY", False),
        ("list", "list LIBRARY's snapshots, newest first", False),
        ("restore", "put LIBRARY back as snapshot ID holds it", True),
        ("delete", "delete snapshot ID of LIBRARY", True),
    ):
        sub = snap_commands.add_parser(name, help=helptext)
        sub.add_argument("library", metavar="[REMOTE:]LIBRARY")
        if takes_id:
            sub.add_argument("snapshot_id")
        _remote_options(sub)
        sub.set_defaults(run=_snapshots)

    if fleet is not None:
        fleet.add_commands(commands)

    demo = commands.add_parser(
        "demo", help="run the fleet demo on DigitNav-C (see `assetbridge demo --help`)", add_help=False
    )
    demo.add_argument("demo_args", nargs=argparse.REMAINDER)
    demo.set_defaults(run=_run_demo)

    args = parser.parse_args(argv)
    handler = args.run
    if getattr(handler, "__module__", "") == getattr(fleet, "__name__", None):
        return fleet.run(args, handler)
    try:
        return int(handler(args) or 0)
    except SettingsProblem as exc:
        print(f"assetbridge: {exc}", file=sys.stderr)
        return 2


def _version() -> str:
    from assetbridge.schemas.version import __version__

    return __version__


def _remote_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--server", default=None, help="the server's URL (default $ASSETBRIDGE_URL or http://127.0.0.1:8000)"
    )
    parser.add_argument("--key", default=None, help="an admin API key (default $ASSETBRIDGE_KEY)")


def _snapshots(args: argparse.Namespace) -> int:
    if fleet is None:
        return _needs_cli()
    from assetbridge.client.remotes import Remote, Remotes

    def command(args: argparse.Namespace) -> tuple[str, Any]:
        ref = Remotes().library(args.library)
        remote = ref.remote
        if args.server or args.key:  # the older flags name the server directly
            remote = Remote("given", args.server or remote.url)
        out: object
        with fleet.client_for(remote, key=args.key) as client:
            if args.snapshots_command == "create":
                out = client.create_snapshot(ref.library)
            elif args.snapshots_command == "list":
                out = client.list_snapshots(ref.library)
            elif args.snapshots_command == "restore":
                out = client.restore_snapshot(ref.library, args.snapshot_id)
            else:
                client.delete_snapshot(ref.library, args.snapshot_id)
                out = {"deleted": args.snapshot_id}
        return "", fleet.plain(out)

    args.json = True  # snapshots print JSON, as they always have
    return fleet.run(args, command)


def _needs_cli() -> int:
    print("assetbridge: this command needs the [cli] extra: pip install 'assetbridge[cli]'", file=sys.stderr)
    return 2


def _database_url(args: argparse.Namespace) -> str:
    return _settings(args).database_url


def _settings(args: argparse.Namespace, **overrides: Any) -> Settings:
    """The environment's settings (ASSETBRIDGE_* and ASSETBRIDGE_*_FILE), the command's flags over them;
    a bad value ends the command with the variable's name (SettingsProblem)."""
    from pydantic import ValidationError

    from .settings import PREFIX, Settings, SettingsFileError

    if getattr(args, "database_url", None):
        overrides["database_url"] = args.database_url
    try:
        return Settings(**overrides)
    except SettingsFileError as exc:
        raise SettingsProblem(str(exc)) from None
    except ValidationError as exc:

        def named(loc: tuple[Any, ...]) -> str:
            if not loc:
                return "settings"
            field = str(loc[0])
            return "--" + field.replace("_", "-") if field in overrides else PREFIX + field.upper()

        raise SettingsProblem("; ".join(f"{named(e['loc'])}: {e['msg']}" for e in exc.errors())) from None


class SettingsProblem(Exception):
    """A setting the command cannot use, said in the user's terms (a flag or a variable)."""


SERVE_FLAGS = (
    "host",
    "port",
    "workers",
    "log_level",
    "access_log",
    "ssl_certfile",
    "ssl_keyfile",
    "root_path",
    "forwarded_allow_ips",
)


def _needs_server() -> int | None:
    """2 with a message where the server cannot run: it needs Python >= 3.11 and the [server] extra."""
    if sys.version_info < (3, 11):
        print(
            f"assetbridge: the server needs Python 3.11 or newer (this is {sys.version.split()[0]}); the client "
            "and the fleet commands run here",
            file=sys.stderr,
        )
        return 2
    try:
        import sqlalchemy  # noqa: F401
        import uvicorn  # noqa: F401
    except ImportError as exc:
        print(
            f"assetbridge: this command needs the [server] extra: pip install 'assetbridge[server]' ({exc})",
            file=sys.stderr,
        )
        return 2
    return None


def _serve(args: argparse.Namespace) -> int:
    refused = _needs_server()
    if refused is not None:
        return refused
    import uvicorn

    from .db import open_database
    from .schema_version import SchemaMismatch, ensure_schema, migration_settings
    from .settings import PREFIX

    flags = {name: getattr(args, name) for name in SERVE_FLAGS if getattr(args, name) is not None}
    try:
        settings = _settings(args, **flags)
    except SettingsProblem as exc:
        print(f"assetbridge: {exc}", file=sys.stderr)
        return 2
    if bool(settings.ssl_certfile) != bool(settings.ssl_keyfile):
        print("assetbridge: --ssl-certfile and --ssl-keyfile go together", file=sys.stderr)
        return 2
    for path in filter(None, (settings.ssl_certfile, settings.ssl_keyfile)):
        if not os.path.isfile(path):
            print(f"assetbridge: no such file: {path}", file=sys.stderr)
            return 2
    # The workers build their app from the environment: what the flags changed goes there (and the
    # _FILE twin of a value given as a flag leaves, or the worker would see both and refuse).
    if args.database_url:
        flags["database_url"] = args.database_url
    for name, value in flags.items():
        os.environ[f"{PREFIX}{name.upper()}"] = str(value)
        os.environ.pop(f"{PREFIX}{name.upper()}_FILE", None)
    db = open_database(migration_settings(settings))  # a first migration may take long
    try:
        ensure_schema(db.write_engine, settings.database_url)
        warning = _connection_budget(db.write_engine, settings)
    except SchemaMismatch as exc:
        print(f"assetbridge: {exc}", file=sys.stderr)
        return 2
    finally:
        db.dispose()
    if warning:
        print(f"assetbridge: warning: {warning}", file=sys.stderr)
    with _shared_metrics(settings):
        uvicorn.run(
            "assetbridge.server.app:create_app",
            factory=True,
            host=settings.host,
            port=settings.port,
            workers=settings.workers,
            loop="uvloop",
            http="httptools",
            log_level=settings.log_level,
            access_log=settings.access_log,
            ssl_certfile=settings.ssl_certfile,
            ssl_keyfile=settings.ssl_keyfile,
            proxy_headers=settings.proxy_headers,
            forwarded_allow_ips=settings.forwarded_allow_ips,
            root_path=settings.root_path,
        )
    return 0


def _connection_budget(engine: Any, settings: Settings) -> str | None:
    """A warning when the workers' pools together may open more connections than PostgreSQL takes
    (its max_connections, less the ones it keeps for superusers)."""
    if engine.dialect.name != "postgresql":
        return None
    from sqlalchemy import text

    most = settings.workers * 2 * (settings.db_pool_size + settings.db_max_overflow)
    with engine.connect() as conn:
        allowed = int(conn.execute(text("show max_connections")).scalar_one())
        allowed -= int(conn.execute(text("show superuser_reserved_connections")).scalar_one())
    if most <= allowed:
        return None
    return (
        f"{settings.workers} workers x 2 pools x ({settings.db_pool_size} + {settings.db_max_overflow} overflow) "
        f"may open {most} connections, but this PostgreSQL takes {allowed}; lower ASSETBRIDGE_DB_POOL_SIZE / "
        "ASSETBRIDGE_DB_MAX_OVERFLOW or raise max_connections (under load a worker would wait for a connection "
        "and answer 503)"
    )


@contextmanager
def _shared_metrics(settings: Settings) -> Iterator[None]:
    """With several workers their counters live in files of one folder (prometheus_client's
    multiprocess mode), so that any worker's /metrics sums them all: the folder given, emptied of an
    earlier run's files, or a fresh one removed at exit."""
    if settings.workers == 1:
        yield
        return
    import shutil
    import tempfile

    from .metrics import MULTIPROCESS_VARIABLE

    folder = settings.metrics_dir
    made = folder is None
    if folder is None:
        folder = tempfile.mkdtemp(prefix="assetbridge-metrics-")
    else:
        os.makedirs(folder, exist_ok=True)
        for stale in Path(folder).glob("*.db"):
            stale.unlink()
    os.environ[MULTIPROCESS_VARIABLE] = folder
    try:
        yield
    finally:
        if made:
            shutil.rmtree(folder, ignore_errors=True)


def _db(args: argparse.Namespace) -> int:
    refused = _needs_server()
    if refused is not None:
        return refused
    from .db import open_database
    from .schema_version import SchemaMismatch, current_revision, downgrade, head_revision, migration_settings, upgrade

    settings = migration_settings(_settings(args))
    db = open_database(settings)
    try:
        if args.db_command == "upgrade":
            print(f"schema at revision {upgrade(db.write_engine, settings.database_url)}")
        elif args.db_command == "downgrade":
            print(f"schema at revision {downgrade(db.write_engine, settings.database_url, args.to) or 'base (empty)'}")
        else:
            print(f"database: {current_revision(db.read_engine)}  code: {head_revision()}")
    except SchemaMismatch as exc:
        print(f"assetbridge: {exc}", file=sys.stderr)
        return 2
    finally:
        db.dispose()
    return 0


def _keys_create(args: argparse.Namespace) -> int:
    in_environment = os.environ.get("ASSETBRIDGE_DATABASE_URL") or os.environ.get("ASSETBRIDGE_DATABASE_URL_FILE")
    if args.database_url is None and (args.remote is not None or not in_environment):
        if fleet is None:
            return _needs_cli()
        return fleet.run(args, fleet.keys_create)
    refused = _needs_server()
    if refused is not None:
        return refused
    from .auth import create_key
    from .db import open_database
    from .schema_version import ensure_schema

    url = _database_url(args)
    db = open_database(_settings(args))
    try:
        ensure_schema(db.write_engine, url)
        libraries = [x for x in args.libraries.split(",") if x] if args.libraries else None
        with db.write() as session:
            row, secret = create_key(session, args.role, libraries)
        print(f"id:   {row.id}\nrole: {row.role}\nkey:  {secret}   (shown once; store it now)")
    finally:
        db.dispose()
    return 0


def _run_demo(args: argparse.Namespace) -> int:
    try:
        from assetbridge.digitnav.fleet import main as fleet
    except ImportError as exc:  # pragma: no cover - depends on the install
        print(f"assetbridge demo needs the [demo] extra: pip install 'assetbridge[demo]' ({exc})", file=sys.stderr)
        return 2
    return fleet(args.demo_args)


if __name__ == "__main__":
    sys.exit(main())

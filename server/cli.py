"""The `assetbridge` command: serve, db, keys, snapshots, demo, and the fleet commands over
REST (remote, libraries, library, events: assetbridge.client.cli; docs/cli.md).

Subcommands import what they need lazily, so `assetbridge --help` works with
only the core installed.
"""

from __future__ import annotations

import argparse
import os
import sys
from typing import TYPE_CHECKING, Any

DEFAULT_DATABASE = "sqlite:///./assetbridge.db"

if TYPE_CHECKING:
    from .settings import Settings

try:  # the fleet commands need httpx (the [cli] extra); without it the others still work
    from assetbridge.client import cli as fleet
except ImportError:  # pragma: no cover - depends on the install
    fleet = None  # type: ignore[assignment]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    if argv[:1] == ["demo"]:  # the demo parses its own options
        return _run_demo(argparse.Namespace(demo_args=argv[1:]))
    parser = argparse.ArgumentParser(
        prog="assetbridge", description="Shared test-time-adaptation assets for embodied agents."
    )
    commands = parser.add_subparsers(dest="command", required=True)

    serve = commands.add_parser("serve", help="run the asset-library server")
    serve.add_argument("--host", default="127.0.0.1")
    serve.add_argument("--port", type=int, default=8000)
    serve.add_argument(
        "--database-url", default=None, help=f"SQLAlchemy URL (default $ASSETBRIDGE_DATABASE_URL or {DEFAULT_DATABASE})"
    )
    serve.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    serve.add_argument("--log-level", default="info")
    serve.add_argument(
        "--access-log", action="store_true", help="log every request (method, path, status); off by default for speed"
    )
    serve.add_argument("--ssl-certfile", default=None, help="serve HTTPS with this PEM certificate (chain)")
    serve.add_argument("--ssl-keyfile", default=None, help="the certificate's PEM private key")
    serve.set_defaults(run=_serve)

    db = commands.add_parser("db", help="database schema")
    db_commands = db.add_subparsers(dest="db_command", required=True)
    for name, helptext in (
        ("upgrade", "migrate the database to this version's schema"),
        ("current", "print the schema revision"),
    ):
        sub = db_commands.add_parser(name, help=helptext)
        sub.add_argument("--database-url", default=None)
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
    return int(handler(args) or 0)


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
    return args.database_url or os.environ.get("ASSETBRIDGE_DATABASE_URL") or DEFAULT_DATABASE


def _settings(args: argparse.Namespace) -> Settings:
    from .settings import Settings

    return Settings(database_url=_database_url(args))


def _serve(args: argparse.Namespace) -> int:
    import uvicorn

    from .db import open_database
    from .schema_version import SchemaMismatch, ensure_schema

    if bool(args.ssl_certfile) != bool(args.ssl_keyfile):
        print("assetbridge: --ssl-certfile and --ssl-keyfile go together", file=sys.stderr)
        return 2
    for path in filter(None, (args.ssl_certfile, args.ssl_keyfile)):
        if not os.path.isfile(path):
            print(f"assetbridge: no such file: {path}", file=sys.stderr)
            return 2
    url = _database_url(args)
    os.environ["ASSETBRIDGE_DATABASE_URL"] = url  # workers build their app from the environment
    db = open_database(_settings(args))
    try:
        ensure_schema(db.write_engine, url)
    except SchemaMismatch as exc:
        print(f"assetbridge: {exc}", file=sys.stderr)
        return 2
    finally:
        db.dispose()
    uvicorn.run(
        "assetbridge.server.app:create_app",
        factory=True,
        host=args.host,
        port=args.port,
        workers=args.workers,
        loop="uvloop",
        http="httptools",
        log_level=args.log_level,
        access_log=args.access_log,
        ssl_certfile=args.ssl_certfile,
        ssl_keyfile=args.ssl_keyfile,
    )
    return 0


def _db(args: argparse.Namespace) -> int:
    from .db import open_database
    from .schema_version import current_revision, head_revision, upgrade

    url = _database_url(args)
    db = open_database(_settings(args))
    try:
        if args.db_command == "upgrade":
            print(f"schema at revision {upgrade(db.write_engine, url)}")
        else:
            print(f"database: {current_revision(db.read_engine)}  code: {head_revision()}")
    finally:
        db.dispose()
    return 0


def _keys_create(args: argparse.Namespace) -> int:
    if args.database_url is None and (args.remote is not None or not os.environ.get("ASSETBRIDGE_DATABASE_URL")):
        if fleet is None:
            return _needs_cli()
        return fleet.run(args, fleet.keys_create)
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

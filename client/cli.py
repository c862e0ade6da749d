"""The fleet commands of `assetbridge`: remotes, libraries and their files, events, keys, snapshots.

Everything goes over REST with AssetBridgeClient; nothing here imports torch or the server, so
`pip install assetbridge[cli]` is enough. Each command prints a readable summary, or JSON with
--json. Exit codes name the problem (EXIT below): a script can tell "unreachable" from "401"
from "no such library" without parsing text.

docs/cli.md is the user's account of these commands.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import sys
import time
from collections.abc import Callable, Iterator
from datetime import datetime
from pathlib import Path
from typing import Any, TextIO

from assetbridge.schemas.library import CONTROL

from .errors import APIError, AssetBridgeError, Conflict, NotFound, ServerUnreachable
from .http import AssetBridgeClient
from .remotes import LibraryRef, Remote, RemoteError, Remotes

# Exit codes (also in docs/cli.md).
EXIT = {
    "ok": 0,
    "failed": 1,  # anything not below
    "usage": 2,  # argparse's own
    "unreachable": 3,
    "unauthorized": 4,  # 401: no key, or a wrong one
    "forbidden": 5,  # 403: the key's role or scope does not allow it
    "not_found": 6,  # 404
    "conflict": 7,  # 409
    "invalid": 8,  # 422 (the message names the field), 400, 413
    "busy": 9,  # 429, 503
    "incompatible": 10,  # 426: the server serves only newer clients (docs/compatibility.md)
}
_BY_STATUS = {401: "unauthorized", 403: "forbidden", 404: "not_found", 409: "conflict", 422: "invalid", 400: "invalid"}
_BY_STATUS |= {413: "invalid", 426: "incompatible", 429: "busy", 503: "busy"}
# The server's 409 for a file (or a source version) a library already imported starts so.
ALREADY_IMPORTED = "already imported"
CHUNK = 1 << 16


class CommandError(Exception):
    def __init__(self, message: str, code: str = "failed") -> None:
        super().__init__(message)
        self.code = code


# ---- argument wiring -------------------------------------------------------------------


def add_commands(commands: Any) -> None:
    """Adds remote, libraries, library, events and (REST) keys commands to the `assetbridge` parser."""
    remote = commands.add_parser("remote", help="named servers (URL + the environment variable holding the key)")
    remote_commands = remote.add_subparsers(dest="remote_command", required=True)
    add = remote_commands.add_parser("add", help="remember a server under NAME")
    add.add_argument("name")
    add.add_argument("url")
    add.add_argument(
        "--key-env",
        default=None,
        metavar="VAR",
        help="the environment variable that holds the key (default ASSETBRIDGE_KEY); the key itself is never stored",
    )
    add.add_argument("--replace", action="store_true", help="change an existing remote")
    add.set_defaults(run=_remote_add)
    listing = remote_commands.add_parser("list", help="the remembered servers")
    _json_option(listing)
    listing.set_defaults(run=_remote_list)
    remove = remote_commands.add_parser("remove", help="forget a server")
    remove.add_argument("name")
    remove.set_defaults(run=_remote_remove)

    libraries = commands.add_parser("libraries", help="list a server's libraries")
    libraries_commands = libraries.add_subparsers(dest="libraries_command", required=True)
    listing = libraries_commands.add_parser("list", help="every library the key can see")
    listing.add_argument("-r", "--remote", default=None, help="a remote's name (default: $ASSETBRIDGE_URL)")
    listing.add_argument("--search", default=None, help="only names containing this text")
    _json_option(listing)
    listing.set_defaults(run=_libraries_list)

    export_all = libraries_commands.add_parser(
        "export", help="download every library the key can see into DIR, with a manifest of their settings"
    )
    export_all.add_argument("--all", action="store_true", required=True, help="every library (required)")
    export_all.add_argument("directory", type=Path, metavar="DIR")
    remote_option(export_all)
    _json_option(export_all)
    export_all.set_defaults(run=_libraries_export)
    import_all = libraries_commands.add_parser(
        "import", help="restore the libraries `libraries export --all` wrote in DIR (created where missing)"
    )
    import_all.add_argument("directory", type=Path, metavar="DIR")
    import_all.add_argument("--force", action="store_true", help="import files the libraries already imported")
    remote_option(import_all)
    _json_option(import_all)
    import_all.set_defaults(run=_libraries_import)

    library = commands.add_parser(
        "library", help="one library: create, show, settings, delete, export, import, copy, merge"
    )
    library_commands = library.add_subparsers(dest="library_command", required=True)
    create = library_commands.add_parser("create", help="make a library (admin key)")
    create.add_argument("ref", metavar="REMOTE:NAME")
    create.add_argument("--feature-space", required=True, help="the policy's name + checkpoint hash, e.g. duet@1a2b3c")
    create.add_argument("--dim", type=int, required=True, help="feature width C")
    create.add_argument("--prompt-len", type=int, required=True, help="prompt length L")
    _setting_options(create)
    create.add_argument(
        "--source-stats",
        type=Path,
        default=None,
        metavar="FILE",
        help='the policy\'s source statistics: a .safetensors file of (M, 2C) rows [mean; std], or JSON {"layers": [...]}',
    )
    _json_option(create)
    create.set_defaults(run=_library_create)
    settings = library_commands.add_parser(
        "settings", help="change k_max, lambda, tau, the merge rule or the admission checks (admin key)"
    )
    settings.add_argument("ref", metavar="REMOTE:NAME")
    _setting_options(settings, defaults=False)
    _json_option(settings)
    settings.set_defaults(run=_library_settings)
    delete = library_commands.add_parser("delete", help="delete a library and everything in it (admin key)")
    delete.add_argument("ref", metavar="REMOTE:NAME")
    delete.add_argument("--yes", action="store_true", help="do not ask (scripts); without it, type the name to confirm")
    _json_option(delete)
    delete.set_defaults(run=_library_delete)
    show = library_commands.add_parser("show", help="settings, size, version and recent activity")
    show.add_argument("ref", metavar="REMOTE:NAME")
    _json_option(show)
    show.set_defaults(run=_library_show)
    export = library_commands.add_parser("export", help="download the library file (prints its sha256 and version)")
    export.add_argument("ref", metavar="REMOTE:NAME")
    export.add_argument("-o", "--output", required=True, type=Path, help="where to write the .safetensors file")
    _json_option(export)
    export.set_defaults(run=_library_export)
    imports = library_commands.add_parser("import", help="absorb a library file under the library's budget")
    imports.add_argument("ref", metavar="REMOTE:NAME")
    imports.add_argument("file", type=Path)
    imports.add_argument("--create", action="store_true", help="create the library from the file's settings if missing")
    imports.add_argument("--force", action="store_true", help="import a file this library already imported")
    _json_option(imports)
    imports.set_defaults(run=_library_import)
    copy = library_commands.add_parser("copy", help="copy SRC's assets into DST (another server or the same)")
    copy.add_argument("source", metavar="SRC:NAME")
    copy.add_argument("target", metavar="DST:NAME")
    copy.add_argument("--create", action="store_true", help="create DST with SRC's settings if missing")
    copy.add_argument("--dry-run", action="store_true", help="say what would be added and merged; change nothing")
    _json_option(copy)
    copy.set_defaults(run=_library_copy)
    merge = library_commands.add_parser("merge", help="merge libraries of the same server into REMOTE:NAME")
    merge.add_argument("ref", metavar="REMOTE:NAME")
    merge.add_argument("--from", dest="sources", nargs="+", required=True, metavar="NAME", help="source libraries")
    _json_option(merge)
    merge.set_defaults(run=_library_merge)

    events = commands.add_parser("events", help="a library's audit trail")
    events.add_argument("ref", metavar="REMOTE:NAME")
    events.add_argument("--kind", action="append", default=None, help="only this kind (repeat for several)")
    events.add_argument("--actor", default=None, help="only this key id")
    events.add_argument("--since", default=None, type=_timestamp, help="only from this ISO time on")
    events.add_argument("--follow", action="store_true", help="keep printing new events (Ctrl-C stops)")
    events.add_argument("--interval", type=float, default=2.0, help="seconds between polls with --follow")
    _json_option(events)
    events.set_defaults(run=_events)


def add_key_commands(key_commands: Any) -> None:
    """`keys list` and `keys revoke` over REST (`keys create` is wired by the server CLI: it also
    makes the first key straight in the database)."""
    listing = key_commands.add_parser("list", help="the server's keys (admin key)")
    remote_option(listing)
    _json_option(listing)
    listing.set_defaults(run=_keys_list)
    revoke = key_commands.add_parser("revoke", help="revoke a key by id (admin key)")
    revoke.add_argument("key_id")
    remote_option(revoke)
    _json_option(revoke)
    revoke.set_defaults(run=_keys_revoke)


ADMISSION_CHECKS = ("submit_rate_per_minute", "max_prompt_norm", "max_source_w2", "min_uncertainty", "max_uncertainty")


def _off_or_number(text: str) -> float | None:
    if text.lower() in {"off", "none", "null"}:
        return None
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is neither a number nor 'off'") from None


def _setting_options(parser: argparse.ArgumentParser, defaults: bool = True) -> None:
    """The mutable settings; library create shows the server's defaults, library settings changes only what is given."""

    def say(default: object) -> str:
        return f" (default {default})" if defaults else ""

    parser.add_argument("--k-max", type=int, default=None, help="capacity budget K_max" + say(32))
    parser.add_argument("--lam", type=float, default=None, help="uncertainty regulariser lambda" + say(0.4))
    parser.add_argument("--tau", type=float, default=None, help="coverage ratio tau" + say(0.7))
    parser.add_argument(
        "--merge-rule", choices=["paper", "count_weighted"], default=None, help="how two assets merge" + say("paper")
    )
    for check in ADMISSION_CHECKS:
        parser.add_argument(
            "--" + check.replace("_", "-"),
            type=_off_or_number,
            default=argparse.SUPPRESS,
            metavar="N|off",
            help="admission check (docs/cli.md); off: no check",
        )


def _settings_given(args: argparse.Namespace) -> tuple[dict[str, Any], dict[str, Any]]:
    """(the settings given, the admission checks given) from the options."""
    given = {
        name: getattr(args, name) for name in ("k_max", "lam", "tau", "merge_rule") if getattr(args, name) is not None
    }
    checks = {name: getattr(args, name) for name in ADMISSION_CHECKS if hasattr(args, name)}
    if checks.get("submit_rate_per_minute") is not None:
        rate = checks["submit_rate_per_minute"]
        if rate != int(rate):
            raise CommandError("--submit-rate-per-minute takes a whole number", "invalid")
        checks["submit_rate_per_minute"] = int(rate)
    return given, checks


def remote_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("-r", "--remote", default=None, help="a remote's name (default: $ASSETBRIDGE_URL)")


def _json_option(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--json", action="store_true", help="print JSON for scripts")


def _timestamp(text: str) -> datetime:
    try:
        return datetime.fromisoformat(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an ISO time (e.g. 2026-12-16T09:00)") from None


def run(args: argparse.Namespace, command: Callable[[argparse.Namespace], Any]) -> int:
    """Runs a fleet command; prints its result (or the error) and returns the exit code."""
    out: TextIO = sys.stdout
    try:
        result = command(args)
    except RemoteError as exc:
        _say(f"assetbridge: {exc}", sys.stderr)
        return EXIT["usage"]
    except CommandError as exc:
        _say(f"assetbridge: {exc}", sys.stderr)
        return EXIT[exc.code]
    except ServerUnreachable as exc:
        _say(f"assetbridge: cannot reach the server: {exc}", sys.stderr)
        return EXIT["unreachable"]
    except APIError as exc:
        _say(f"assetbridge: {exc.status} {_reason(exc.status)}: {exc.message}", sys.stderr)
        return EXIT[_BY_STATUS.get(exc.status, "failed")]
    except AssetBridgeError as exc:
        _say(f"assetbridge: {exc}", sys.stderr)
        return EXIT["failed"]
    except KeyboardInterrupt:
        _say("assetbridge: interrupted", sys.stderr)
        return 130
    if result is not None:
        human, data = result
        if getattr(args, "json", False):
            print(json.dumps(data, indent=2, default=str), file=out)
        elif human:
            _say(human, out)
    return EXIT["ok"]


def shown(value: Any, lines: bool = False) -> str:
    """value as text for the operator's terminal, control characters written as escapes (an escape
    character as \\x1b): names and messages come from the server, and one holding an escape sequence
    could recolour, clear or rewrite the operator's screen; so are the bidirectional formatting ones
    (\\u202e), which would reorder a name as it is shown. The server refuses both in new names, but
    older data and other servers may hold them. lines: keep line feeds (the command's
    own layout); a table cell or a name keeps none."""

    def escaped(found: re.Match[str]) -> str:
        ch = found.group()
        return ch if lines and ch == "\n" else ch.encode("unicode_escape").decode("ascii")

    return CONTROL.sub(escaped, str(value))


def _say(text: str, file: TextIO) -> None:
    print(shown(text, lines=True), file=file, flush=True)


def _reason(status: int) -> str:
    reasons = {401: "unauthorized", 403: "forbidden", 404: "not found", 409: "conflict", 422: "invalid"}
    return reasons.get(
        status,
        {400: "bad request", 413: "too large", 426: "upgrade the client", 429: "slow down", 503: "unavailable"}.get(
            status, "error"
        ),
    )


def client_for(remote: Remote, key: str | None = None) -> AssetBridgeClient:
    """A client for the remote (key: instead of the remote's own). Library files can be large:
    a generous read timeout, a short connect timeout."""
    import httpx

    return AssetBridgeClient(remote.url, key or remote.key(), retries=2, timeout=httpx.Timeout(120.0, connect=3.0))


def plain(value: Any) -> Any:
    """A response model (or a list of them) as JSON-ready data."""
    if isinstance(value, list):
        return [plain(v) for v in value]
    return value.model_dump(mode="json") if hasattr(value, "model_dump") else value


def _table(rows: list[list[Any]], header: list[str]) -> str:
    cells = [header, *[[shown(c) for c in row] for row in rows]]
    widths = [max(len(row[i]) for row in cells) for i in range(len(header))]
    # one width per column; no zip(strict=...): the client runs on Python 3.9
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in cells)  # noqa: B905


def _when(value: datetime) -> str:
    return value.strftime("%Y-%m-%d %H:%M:%S")


# ---- progress -------------------------------------------------------------------------


class Progress:
    """A byte counter on stderr (tqdm) for transfers; silent when stderr is not a terminal."""

    def __init__(self, description: str) -> None:
        try:
            from tqdm import tqdm
        except ImportError:  # the [cli] extra brings tqdm; without it transfers are quiet
            self._bar = None
            return
        self._bar = tqdm(desc=description, unit="B", unit_scale=True, unit_divisor=1024, disable=None, leave=False)

    def __call__(self, done: int, total: int | None) -> None:
        if self._bar is None:
            return
        if total is not None and self._bar.total != total:
            self._bar.total = total
        self._bar.update(done - self._bar.n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


def download(client: AssetBridgeClient, name: str, what: str) -> bytes:
    bar = Progress(f"export {what}")
    try:
        return client.export_library(name, progress=bar)
    finally:
        bar.close()


def upload(client: AssetBridgeClient, name: str, data: bytes, what: str, **options: Any) -> Any:
    bar = Progress(f"import {what}")
    try:
        return client.import_library(name, data, progress=bar, **options)
    finally:
        bar.close()


# ---- remotes -----------------------------------------------------------------------


def _remote_add(args: argparse.Namespace) -> tuple[str, Any]:
    remotes = Remotes()
    remote = remotes.add(args.name, args.url, args.key_env, replace=args.replace)
    where = f"${remote.key_env}" if remote.key_env else "$ASSETBRIDGE_KEY"
    return f"remote {remote.name} -> {remote.url} (key from {where}); saved in {remotes.path}", {
        "name": remote.name,
        "url": remote.url,
        "key_env": remote.key_env,
    }


def _remote_list(args: argparse.Namespace) -> tuple[str, Any]:
    remotes = Remotes()
    rows = [[r.name, r.url, r.key_env or "ASSETBRIDGE_KEY"] for r in remotes.remotes.values()]
    data = [{"name": r.name, "url": r.url, "key_env": r.key_env} for r in remotes.remotes.values()]
    human = (
        _table(rows, ["NAME", "URL", "KEY FROM"]) if rows else "no remotes (add one: assetbridge remote add NAME URL)"
    )
    return human, data


def _remote_remove(args: argparse.Namespace) -> tuple[str, Any]:
    removed = Remotes().remove(args.name)
    return f"removed remote {removed.name} ({removed.url})", {"removed": removed.name}


# ---- libraries -------------------------------------------------------------------------


def all_libraries(client: AssetBridgeClient) -> Iterator[Any]:
    cursor = None
    while True:
        page = client.list_libraries(cursor=cursor, limit=500)
        yield from page.items
        if page.next_cursor is None:
            return
        cursor = page.next_cursor


def _libraries_list(args: argparse.Namespace) -> tuple[str, Any]:
    remote = Remotes().get(args.remote)
    with client_for(remote) as client:
        items = [lib for lib in all_libraries(client) if not args.search or args.search in lib.name]
    rows = [[i.name, i.size, i.k_max, i.version, i.submissions, _when(i.updated_at)] for i in items]
    human = _table(rows, ["NAME", "SIZE", "K_MAX", "VERSION", "SUBMISSIONS", "UPDATED"]) if rows else "no libraries"
    return human, plain(items)


def _libraries_export(args: argparse.Namespace) -> tuple[str, Any]:
    """Every library into DIR/NAME.safetensors, and DIR/manifest.json with each one's settings (the
    admission checks are not in a library file) and its file's sha256."""
    remote = Remotes().get(args.remote)
    args.directory.mkdir(parents=True, exist_ok=True)
    entries = []
    with client_for(remote) as client:
        for library in list(all_libraries(client)):
            data = download(client, library.name, library.name)
            path = args.directory / f"{library.name}.safetensors"
            path.write_bytes(data)
            entries.append({"file": path.name, "sha256": hashlib.sha256(data).hexdigest(), "library": plain(library)})
    manifest: dict[str, Any] = {"format": "assetbridge-libraries/1", "server": remote.url}
    manifest |= {"exported_at": datetime.now().isoformat(), "libraries": entries}
    (args.directory / MANIFEST).write_text(json.dumps(manifest, indent=2, default=str))
    assets = sum(e["library"]["size"] for e in entries)
    return f"wrote {len(entries)} libraries ({assets} assets) and {MANIFEST} into {args.directory}", manifest


MANIFEST = "manifest.json"


def _libraries_import(args: argparse.Namespace) -> tuple[str, Any]:
    """The libraries of a `libraries export --all` folder, each created with its settings where
    missing, then its file imported. Every file is checked against the manifest before anything is sent."""
    try:
        manifest = json.loads((args.directory / MANIFEST).read_text())
        entries = manifest["libraries"]
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise CommandError(f"{args.directory / MANIFEST} is not a libraries manifest: {exc}", "invalid") from None
    files = []
    for entry in entries:
        data = _read_file(args.directory / entry["file"])
        if hashlib.sha256(data).hexdigest() != entry["sha256"]:
            raise CommandError(f"{entry['file']} does not match its sha256 in {MANIFEST}", "invalid")
        file_summary(data, check=True)
        files.append((entry["library"], data))
    results = []
    with client_for(Remotes().get(args.remote)) as client:
        for settings, data in files:
            name = settings["name"]
            try:
                client.get_library(name)
                created = False
            except NotFound:
                keep = ("feature_space", "dim", "prompt_len", "k_max", "lam", "tau", "merge_rule", "admission")
                client.create_library(name, **{k: settings[k] for k in keep})
                created = True
            try:
                result = upload(client, name, data, name, force=args.force)
                outcome = {"name": name, "created": created, **plain(result)}
            except Conflict as exc:
                if ALREADY_IMPORTED not in exc.message:
                    raise
                outcome = {"name": name, "created": created, "already_imported": True, "added": 0, "merged": 0}
            results.append(outcome)
    lines = [
        f"{r['name']}{' (created)' if r['created'] else ''}: "
        + (
            "already imported, nothing added"
            if r.get("already_imported")
            else f"{r['added']} added, {r['merged']} merged"
        )
        for r in results
    ]
    return "\n".join(lines) or "the manifest lists no libraries", results


def _library_create(args: argparse.Namespace) -> tuple[str, Any]:
    ref = Remotes().library(args.ref)
    given, checks = _settings_given(args)
    layers, actions = _source_stats(args.source_stats, args.dim) if args.source_stats else (None, None)
    with client_for(ref.remote) as client:
        library = client.create_library(
            ref.library, args.feature_space, args.dim, args.prompt_len, admission=checks, **given
        )
        if layers is not None:
            try:
                client.put_source_stats(ref.library, layers, actions)
            except APIError:
                client.delete_library(ref.library)  # all or nothing: no library without the statistics asked for
                raise
            library = client.get_library(ref.library)
    prior = f" and an action prior over {len(actions)} actions" if actions is not None else ""
    stats = (
        f", source statistics from {args.source_stats} ({layers.shape[0]} layers{prior})" if layers is not None else ""
    )
    human = (
        f"created {ref}: feature space {shown(library.feature_space)}, C = {library.dim}, L = {library.prompt_len}, "
        f"k_max {library.k_max}{stats}"
    )
    return human, plain(library)


def _source_stats(path: Path, dim: int) -> tuple[Any, Any]:
    """(M, 2C) float32 rows [mean; std] from a safetensors file (its one tensor, or the one named
    "source_stats") or JSON ({"layers": [{"mean", "std"}, ...]} or a list of rows), and the source's
    action prior (A,) where the file holds one (a tensor "source_actions", or "actions" beside "layers"),
    else None; checked here so a bad file creates nothing. No .npy: nothing in the product calls numpy's
    loader (it can unpickle)."""
    import numpy as np

    from assetbridge.core import check_action_prior

    actions: Any = None
    try:
        if path.suffix == ".safetensors":
            from safetensors.numpy import load as load_tensors

            tensors = load_tensors(path.read_bytes())
            actions = tensors.pop("source_actions", None)
            if "source_stats" not in tensors and len(tensors) != 1:
                raise ValueError(f"holds {sorted(tensors)}: name the tensor source_stats")
            matrix = tensors["source_stats"] if "source_stats" in tensors else next(iter(tensors.values()))
        else:
            data = json.loads(path.read_text())
            layers = data["layers"] if isinstance(data, dict) else data
            actions = data.get("actions") if isinstance(data, dict) else None
            rows = [list(x["mean"]) + list(x["std"]) if isinstance(x, dict) else x for x in layers]
            matrix = np.asarray(rows, dtype=np.float64)
    except Exception as exc:  # noqa: BLE001 - any unreadable file: say so, create nothing
        raise CommandError(f"cannot read source statistics from {path}: {exc}", "invalid") from None
    if actions is not None:
        try:
            actions = check_action_prior(np.asarray(actions, dtype=np.float64).reshape(-1))
        except ValueError as exc:
            raise CommandError(f"{path}: the source action prior: {exc}", "invalid") from None
    if matrix.ndim != 2 or matrix.shape[1] != 2 * dim or matrix.shape[0] < 1:
        raise CommandError(
            f"{path}: source statistics have shape {list(matrix.shape)}, expected [M, {2 * dim}] (rows [mean; std])",
            "invalid",
        )
    if not np.all(np.isfinite(matrix)) or np.any(matrix[:, dim:] < 0):
        raise CommandError(f"{path}: source statistics must be finite, with std >= 0", "invalid")
    return matrix.astype(np.float32), actions


def _library_settings(args: argparse.Namespace) -> tuple[str, Any]:
    ref = Remotes().library(args.ref)
    given, checks = _settings_given(args)
    if not given and not checks:
        raise CommandError(
            "give at least one setting to change: --k-max, --lam, --tau, --merge-rule or an admission check", "usage"
        )
    with client_for(ref.remote) as client:
        before = client.get_library(ref.library)
        if checks:  # the server replaces the whole set: keep the checks not given
            given["admission"] = {**before.admission.model_dump(), **checks}
        after = client.update_library(ref.library, **given)
    changed = [
        f"{name} {getattr(before, name)} -> {getattr(after, name)}"
        for name in ("k_max", "lam", "tau", "merge_rule")
        if getattr(before, name) != getattr(after, name)
    ]
    changed += [
        f"{name} {getattr(before.admission, name)} -> {getattr(after.admission, name)}"
        for name in ADMISSION_CHECKS
        if getattr(before.admission, name) != getattr(after.admission, name)
    ]
    merged = before.size - after.size
    note = f"; {merged} assets merged to fit" if merged > 0 else ""
    human = f"{ref}: " + (", ".join(changed) if changed else "nothing changed") + note
    return human, plain(after)


def _library_delete(args: argparse.Namespace) -> tuple[str, Any]:
    ref = Remotes().library(args.ref)
    if not args.yes:
        if not sys.stdin.isatty():
            raise CommandError("deleting a library cannot be undone: pass --yes to delete without asking", "usage")
        with client_for(ref.remote) as client:
            library = client.get_library(ref.library)
        print(
            f"{ref} holds {library.size} assets and {library.submissions} submissions; deleting cannot be undone "
            "(snapshots go with it). Type the library's name to delete it: ",
            end="",
            file=sys.stderr,
            flush=True,
        )
        if sys.stdin.readline().strip() != ref.library:
            raise CommandError("not deleted: the name did not match", "failed")
    with client_for(ref.remote) as client:
        client.delete_library(ref.library)
    return f"deleted {ref}", {"deleted": ref.library}


def _library_show(args: argparse.Namespace) -> tuple[str, Any]:
    ref = Remotes().library(args.ref)
    with client_for(ref.remote) as client:
        library = client.get_library(ref.library)
        events = client.events(ref.library, limit=500)
        while events.next_cursor is not None:  # the newest page: the trail is in id order
            later = client.events(ref.library, cursor=events.next_cursor, limit=500)
            if not later.items:
                break
            events = later
    recent = events.items[-5:]
    lines = [
        f"{ref}  ({ref.remote.url})",
        f"  size {library.size} / k_max {library.k_max}   version {library.version}   submissions {library.submissions}",
        f"  feature space {shown(library.feature_space)}   C = {library.dim}   L = {library.prompt_len}",
        f"  lambda {library.lam:g}   tau {library.tau:g}   merge rule {library.merge_rule}",
        f"  created {_when(library.created_at)}   updated {_when(library.updated_at)}",
        "  recent events:" if recent else "  no events",
        *[f"    {_when(e.created_at)}  {e.kind:<16} {shown(e.actor)}" for e in recent],
    ]
    return "\n".join(lines), {"library": plain(library), "recent_events": plain(recent)}


def _library_export(args: argparse.Namespace) -> tuple[str, Any]:
    ref = Remotes().library(args.ref)
    with client_for(ref.remote) as client:
        data = download(client, ref.library, str(ref))
    args.output.write_bytes(data)
    info = file_summary(data)
    info["path"] = str(args.output)
    human = f"wrote {args.output} ({len(data)} bytes, {info['size']} assets, version {info['version']}) sha256 {info['sha256']}"
    return human, info


def file_summary(data: bytes, check: bool = False) -> dict[str, Any]:
    """What a library file holds, from its header (check: decode and validate it all first)."""
    from assetbridge.schemas.library_file import LibraryFile, LibraryFileError

    try:
        if check:
            LibraryFile.decode(data)
        spec, size, provenance = LibraryFile.peek(data)
    except LibraryFileError as exc:
        raise CommandError(f"not a library file: {exc}", "invalid") from None
    return {
        "sha256": hashlib.sha256(data).hexdigest(),
        "bytes": len(data),
        "size": size,
        "version": provenance.get("version"),
        "library": provenance.get("library"),
        "deployment": provenance.get("deployment"),
        "spec": spec.as_dict(),
    }


def _read_file(path: Path) -> bytes:
    try:
        return path.read_bytes()
    except OSError as exc:
        raise CommandError(f"cannot read {path}: {exc.strerror}") from None


def _ensure_library(client: AssetBridgeClient, ref: LibraryRef, spec: dict[str, Any], create: bool) -> tuple[Any, bool]:
    """The library (made from spec with --create if missing) and whether it had to be made."""
    try:
        return client.get_library(ref.library), False
    except NotFound:
        if not create:
            raise CommandError(
                f"{ref} does not exist; pass --create to make it with the file's settings", "not_found"
            ) from None
    return client.create_library(ref.library, **spec), True


def _library_import(args: argparse.Namespace) -> tuple[str, Any]:
    ref = Remotes().library(args.ref)
    data = _read_file(args.file)
    info = file_summary(data, check=True)  # a local file: say what is wrong with it before sending it
    with client_for(ref.remote) as client:
        _, created = _ensure_library(client, ref, info["spec"], args.create)
        result = upload(client, ref.library, data, str(ref), force=args.force)
    made = " (created)" if created else ""
    human = f"{ref}{made}: {result.added} added, {result.merged} merged; now version {result.library_version}"
    return human, {"created": created, **plain(result), "sha256": info["sha256"]}


def copy_key(info: dict[str, Any], target: LibraryRef) -> str:
    """One Idempotency-Key per (source deployment, library, version) and target, so a re-run of
    an interrupted copy replays its first answer instead of importing again."""
    identity = f"copy:{info['deployment']}:{info['library']}:{info['version']}:{target.library}"
    return hashlib.sha256(identity.encode()).hexdigest()[:48]


def plan_copy(source: bytes, target: bytes | None) -> dict[str, Any]:
    """What importing source into target would do, computed locally (core.merge_libraries over the
    two files, the rule the server applies): {"added", "merged", "size_after"}."""
    from assetbridge.core import Library, merge_libraries
    from assetbridge.schemas.library_file import LibraryFile

    incoming = LibraryFile.decode(source)
    into = LibraryFile.decode(target).to_library() if target is not None else Library(spec=incoming.spec)
    problem = into.spec.mismatch(incoming.spec)
    if problem is not None:
        raise CommandError(f"the source does not fit the target: {problem}", "invalid")
    tally = merge_libraries(into, [incoming.to_library()])
    return {**tally, "size_after": into.size}


def _library_copy(args: argparse.Namespace) -> tuple[str, Any]:
    remotes = Remotes()
    source, target = remotes.library(args.source), remotes.library(args.target)
    with client_for(source.remote) as src:
        data = download(src, source.library, str(source))
    info = file_summary(data)
    with client_for(target.remote) as dst:
        if args.dry_run:
            try:
                existing: bytes | None = download(dst, target.library, str(target))
            except NotFound:
                if not args.create:
                    raise CommandError(f"{target} does not exist; pass --create to make it", "not_found") from None
                existing = None
            plan = plan_copy(data, existing)
            human = (
                f"dry run: copying {source} (version {info['version']}, {info['size']} assets) into {target} would add "
                f"{plan['added']} and merge {plan['merged']}, leaving {plan['size_after']} assets"
                + (" (the library would be created)" if existing is None else "")
            )
            return human, {"dry_run": True, "create": existing is None, **plan, "source": info}
        before, created = _ensure_library(dst, target, info["spec"], args.create)
        try:
            result = upload(dst, target.library, data, str(target), idempotency_key=copy_key(info, target))
        except Conflict as exc:
            if ALREADY_IMPORTED not in exc.message:
                raise
            human = f"{target} already holds {source} at version {info['version']}: nothing copied ({exc.message})"
            return human, {"already_copied": True, "added": 0, "merged": 0, "source": info}
    if result.library_version <= before.version and result.added + result.merged > 0:
        # the server replayed the answer of an earlier run of this copy, which had landed
        human = (
            f"{target} already holds {source} at version {info['version']} (an earlier run copied it): nothing copied"
        )
        return human, {"already_copied": True, "added": 0, "merged": 0, "source": info}
    human = (
        f"copied {source} (version {info['version']}) into {target}{' (created)' if created else ''}: "
        f"{result.added} added, {result.merged} merged; now version {result.library_version}"
    )
    return human, {"already_copied": False, "created": created, **plain(result), "source": info}


def _library_merge(args: argparse.Namespace) -> tuple[str, Any]:
    ref = Remotes().library(args.ref)
    with client_for(ref.remote) as client:
        result = client.merge_libraries(ref.library, args.sources)
    human = f"{ref}: {result.added} added, {result.merged} merged from {', '.join(args.sources)}; now version {result.library_version}"
    return human, plain(result)


# ---- events ------------------------------------------------------------------------


def _events(args: argparse.Namespace) -> tuple[str, Any] | None:
    ref = Remotes().library(args.ref)
    filters: dict[str, Any] = {"kinds": args.kind, "actor": args.actor, "since": args.since}
    seen: list[Any] = []
    cursor: str | None = None
    after: int | None = None
    with client_for(ref.remote) as client:
        while True:
            page = client.events(ref.library, cursor=cursor, limit=500, after=after, **filters)
            for event in page.items:
                if args.follow:
                    _print_event(event, args.json)
                else:
                    seen.append(event)
            if page.next_cursor is not None:
                cursor = page.next_cursor
                continue
            if not args.follow:
                break
            if page.items:  # from now on, only what comes after the last one printed
                cursor, after = None, page.items[-1].id
            time.sleep(args.interval)
    rows = [[e.id, _when(e.created_at), e.kind, e.actor, _detail(e.detail)] for e in seen]
    human = _table(rows, ["ID", "TIME", "KIND", "ACTOR", "DETAIL"]) if rows else "no events"
    return human, plain(seen)


def _detail(detail: dict[str, Any]) -> str:
    text = ", ".join(f"{k}={v}" for k, v in detail.items() if not isinstance(v, (dict, list)))
    return shown(text[:80])


def _print_event(event: Any, as_json: bool) -> None:
    if as_json:
        print(json.dumps(plain(event), default=str), flush=True)
    else:
        _say(
            f"{event.id}  {_when(event.created_at)}  {event.kind:<16} {shown(event.actor)}  {_detail(event.detail)}",
            sys.stdout,
        )


# ---- keys ------------------------------------------------------------------------


def keys_create(args: argparse.Namespace) -> tuple[str, Any]:
    with client_for(Remotes().get(args.remote)) as client:
        created = client.create_key(args.role, args.libraries.split(",") if args.libraries else None)
    scope = ",".join(created.libraries) if created.libraries else "all libraries"
    return f"{created.key}\n(key {created.id}, role {created.role}, {scope}; the secret is shown only now)", plain(
        created
    )


def _keys_list(args: argparse.Namespace) -> tuple[str, Any]:
    with client_for(Remotes().get(args.remote)) as client:
        keys = client.list_keys()
    rows = [[k.id, k.role, ",".join(k.libraries) if k.libraries else "*", _when(k.created_at)] for k in keys]
    return _table(rows, ["ID", "ROLE", "LIBRARIES", "CREATED"]) if rows else "no keys", plain(keys)


def _keys_revoke(args: argparse.Namespace) -> tuple[str, Any]:
    with client_for(Remotes().get(args.remote)) as client:
        client.delete_key(args.key_id)
    return f"revoked {args.key_id}", {"revoked": args.key_id}

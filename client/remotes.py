"""Named deployments for the fleet CLI: `assetbridge remote add NAME URL --key-env VAR`.

A remote is a server's URL and the name of the environment variable that holds its key: the
key itself is never written to the file nor passed in argv (where `ps` and shell history would
show it). The file is JSON in the user's config dir (platformdirs; $ASSETBRIDGE_CONFIG names
another), written with mode 0600. Without a remote, ASSETBRIDGE_URL and ASSETBRIDGE_KEY (or the
older ASSETBRIDGE_API_KEY) are the defaults.

A library on a remote is written REMOTE:NAME; a bare NAME is on the default server.
"""

from __future__ import annotations

import json
import os
import re
import tempfile
from dataclasses import asdict, dataclass
from pathlib import Path

from assetbridge.schemas import LIBRARY_NAME_PATTERN

DEFAULT_URL = "http://127.0.0.1:8000"
DEFAULT_REMOTE = "default"  # the server ASSETBRIDGE_URL names
REMOTE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9_-]{0,63}$")
ENV_VAR = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
_LIBRARY_NAME = re.compile(LIBRARY_NAME_PATTERN)


class RemoteError(ValueError):
    """A remote or a REMOTE:NAME reference that cannot be used; the message says why."""


@dataclass(frozen=True)
class Remote:
    name: str
    url: str
    key_env: str | None = None  # None: ASSETBRIDGE_KEY

    def key(self) -> str | None:
        """The key, read from the environment at the moment of use."""
        if self.key_env is not None:
            value = os.environ.get(self.key_env)
            if not value:
                raise RemoteError(f"remote {self.name!r} takes its key from ${self.key_env}, which is not set")
            return value
        return os.environ.get("ASSETBRIDGE_KEY") or os.environ.get("ASSETBRIDGE_API_KEY") or None


@dataclass(frozen=True)
class LibraryRef:
    remote: Remote
    library: str

    def __str__(self) -> str:
        return f"{self.remote.name}:{self.library}"


def config_path() -> Path:
    explicit = os.environ.get("ASSETBRIDGE_CONFIG")
    if explicit:
        return Path(explicit)
    from platformdirs import user_config_path

    return user_config_path("assetbridge") / "remotes.json"


def default_remote() -> Remote:
    return Remote(DEFAULT_REMOTE, os.environ.get("ASSETBRIDGE_URL") or DEFAULT_URL)


class Remotes:
    """The remotes file: load, change, save (atomically, mode 0600)."""

    def __init__(self, path: Path | None = None) -> None:
        self.path = path or config_path()
        self.remotes: dict[str, Remote] = {}
        if self.path.exists():
            try:
                raw = json.loads(self.path.read_text())
                self.remotes = {name: Remote(name, **fields) for name, fields in raw.get("remotes", {}).items()}
            except (ValueError, TypeError, AttributeError) as exc:
                raise RemoteError(f"{self.path} is not a remotes file ({exc}); fix or delete it") from None

    def add(self, name: str, url: str, key_env: str | None, replace: bool = False) -> Remote:
        if not REMOTE_NAME.match(name) or name == DEFAULT_REMOTE:
            raise RemoteError(f"remote name {name!r}: letters, digits, '-' and '_' (up to 64), not {DEFAULT_REMOTE!r}")
        if not re.match(r"^https?://[^\s/]+", url):
            raise RemoteError(f"URL {url!r}: expected http://HOST[:PORT] or https://...")
        if key_env is not None and not ENV_VAR.match(key_env):
            raise RemoteError(
                f"--key-env {key_env!r} is not an environment variable name (the key goes in that variable)"
            )
        if name in self.remotes and not replace:
            raise RemoteError(f"remote {name!r} exists ({self.remotes[name].url}); pass --replace to change it")
        self.remotes[name] = Remote(name, url.rstrip("/"), key_env)
        self.save()
        return self.remotes[name]

    def remove(self, name: str) -> Remote:
        if name not in self.remotes:
            raise RemoteError(f"no remote named {name!r} (see `assetbridge remote list`)")
        removed = self.remotes.pop(name)
        self.save()
        return removed

    def get(self, name: str | None) -> Remote:
        if name is None or name == DEFAULT_REMOTE:
            return default_remote()
        if name not in self.remotes:
            known = ", ".join(sorted(self.remotes)) or "none yet; add one with `assetbridge remote add`"
            raise RemoteError(f"no remote named {name!r} (known: {known})")
        return self.remotes[name]

    def library(self, reference: str) -> LibraryRef:
        """REMOTE:NAME (or NAME, on the default server) as a LibraryRef."""
        remote_name, sep, library = reference.rpartition(":")
        if not sep:
            remote_name, library = DEFAULT_REMOTE, reference
        if not _LIBRARY_NAME.match(library):
            raise RemoteError(
                f"{reference!r}: expected REMOTE:LIBRARY with a library name matching {LIBRARY_NAME_PATTERN}"
            )
        return LibraryRef(self.get(remote_name), library)

    def save(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        body = {
            "remotes": {name: {k: v for k, v in asdict(r).items() if k != "name"} for name, r in self.remotes.items()}
        }
        fd, tmp = tempfile.mkstemp(dir=self.path.parent, prefix=".remotes-")
        try:
            os.fchmod(fd, 0o600)
            with os.fdopen(fd, "w") as f:
                json.dump(body, f, indent=2, sort_keys=True)
            os.replace(tmp, self.path)
        except BaseException:
            Path(tmp).unlink(missing_ok=True)
            raise

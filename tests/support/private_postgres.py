"""A PostgreSQL server of the test's own, which the test may stop and start.

The machine's shared PostgreSQL must keep running for every other test, so the
outage and statement-log tests initialise a throwaway cluster in a temporary
directory, on a free port, with PostgreSQL's own binaries (`pg_config
--bindir`, else the Debian location). PostgreSQL refuses to run as root, so
when the tests run as root the cluster belongs to the `postgres` user and its
commands run through `runuser`. No binaries: skipped on a laptop, failed in CI.
"""

from __future__ import annotations

import os
import pwd
import shutil
import subprocess
import tempfile
from pathlib import Path

import pytest

from assetbridge.server.embedded import free_port
from tests.support.stores import IN_CI

_DEBIAN_BINDIRS = sorted(Path("/usr/lib/postgresql").glob("*/bin"), reverse=True)


def _bindir() -> Path | None:
    pg_config = shutil.which("pg_config")
    if pg_config:
        found = Path(subprocess.run([pg_config, "--bindir"], capture_output=True, text=True).stdout.strip())
        if (found / "initdb").exists():
            return found
    for candidate in _DEBIAN_BINDIRS:
        if (candidate / "initdb").exists():
            return candidate
    return None


class PrivatePostgres:
    """initdb + pg_ctl start/stop on a free loopback port; `url` is a SQLAlchemy URL."""

    def __init__(self, settings: dict[str, str] | None = None) -> None:
        bindir = _bindir()
        if bindir is None:
            message = "PostgreSQL server binaries (initdb, pg_ctl) not found"
            if IN_CI:
                pytest.fail(message + " (CI=true: the outage tests must run)")
            pytest.skip(message)
        self.bindir = bindir
        self.port = free_port()
        self.settings = {"listen_addresses": "127.0.0.1", "max_connections": "200", **(settings or {})}
        self.root = Path(tempfile.mkdtemp(prefix="assetbridge-pg-"))
        self.data = self.root / "data"
        self.log = self.root / "postgres.log"
        self._as_postgres = os.geteuid() == 0
        if self._as_postgres:
            owner = pwd.getpwnam("postgres")
            os.chown(self.root, owner.pw_uid, owner.pw_gid)
        self._run("initdb", "-D", str(self.data), "-A", "trust", "-U", "postgres", "--no-sync", "-E", "UTF8")

    @property
    def url(self) -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/postgres"

    def start(self) -> PrivatePostgres:
        options = " ".join(f"-c {k}={v}" for k, v in self.settings.items())
        options += f" -p {self.port} -k {self.root}"
        self._run("pg_ctl", "-D", str(self.data), "-l", str(self.log), "-o", options, "-w", "-t", "30", "start")
        return self

    def stop(self, mode: str = "fast") -> None:
        """mode: smart, fast (disconnect everyone, clean shutdown) or immediate (like a crash)."""
        self._run("pg_ctl", "-D", str(self.data), "-m", mode, "-w", "-t", "30", "stop")

    def running(self) -> bool:
        return self._run("pg_ctl", "-D", str(self.data), "status", check=False).returncode == 0

    def log_text(self) -> str:
        return self.log.read_text(errors="replace") if self.log.exists() else ""

    def destroy(self) -> None:
        if self.running():
            self.stop("immediate")
        shutil.rmtree(self.root, ignore_errors=True)

    def _run(self, tool: str, *args: str, check: bool = True) -> subprocess.CompletedProcess:
        command = [str(self.bindir / tool), *args]
        if self._as_postgres:
            command = ["runuser", "-u", "postgres", "--", *command]
        done = subprocess.run(command, capture_output=True, text=True, cwd=self.root)
        if check and done.returncode != 0:
            raise RuntimeError(f"{tool} failed ({done.returncode}): {done.stderr[-2000:]}\n{self.log_text()[-2000:]}")
        return done


@pytest.fixture
def private_postgres():
    """A running private cluster, destroyed after the test."""
    cluster = PrivatePostgres().start()
    yield cluster
    cluster.destroy()

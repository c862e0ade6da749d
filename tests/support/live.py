"""Real servers for tests (see assetbridge.server.embedded), with a client helper."""

from __future__ import annotations

import subprocess
from dataclasses import dataclass, field
from pathlib import Path

import httpx

from assetbridge.server.embedded import ThreadServer, free_port, spawn_server, stop_process

ADMIN_KEY = "test-admin-key"
__all__ = ["ADMIN_KEY", "LiveServer", "ServerProcess", "free_port"]


def _client(url: str, key: str | None) -> httpx.Client:
    headers = {"Authorization": f"Bearer {key}"} if key else {}
    return httpx.Client(base_url=url, headers=headers, timeout=30)


class LiveServer(ThreadServer):
    """A uvicorn server in a background thread of this process."""

    def client(self, key: str | None = ADMIN_KEY) -> httpx.Client:
        return _client(self.url, key)


@dataclass
class ServerProcess:
    """`assetbridge serve` as a separate process (for multi-process and kill tests)."""

    database_url: str
    port: int = field(default_factory=free_port)
    workers: int = 1
    log_path: Path | None = None  # None: a temporary file (see spawn_server)
    log_level: str = "warning"
    access_log: bool = False
    interpreter: tuple[str, ...] = ()  # another Python command (tests.support.previous: an older release)
    env: dict[str, str] | None = None
    proc: subprocess.Popen | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 30) -> ServerProcess:
        self.proc = spawn_server(
            self.database_url,
            self.port,
            ADMIN_KEY,
            self.workers,
            timeout,
            log_path=self.log_path,
            log_level=self.log_level,
            access_log=self.access_log,
            env=self.env,
            interpreter=self.interpreter,
        )
        return self

    def log_text(self) -> str:
        return self.proc.log_path.read_text(errors="replace") if self.proc else ""

    def stop(self) -> None:
        stop_process(self.proc)

    def client(self, key: str | None = ADMIN_KEY) -> httpx.Client:
        return _client(self.url, key)

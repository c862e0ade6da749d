"""Running a real assetbridge server from Python: in a thread of this process, or as a child process.

Used by the demo, the benchmarks and the tests; both bind loopback only.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path

import httpx
import uvicorn
from starlette.types import ASGIApp

from .app import create_app
from .settings import Settings


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ThreadServer:
    """uvicorn serving create_app(settings) on 127.0.0.1 in a daemon thread."""

    def __init__(
        self, settings: Settings, port: int | None = None, wrap: Callable[[ASGIApp], ASGIApp] | None = None
    ) -> None:
        """wrap: an ASGI layer put around the app (a test's variant of the server)."""
        self.settings = settings
        self.wrap = wrap
        self.port = port or free_port()
        self._server: uvicorn.Server | None = None
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        return f"http://127.0.0.1:{self.port}"

    def start(self, timeout: float = 30) -> ThreadServer:
        app: ASGIApp = create_app(self.settings)
        if self.wrap is not None:
            app = self.wrap(app)
        config = uvicorn.Config(app, host="127.0.0.1", port=self.port, log_level="warning", access_log=False)
        self._server = uvicorn.Server(config)
        self._thread = threading.Thread(target=self._server.run, name="assetbridge-server", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + timeout
        while not self._server.started:
            if time.monotonic() > deadline or not self._thread.is_alive():
                raise RuntimeError("the assetbridge server did not start")
            time.sleep(0.01)
        return self

    def stop(self) -> None:
        if self._server is not None:
            self._server.should_exit = True
            if self._thread is not None:
                self._thread.join(timeout=10)


class LoggedProcess(subprocess.Popen[bytes]):
    """A server child process and the file its output goes to."""

    log_path: Path


@contextmanager
def thread_server(settings: Settings, port: int | None = None) -> Iterator[str]:
    """Yields the URL of a ThreadServer; stops it on exit."""
    server = ThreadServer(settings, port).start()
    try:
        yield server.url
    finally:
        server.stop()


def spawn_server(
    database_url: str,
    port: int,
    admin_key: str | None = None,
    workers: int = 1,
    timeout: float = 30,
    log_path: str | os.PathLike[str] | None = None,
    log_level: str = "warning",
    env: dict[str, str] | None = None,
    access_log: bool = False,
    interpreter: Sequence[str] = (),
) -> LoggedProcess:
    """`assetbridge serve` as a child process; returns once /healthz answers.

    Its output goes to log_path (a new temporary file if None; `proc.log_path` says
    which), not to a pipe: nobody drains a pipe, and a full one would stall the server.
    interpreter: the Python command to run it with (default this one; a test runs another version's).
    """
    child_env = {**os.environ, **(env or {}), "ASSETBRIDGE_DATABASE_URL": database_url}
    if admin_key:
        child_env["ASSETBRIDGE_ADMIN_KEY"] = admin_key
    if log_path is None:
        handle, log_path = tempfile.mkstemp(prefix="assetbridge-server-", suffix=".log")
        os.close(handle)
    command = [
        *(interpreter or [sys.executable]),
        "-m",
        "assetbridge.server.cli",
        "serve",
        "--port",
        str(port),
        "--workers",
        str(workers),
    ]
    with open(log_path, "ab") as log:
        proc = LoggedProcess(
            [*command, "--log-level", log_level, *(["--access-log"] if access_log else [])],
            env=child_env,
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    proc.log_path = Path(log_path)  # where its output goes
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"the server exited at start: {proc.log_path.read_text(errors='replace')[-2000:]}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/healthz", timeout=1).status_code == 200:
                return proc
        except httpx.HTTPError:
            time.sleep(0.1)
    proc.terminate()
    raise RuntimeError(f"the server did not become healthy in {timeout:.0f} s")


def stop_process(proc: subprocess.Popen[bytes] | None, timeout: float = 10) -> None:
    if proc is not None and proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()

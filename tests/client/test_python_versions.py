"""`assetbridge[cli]` (the HTTP clients, the libraries and the fleet CLI, no torch) on every Python
it supports, 3.9 to 3.13: a virtual environment per interpreter gets the wheel of this tree, and
tests/portable/client_suite.py runs in it against a live server (on this interpreter).

The default suite runs the two ends, 3.9 and 3.13; ASSETBRIDGE_RELIABILITY=full runs 3.10 and 3.12 too.
The interpreters are pyenv's (these machines have 3.9 - 3.13); one that is missing skips, but fails
in CI. Each environment's dependencies are installed once and kept under ~/.cache, keyed by
pyproject.toml; the wheel itself is reinstalled on every run.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from assetbridge.server.settings import Settings
from tests.support.cache import USER_CACHE
from tests.support.live import ADMIN_KEY, LiveServer
from tests.support.scale import FULL
from tests.support.stores import IN_CI

ROOT = Path(__file__).resolve().parents[2]
SUITE = ROOT / "tests" / "portable" / "client_suite.py"
# 3.11 runs the whole suite; the default suite checks the two ends of the range, the full reliability
# run every version between them too (each is about 20-45 s)
VERSIONS = ("3.9", "3.10", "3.12", "3.13") if FULL else ("3.9", "3.13")
CACHE = USER_CACHE / "test-pythons"


def interpreter(version: str) -> str | None:
    """pyenv's interpreter of that version, else one on PATH that runs (a pyenv shim of a version
    not selected does not)."""
    root = Path(os.environ.get("PYENV_ROOT", Path.home() / ".pyenv")) / "versions"
    candidates = [str(p) for p in sorted(root.glob(f"{version}.*/bin/python{version}"), reverse=True)]
    found = shutil.which(f"python{version}")
    for python in [*candidates, *([found] if found else [])]:
        if subprocess.run([python, "-c", "pass"], capture_output=True).returncode == 0:
            return python
    return None


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    built = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--quiet",
            "--no-deps",
            "--disable-pip-version-check",
            "-w",
            str(out),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
    )
    assert built.returncode == 0, built.stderr[-3000:]
    (found,) = out.glob("assetbridge-*.whl")
    return found


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    live = LiveServer(
        Settings(database_url=f"sqlite:///{tmp_path_factory.mktemp('pythons') / 'a.db'}", admin_key=ADMIN_KEY)
    ).start()
    yield live
    live.stop()


def environment(version: str, python: str, wheel: Path) -> Path:
    digest = hashlib.sha256((ROOT / "pyproject.toml").read_bytes()).hexdigest()[:12]
    venv = CACHE / f"{version}-{digest}"
    bin_python = venv / "bin" / "python"
    if not (venv / ".complete").exists():
        for stale in CACHE.glob(f"{version}-*"):  # environments of an earlier pyproject.toml
            shutil.rmtree(stale, ignore_errors=True)
        subprocess.run([python, "-m", "venv", str(venv)], check=True)
        deps = subprocess.run(
            [str(bin_python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", f"{wheel}[cli]"],
            capture_output=True,
            text=True,
        )
        assert deps.returncode == 0, deps.stderr[-3000:]
        (venv / ".complete").touch()
    fresh = subprocess.run(
        [str(bin_python), "-m", "pip", "install", "--quiet", "--disable-pip-version-check", "--no-deps",
         "--force-reinstall", str(wheel)],
        capture_output=True,
        text=True,
    )  # fmt: skip
    assert fresh.returncode == 0, fresh.stderr[-3000:]
    return bin_python


@pytest.mark.slow
@pytest.mark.parametrize("version", VERSIONS)
def test_the_torch_free_client_and_cli_work_on(version, wheel, server, tmp_path):
    python = interpreter(version)
    if python is None:
        message = f"no Python {version} on this machine (pyenv install {version})"
        if IN_CI:
            pytest.fail(message)
        pytest.skip(message)
    bin_python = environment(version, python, wheel)
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    run = subprocess.run(
        [str(bin_python), str(SUITE), server.url, ADMIN_KEY, str(tmp_path)],
        capture_output=True,
        text=True,
        env=env,
        cwd=tmp_path,
        timeout=600,
    )
    assert run.returncode == 0, run.stdout[-3000:] + run.stderr[-5000:]
    assert f"on Python {version}." in run.stdout, run.stdout

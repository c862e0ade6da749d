"""The code base stays lint-clean and formatted (ruff, configured in pyproject.toml)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SOURCES = ["core", "schemas", "server", "client", "digitnav", "babyai", "migrations", "tests", "benchmarks"]


def ruff(*args: str) -> subprocess.CompletedProcess:
    exe = shutil.which("ruff", path=str(Path(sys.executable).parent)) or shutil.which("ruff")
    if exe is None:
        pytest.skip("ruff is not installed (it comes with the [dev] extra)")
    return subprocess.run([exe, *args, *SOURCES], cwd=ROOT, capture_output=True, text=True)


def test_ruff_finds_nothing():
    out = ruff("check", "--output-format", "concise")
    assert out.returncode == 0, out.stdout + out.stderr


def test_code_is_formatted():
    out = ruff("format", "--check")
    assert out.returncode == 0, out.stdout + out.stderr

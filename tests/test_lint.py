"""The code base stays lint-clean and formatted (ruff, configured in pyproject.toml)."""

import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.typecheck import mypy

ROOT = Path(__file__).resolve().parents[1]
# the packages that install under the assetbridge namespace (migrations: Alembic's scripts, imported by the
# server, not checked as a package of their own)
PACKAGES = ("core", "schemas", "client", "server", "migrations", "digitnav", "babyai")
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


def test_types_check_strictly(tmp_path):
    """mypy, strict (pyproject.toml [tool.mypy]), on every package: the layers users import and the
    benchmarks (digitnav, babyai). The packages live at the top of the repository and install under
    the assetbridge namespace; a tree of links lays them out that way for mypy."""
    targets = [arg for package in PACKAGES if package != "migrations" for arg in ("-p", f"assetbridge.{package}")]
    out = mypy(tmp_path, PACKAGES, *targets)
    assert out.returncode == 0, out.stdout + out.stderr

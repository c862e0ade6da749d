"""The code base stays lint-clean and formatted (ruff, configured in pyproject.toml)."""

import importlib.util
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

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
    if importlib.util.find_spec("mypy") is None:
        pytest.skip("mypy is not installed (it comes with the [dev] extra)")
    tree = tmp_path / "assetbridge"
    tree.mkdir()
    for layer in PACKAGES:
        (tree / layer).symlink_to(ROOT / layer, target_is_directory=True)
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "mypy",
            "--config-file",
            str(ROOT / "pyproject.toml"),
            "--cache-dir",
            str(ROOT / ".mypy_cache"),
        ]
        + [arg for package in PACKAGES if package != "migrations" for arg in ("-p", f"assetbridge.{package}")],
        cwd=tmp_path,
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stdout + out.stderr

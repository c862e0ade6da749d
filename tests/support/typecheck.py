"""mypy as the project runs it: strict (pyproject.toml [tool.mypy]) over a tree of links that lays
the top-level packages out under the assetbridge namespace, as they install."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.cache import USER_CACHE

ROOT = Path(__file__).resolve().parents[2]
# outside the checkout; mypy checks each cached module against its source's hash, so a changed file is
# checked again
CACHE = USER_CACHE / "mypy"


def mypy(folder: Path, layers: tuple[str, ...], *targets: str) -> subprocess.CompletedProcess[str]:
    """mypy run in `folder` (where assetbridge/<layer> links are made) on `targets` (its arguments)."""
    if importlib.util.find_spec("mypy") is None:
        pytest.skip("mypy is not installed (it comes with the [dev] extra)")
    tree = folder / "assetbridge"
    tree.mkdir(exist_ok=True)
    for layer in layers:
        (tree / layer).symlink_to(ROOT / layer, target_is_directory=True)
    command = [sys.executable, "-m", "mypy", "--config-file", str(ROOT / "pyproject.toml")]
    command += ["--cache-dir", str(CACHE), *targets]
    return subprocess.run(command, cwd=folder, capture_output=True, text=True)

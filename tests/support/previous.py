"""The previous release, installed from this repository's own history, for tests that run two
versions side by side (rolling upgrades; docs/deployment.md).

The release's commit is archived with `git archive` and pip-installed (no dependencies) into a
folder of its own. It then runs on this interpreter with `python -S` and that folder ahead of the
virtual environment's site-packages: without -S, the environment's editable install of the current
tree would shadow it. No history (an unpacked sdist): skipped, but failed when CI=true.
"""

from __future__ import annotations

import os
import subprocess
import sys
import sysconfig
from dataclasses import dataclass
from pathlib import Path

import pytest

from tests.support.stores import IN_CI

ROOT = Path(__file__).resolve().parents[2]
# CHANGELOG.md names each release's commit.
PREVIOUS_VERSION = "0.1.0"
PREVIOUS_COMMIT = "1c9f6abbb0cf9029782b4cda42690fcd81d37948"


@dataclass(frozen=True)
class Release:
    version: str
    site: Path  # where it is installed

    @property
    def interpreter(self) -> list[str]:
        return [sys.executable, "-S"]

    @property
    def env(self) -> dict[str, str]:
        paths = sysconfig.get_paths()
        search = [str(self.site), paths["purelib"], paths["platlib"]]
        return {**os.environ, "PYTHONPATH": os.pathsep.join(dict.fromkeys(search))}

    def run(self, *args: str, **options) -> subprocess.CompletedProcess[str]:
        """`assetbridge ARGS` of this release."""
        return subprocess.run(
            [*self.interpreter, "-m", "assetbridge.server.cli", *args],
            capture_output=True,
            text=True,
            env={**self.env, **options.pop("env", {})},
            cwd=self.site,  # not the repository, whose editable install's metadata would answer first
            **options,
        )


def install_previous(folder: Path) -> Release:
    if subprocess.run(["git", "-C", str(ROOT), "cat-file", "-e", f"{PREVIOUS_COMMIT}^{{commit}}"]).returncode != 0:
        message = f"release {PREVIOUS_VERSION} ({PREVIOUS_COMMIT[:7]}) is not in this checkout's history"
        if IN_CI:
            pytest.fail(message + " (CI=true: the version tests must run)")
        pytest.skip(message)
    tree = folder / "tree"
    tree.mkdir(parents=True)
    archive = subprocess.run(["git", "-C", str(ROOT), "archive", PREVIOUS_COMMIT], capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(tree)], input=archive.stdout, check=True)
    site = folder / "site"
    out = subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--disable-pip-version-check"]
        + ["--target", str(site), str(tree)],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stderr[-3000:]
    release = Release(PREVIOUS_VERSION, site)
    probe = subprocess.run(
        [*release.interpreter, "-c", "import importlib.metadata as m; print(m.version('assetbridge'))"],
        capture_output=True,
        text=True,
        env=release.env,
        cwd=site,
    )
    assert probe.stdout.strip() == PREVIOUS_VERSION, (probe.stdout, probe.stderr)
    return release


@pytest.fixture(scope="session")
def previous_release(tmp_path_factory) -> Release:
    return install_previous(tmp_path_factory.mktemp("previous-release"))

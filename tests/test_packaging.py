"""The wheel a user installs holds every package and data file the code reads, and builds without
setuptools' warnings (a data folder inside a package that the configuration does not list is one:
setuptools says it may stop installing such folders)."""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_wheel_holds_the_packages_and_their_data(tmp_path):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--disable-pip-version-check",
            "-v",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        capture_output=True,
        text=True,
    )
    assert out.returncode == 0, out.stdout[-4000:] + out.stderr[-4000:]
    log = out.stdout + out.stderr
    assert "is absent from the `packages` configuration" not in log, log[-4000:]
    (wheel,) = tmp_path.glob("assetbridge-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    expected = {
        "assetbridge/server/console/index.html",
        "assetbridge/server/console/app.js",
        "assetbridge/server/console/console.css",
        "assetbridge/migrations/script.py.mako",
        "assetbridge/digitnav/checkpoints/policy.safetensors",
        "assetbridge/babyai/checkpoints/GoToLocal.safetensors",
    }
    expected |= {
        f"assetbridge/{p.relative_to(ROOT).as_posix()}" for p in (ROOT / "migrations" / "versions").glob("*.py")
    }
    expected |= {  # every module of the product, so that a new subpackage missing from pyproject fails here
        f"assetbridge/{p.relative_to(ROOT).as_posix()}"
        for package in ("core", "schemas", "server", "client", "digitnav", "babyai", "migrations")
        for p in (ROOT / package).rglob("*.py")
        if "__pycache__" not in p.parts
    }
    assert expected <= names, sorted(expected - names)
    assert not any(name.startswith(("tests/", "benchmarks/", "assetbridge/tests")) for name in names)

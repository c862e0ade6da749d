"""Shared test settings: hypothesis profiles and the database URLs under test."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile("default", deadline=None, suppress_health_check=[HealthCheck.too_slow])
# `HYPOTHESIS_PROFILE=thorough ./dev test` explores ten times as far.
settings.register_profile("thorough", deadline=None, max_examples=3000, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


def pytest_sessionstart(session) -> None:
    """Compile the bridge's loops (core.active_set) once, before any test starts a server: on a
    fresh clone numba compiles them in about ten seconds, which a server would otherwise spend in
    its start-up (its warm-up) while a test waits for it to answer."""
    from assetbridge.core.bridge import warm_up

    warm_up()


# ---- databases: see support/stores.py ------------------------------------------------

# ---- figures: what the reliability tests measured, for RELIABILITY.md ----------------
import json  # noqa: E402
import platform  # noqa: E402
import time  # noqa: E402

import pytest  # noqa: E402

from tests.support.fixtures import admin, lib_name, library, rng, server  # noqa: E402,F401  (fixtures)
from tests.support.previous import previous_release  # noqa: E402,F401  (fixture)
from tests.support.private_postgres import private_postgres  # noqa: E402,F401  (fixture)
from tests.support.stores import database_url, db, postgres_url  # noqa: E402,F401  (fixtures)

_FIGURES: dict[str, dict] = {}


@pytest.fixture
def figures():
    """figures(name, **numbers): keep what a test measured; written out when ASSETBRIDGE_FIGURES_OUT is set."""

    def record(name: str, **numbers) -> None:
        _FIGURES.setdefault(name, {}).update(numbers)

    return record


def _commit() -> str:
    """The commit the figures were measured at (with "+changes" when the code differs from it: reports/,
    which a run rewrites, beginning with the figures file it deletes before it starts, does not count)."""
    import subprocess
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    head = subprocess.run(["git", "-C", str(root), "rev-parse", "--short", "HEAD"], capture_output=True, text=True)
    dirty = subprocess.run(
        ["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no", "--", ".", ":(exclude)reports"],
        capture_output=True,
        text=True,
    )
    return (head.stdout.strip() or "unknown") + ("+changes" if dirty.stdout.strip() else "")


def pytest_sessionfinish(session, exitstatus):
    out = os.environ.get("ASSETBRIDGE_FIGURES_OUT")
    if out and _FIGURES:
        from tests.support.scale import FULL

        meta = {"full": FULL, "exit_status": int(exitstatus), "finished": time.strftime("%Y-%m-%d %H:%M:%S %Z")}
        meta["machine"] = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
        meta["commit"] = _commit()
        with open(out, "w") as f:
            json.dump({"meta": meta, "figures": _FIGURES}, f, indent=1, sort_keys=True)

"""Shared test settings: hypothesis profiles and the database URLs under test."""

from __future__ import annotations

import os

from hypothesis import HealthCheck, settings

settings.register_profile("default", deadline=None, suppress_health_check=[HealthCheck.too_slow])
# `HYPOTHESIS_PROFILE=thorough ./dev test` explores ten times as far.
settings.register_profile("thorough", deadline=None, max_examples=3000, suppress_health_check=[HealthCheck.too_slow])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "default"))


# ---- databases: see databases.py ------------------------------------------------

from databases import database_url, postgres_url  # noqa: E402,F401  (fixtures)
from live_fixtures import admin, lib_name, library, rng, server  # noqa: E402,F401  (fixtures)

"""Fixtures: a live server per database kind, shared by a test module; tests use fresh library names."""

from __future__ import annotations

import uuid

import numpy as np
import pytest

from assetbridge.server.settings import Settings
from tests.support.bodies import make_library
from tests.support.live import ADMIN_KEY, LiveServer
from tests.support.stores import make_database_url


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def server(request, tmp_path_factory):
    url = make_database_url(request.param, tmp_path_factory.mktemp("db"), request)
    live = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY, max_body_bytes=1 << 20)).start()
    yield live
    live.stop()


@pytest.fixture
def admin(server):
    with server.client() as client:
        yield client


@pytest.fixture
def lib_name() -> str:
    return f"lib-{uuid.uuid4().hex[:10]}"


@pytest.fixture
def library(admin, lib_name):
    """A small library (C=8, L=2, k_max=4) created on the live server."""
    make_library(admin, lib_name, k_max=4)
    return lib_name


@pytest.fixture
def rng():
    return np.random.default_rng(0)

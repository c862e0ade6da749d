"""What a platform team runs: serve's settings from the environment and from secret files, the
connection budget, /metrics summed over several workers, and the version everywhere a tool looks
(docs/deployment.md)."""

from __future__ import annotations

import importlib.metadata
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from assetbridge.schemas import __version__
from assetbridge.server.cli import _connection_budget
from assetbridge.server.db import open_database
from assetbridge.server.embedded import free_port, stop_process
from assetbridge.server.settings import Settings
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, ServerProcess


def _clean_env(**extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("ASSETBRIDGE_")}
    return {**env, **extra}


def _serve(env: dict[str, str], *flags: str) -> subprocess.Popen[bytes]:
    return subprocess.Popen(
        [sys.executable, "-m", "assetbridge.server.cli", "serve", *flags],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        cwd="/",
    )


def _wait(url: str, proc: subprocess.Popen[bytes], timeout: float = 30) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stdout.read().decode(errors="replace") if proc.stdout else ""
        try:
            if httpx.get(url, timeout=1).status_code == 200:
                return
        except httpx.HTTPError:
            time.sleep(0.1)
    raise AssertionError(f"{url} did not answer in {timeout:.0f} s")


def test_the_version_is_one_and_everywhere(tmp_path):
    assert __version__ == importlib.metadata.version("assetbridge")
    out = subprocess.run([sys.executable, "-m", "assetbridge.server.cli", "--version"], capture_output=True, text=True)
    assert out.returncode == 0 and out.stdout.strip() == f"assetbridge {__version__}"
    import assetbridge.client
    import assetbridge.server

    assert assetbridge.client.__version__ == assetbridge.server.__version__ == __version__
    from assetbridge.server.app import create_app

    assert (
        create_app(Settings(database_url=f"sqlite:///{tmp_path / 'v.db'}")).openapi()["info"]["version"] == __version__
    )
    changelog = (Path(__file__).parents[2] / "CHANGELOG.md").read_text()
    assert re.search(rf"^## {re.escape(__version__)}\b", changelog, re.M), "CHANGELOG.md has no entry for this version"


def test_every_setting_is_in_the_deployment_table():
    table = (Path(__file__).parents[2] / "docs" / "deployment.md").read_text()
    missing = [name for name in Settings.model_fields if f"| `ASSETBRIDGE_{name.upper()}` |" not in table]
    assert not missing, f"docs/deployment.md's settings table lacks {missing}"


def test_serve_takes_every_setting_from_the_environment_and_secrets_from_files(tmp_path):
    port = free_port()
    key_file, url_file = tmp_path / "admin_key", tmp_path / "database_url"
    key_file.write_text("key-from-a-file\n")  # the line feed an editor leaves is not part of it
    url_file.write_text(f"sqlite:///{tmp_path / 'env.db'}\n")
    env = _clean_env(
        ASSETBRIDGE_HOST="127.0.0.1",
        ASSETBRIDGE_PORT=str(port),
        ASSETBRIDGE_WORKERS="1",
        ASSETBRIDGE_ROOT_PATH="/fleet",
        ASSETBRIDGE_ADMIN_KEY_FILE=str(key_file),
        ASSETBRIDGE_DATABASE_URL_FILE=str(url_file),
        ASSETBRIDGE_LOG_LEVEL="warning",
    )
    proc = _serve(env)
    try:
        base = f"http://127.0.0.1:{port}"
        _wait(base + "/healthz", proc)
        assert httpx.get(base + "/healthz").json()["version"] == __version__
        headers = {"Authorization": "Bearer key-from-a-file"}
        assert httpx.get(base + "/v1/libraries", headers=headers).status_code == 200
        assert httpx.get(base + "/v1/libraries", headers={"Authorization": "Bearer key-from-a-fil"}).status_code == 401
        docs = httpx.get(base + "/docs").text
        assert "/fleet/openapi.json" in docs  # the docs link under the proxy's prefix
        assert (tmp_path / "env.db").exists()
    finally:
        stop_process(proc)


@pytest.mark.parametrize(
    ("env", "flags", "says"),
    [
        ({"ASSETBRIDGE_PORT": "eighty"}, (), "ASSETBRIDGE_PORT: Input should be a valid integer"),
        ({}, ("--port", "70000"), "--port: Input should be less than or equal to 65535"),
        ({"ASSETBRIDGE_WORKERS": "0"}, (), "ASSETBRIDGE_WORKERS: Input should be greater than or equal to 1"),
        ({"ASSETBRIDGE_ROOT_PATH": "fleet/"}, (), "ASSETBRIDGE_ROOT_PATH"),
        ({"ASSETBRIDGE_LOG_LEVEL": "loud"}, (), "ASSETBRIDGE_LOG_LEVEL"),
        ({"ASSETBRIDGE_ADMIN_KEY_FILE": "/no/such/file"}, (), "ASSETBRIDGE_ADMIN_KEY_FILE=/no/such/file: No such file"),
        (
            {"ASSETBRIDGE_ADMIN_KEY": "a", "ASSETBRIDGE_ADMIN_KEY_FILE": "/etc/hostname"},
            (),
            "set ASSETBRIDGE_ADMIN_KEY or ASSETBRIDGE_ADMIN_KEY_FILE, not both",
        ),
        ({"ASSETBRIDGE_SSL_CERTFILE": "/etc/hostname"}, (), "--ssl-certfile and --ssl-keyfile go together"),
    ],
)
def test_a_bad_setting_stops_serve_with_its_name(tmp_path, env, flags, says):
    out = subprocess.run(
        [sys.executable, "-m", "assetbridge.server.cli", "serve", *flags],
        env=_clean_env(ASSETBRIDGE_DATABASE_URL=f"sqlite:///{tmp_path / 'x.db'}", **env),
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert out.returncode == 2 and says in out.stderr, out.stderr
    assert not (tmp_path / "x.db").exists()  # refused before it touched the database


@pytest.mark.postgres
def test_serve_warns_when_the_workers_pools_exceed_what_postgresql_takes(postgres_url):
    db = open_database(Settings(database_url=postgres_url))
    try:
        few = _connection_budget(db.write_engine, Settings(database_url=postgres_url, workers=1, db_pool_size=2))
        many = _connection_budget(db.write_engine, Settings(database_url=postgres_url, workers=64))
    finally:
        db.dispose()
    assert few is None
    assert many is not None and "64 workers x 2 pools x (10 + 10 overflow) may open 2560 connections" in many
    assert "ASSETBRIDGE_DB_POOL_SIZE" in many


@pytest.mark.slow
def test_two_workers_metrics_count_every_request_in_one_scrape(database_url, tmp_path):
    folder = tmp_path / "metrics"
    server = ServerProcess(database_url, workers=2, env={"ASSETBRIDGE_METRICS_DIR": str(folder)}).start()
    try:
        with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}) as admin:
            make_library(admin, "metered")
            assert (
                admin.post("/v1/libraries/metered/assets", json=asset_body(np.random.default_rng(0))).status_code == 201
            )
        n = 60
        for _ in range(n):  # a connection each, so the kernel spreads them over both workers
            with httpx.Client(base_url=server.url, headers={"Authorization": f"Bearer {ADMIN_KEY}"}) as one:
                r = one.post("/v1/libraries/metered/bridge", json={"mean": [0.0] * 8, "std": [1.0] * 8})
                assert r.status_code == 200, r.text
        text = httpx.get(server.url + "/metrics").text
        per_worker = _bridges_per_worker(folder)
    finally:
        server.stop()
    assert len(per_worker) == 2 and all(per_worker.values()), per_worker  # both answered some: one scrape sums them
    bridges = re.search(r'^assetbridge_bridges_total\{[^}]*library="metered"[^}]*\} (\S+)$', text, re.M)
    assert bridges is not None and float(bridges.group(1)) == n, text[:3000]
    routed = re.findall(
        r'^assetbridge_requests_total\{[^}]*route="/v1/libraries/\{name\}/bridge"[^}]*status="200"[^}]*\} (\S+)$',
        text,
        re.M,
    )
    fast = re.search(r'^assetbridge_bridge_fast_path_total\{outcome="answered"\} (\S+)$', text, re.M)
    assert sum(map(float, routed)) + (float(fast.group(1)) if fast else 0) >= n
    assert 'assetbridge_library_size{library="metered"} 1.0' in text


def _bridges_per_worker(folder) -> dict[str, float]:
    """Each worker's own count of bridges, from the files the workers share (counter_<pid>.db)."""
    from prometheus_client.mmap_dict import MmapedDict

    counts = {}
    for path in folder.glob("counter_*.db"):
        values = MmapedDict.read_all_values_from_file(str(path))
        counts[path.stem] = sum(value for key, value, *_ in values if '"assetbridge_bridges_total"' in key)
    return counts

"""The server behind nginx under a path prefix, with docs/deploy/nginx.conf as it ships (its ports
changed): the API, /docs and its OpenAPI document, and the console in a real browser all work
under /assetbridge/. Needs Debian's nginx (.ci/run installs nginx-light): skipped without it on a
laptop, failed in CI."""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from pathlib import Path

import httpx
import numpy as np
import pytest

from tests.support import browser
from tests.support.bodies import asset_body, make_library
from tests.support.live import ADMIN_KEY, ServerProcess, free_port
from tests.support.stores import IN_CI

EXAMPLE = Path(__file__).resolve().parents[2] / "docs" / "deploy" / "nginx.conf"
PREFIX = "/assetbridge"


def _nginx() -> str:
    found = shutil.which("nginx") or ("/usr/sbin/nginx" if os.path.exists("/usr/sbin/nginx") else None)
    if found is None:
        message = "nginx is not installed (apt-get install -y nginx-light)"
        if IN_CI:
            pytest.fail(message + " (CI=true: .ci/run installs it)")
        pytest.skip(message)
    return found


@pytest.fixture(scope="module")
def proxied(tmp_path_factory):
    nginx = _nginx()
    folder = tmp_path_factory.mktemp("proxy")
    server = ServerProcess(f"sqlite:///{folder / 'assetbridge.db'}", env={"ASSETBRIDGE_ROOT_PATH": PREFIX}).start()
    port = free_port()
    site = EXAMPLE.read_text()
    assert "server 127.0.0.1:8000;" in site and "listen 8080;" in site
    site = site.replace("server 127.0.0.1:8000;", f"server 127.0.0.1:{server.port};")
    site = site.replace("listen 8080;", f"listen 127.0.0.1:{port};")
    (folder / "site.conf").write_text(site)
    user = "user root;" if os.geteuid() == 0 else ""
    temp = "\n".join(
        f"{kind}_temp_path {folder / kind};" for kind in ("client_body", "proxy", "fastcgi", "uwsgi", "scgi")
    )
    (folder / "nginx.conf").write_text(
        f"{user}\nworker_processes 1;\npid {folder / 'nginx.pid'};\nerror_log {folder / 'error.log'};\n"
        f"daemon off;\nevents {{}}\nhttp {{\n  access_log off;\n  {temp}\n  include {folder / 'site.conf'};\n}}\n"
    )
    proc = subprocess.Popen([nginx, "-p", str(folder), "-c", str(folder / "nginx.conf")], stderr=subprocess.PIPE)
    base = f"http://127.0.0.1:{port}{PREFIX}"
    deadline = time.monotonic() + 15
    while True:
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else "nginx exited"
        try:
            if httpx.get(base + "/healthz", timeout=1).status_code == 200:
                break
        except httpx.HTTPError:
            pass
        assert time.monotonic() < deadline, "nginx did not pass /healthz on"
        time.sleep(0.1)
    with httpx.Client(base_url=base, headers={"Authorization": f"Bearer {ADMIN_KEY}"}) as admin:
        make_library(admin, "behind")
        rng = np.random.default_rng(0)
        for _ in range(3):
            assert admin.post("/v1/libraries/behind/assets", json=asset_body(rng)).status_code == 201
    yield {"base": base, "server": server}
    proc.terminate()
    proc.wait(timeout=10)
    server.stop()


def test_the_api_and_the_bridge_fast_path_answer_under_the_prefix(proxied):
    with httpx.Client(base_url=proxied["base"], headers={"Authorization": f"Bearer {ADMIN_KEY}"}) as admin:
        for _ in range(3):  # the first looks the key up in the route; the fast path answers the others
            bridge = admin.post("/v1/libraries/behind/bridge", json={"mean": [0.0] * 8, "std": [1.0] * 8})
            assert bridge.status_code == 200, bridge.text
        metrics = admin.get("/metrics").text
    # the fast path (a middleware matching the path) answered it, as it does without a prefix
    assert re.search(r'^assetbridge_bridge_fast_path_total\{outcome="answered"\} [1-9]', metrics, re.M), metrics[:2000]


def test_docs_and_their_openapi_document_load_under_the_prefix(proxied):
    base = proxied["base"]
    docs = httpx.get(base + "/docs")
    assert docs.status_code == 200 and f"{PREFIX}/openapi.json" in docs.text
    assert "default-src 'self'" in docs.headers["content-security-policy"]
    document = httpx.get(base + "/openapi.json")
    assert document.status_code == 200 and document.json()["info"]["title"] == "assetbridge"
    assets = re.findall(r'(?:src|href)="([^"]+\.(?:js|css))"', docs.text)
    assert assets, docs.text[:1000]
    for asset in assets:
        url = asset if asset.startswith("http") else f"http://{httpx.URL(base).netloc.decode()}{asset}"
        assert asset.startswith(PREFIX), asset  # the page's scripts come through the proxy too
        assert httpx.get(url).status_code == 200, url


def test_the_console_works_in_a_browser_under_the_prefix(proxied):
    moved = httpx.get(proxied["base"] + "/console", follow_redirects=False)
    assert moved.status_code == 307 and moved.headers["location"] == "console/"
    browser.require()
    driver = browser.chromium()
    try:
        browser.sign_in(driver, proxied["base"], ADMIN_KEY)
        rows = driver.find_elements("css selector", "#libraries tbody tr")
        assert [row.text.split()[0] for row in rows] == ["behind"]
        problems = [e["message"] for e in driver.get_log("browser") if e["level"] in ("SEVERE", "ERROR")]
        assert not problems, problems
    finally:
        driver.quit()

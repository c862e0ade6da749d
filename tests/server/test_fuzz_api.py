"""Schemathesis against the server's own OpenAPI schema: every route, with an admin key, bounded examples.

No 5xx, status codes and content types as documented, bodies matching the response schemas.
The full-count run is one command away: ASSETBRIDGE_FUZZ_EXAMPLES=500 ./dev test tests/server/test_fuzz_api.py
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from bodies import make_library
from databases import make_database_url
from live import ADMIN_KEY, ServerProcess

EXAMPLES = int(os.environ.get("ASSETBRIDGE_FUZZ_EXAMPLES", "25"))
CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance"


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_schemathesis_finds_no_server_error(kind, request, tmp_path):
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("schemathesis is not installed (it comes with the [dev] extra)")
    server = ServerProcess(make_database_url(kind, tmp_path, request)).start()
    try:
        with server.client() as admin:
            make_library(admin, "lib")  # so some generated names hit a real library
        out = subprocess.run(
            [exe, "run", f"{server.url}/openapi.json", "-H", f"Authorization: Bearer {ADMIN_KEY}", "-n", str(EXAMPLES),
             "--checks", CHECKS, "--seed", "1", "--workers", "1"],
            capture_output=True, text=True, timeout=600, cwd=tmp_path,
        )  # fmt: skip
    finally:
        server.stop()
    assert out.returncode == 0, out.stdout[-6000:]

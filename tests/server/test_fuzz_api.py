"""Schemathesis against the server's own OpenAPI schema: every route, with an admin key, bounded examples.

No 5xx, status codes and content types as documented, bodies matching the response schemas.
25 examples per operation in the default suite; 500 under ASSETBRIDGE_RELIABILITY=full (see scale.py),
or any number with ASSETBRIDGE_FUZZ_EXAMPLES=N.
"""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from tests.support.bodies import make_library
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.scale import scaled
from tests.support.stores import make_database_url

EXAMPLES = scaled(25, 500, env="ASSETBRIDGE_FUZZ_EXAMPLES")
CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance"


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_schemathesis_finds_no_server_error(kind, request, tmp_path, figures):
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("schemathesis is not installed (it comes with the [dev] extra)")
    server = ServerProcess(make_database_url(kind, tmp_path, request)).start()
    try:
        with server.client() as admin:
            make_library(admin, "lib")  # so some generated names hit a real library
        # a guard against a hang, not a time limit: the full run's 34 operations x 500 examples took 19-25 min
        # on PostgreSQL with the machine shared, past the 3 s per example this allowed before
        out = subprocess.run(
            [exe, "run", f"{server.url}/openapi.json", "-H", f"Authorization: Bearer {ADMIN_KEY}", "-n", str(EXAMPLES),
             "--checks", CHECKS, "--seed", "1", "--workers", "1"],
            capture_output=True, text=True, timeout=max(600, 6 * EXAMPLES), cwd=tmp_path,
        )  # fmt: skip
    finally:
        server.stop()
    assert out.returncode == 0, out.stdout[-6000:]
    summary = {"examples_per_operation": EXAMPLES, "exit_code": out.returncode}
    for label in ("Operations", "Test cases"):  # schemathesis's own summary lines
        found = re.search(rf"{label}:\s*(.+)", out.stdout)
        if found:
            summary[label.lower().replace(" ", "_")] = found.group(1).strip()
    summary["warnings"] = re.findall(r"⚠️\s*(.+)", out.stdout)
    figures(f"fuzz_api_{kind}", **summary)

"""Schemathesis against the server's own OpenAPI schema: every route, with a scoped agent key and an admin key.

No 5xx, status codes and content types as documented, bodies matching the response schemas, and no
"schema validation mismatch": schemathesis's warning that an operation refused every request the
document calls valid, which means the server enforces a rule the document does not state.

The document's examples (assetbridge.schemas.examples) name two libraries that the test creates
first; tests/support/fuzz_hooks.py gives valid cases the shapes the document states as extensions
(a tensor's axes are the target library's) and sends half of them to those libraries. The agent
key runs first (the admin run revokes keys it finds). Each key's run is split in two: the
operations that change or delete a library run after the others, so a fuzzed admission bound of
1e-300 on the example library does not refuse every later valid submission. The agent key's
settings part (where it only ever gets 403) runs only under ASSETBRIDGE_RELIABILITY=full.

25 examples per operation in the default suite; 500 under ASSETBRIDGE_RELIABILITY=full (see scale.py),
or any number with ASSETBRIDGE_FUZZ_EXAMPLES=N. Past GROUPED_ABOVE examples the "others" part runs as one
schemathesis process per few operations: its fuzzing phase grows by about 25 MB a second (schemathesis
4.32, measured: 12 GB after 8 minutes at 500 examples) and a full run in one process was ended by the
kernel's OOM killer at 20.8 GB on this 24 GB machine. (A grouped run's stateful phase follows links only
between the operations of one group.)
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from assetbridge.schemas.examples import EXAMPLE_LIBRARIES, EXAMPLE_LIBRARY
from tests.support.live import ADMIN_KEY, ServerProcess
from tests.support.scale import FULL, scaled
from tests.support.stores import make_database_url

ROOT = Path(__file__).resolve().parents[2]
EXAMPLES = scaled(25, 500, env="ASSETBRIDGE_FUZZ_EXAMPLES")
CHECKS = "not_a_server_error,status_code_conformance,content_type_conformance,response_schema_conformance"
SETTINGS_OPERATIONS = "^(update_library|delete_library)$"
MISMATCH = "Schema validation mismatch"
GROUPED_ABOVE = 150  # examples per operation past which the "others" part runs in groups of operations
GROUP_SIZE = 4  # operations per schemathesis process when grouped


def _groups(url: str, selection: str) -> list[tuple[str, str]]:
    """The (selection flag, regex) of each schemathesis process of one part: the part as one run, or,
    past GROUPED_ABOVE examples, its operations GROUP_SIZE at a time (the settings part is two)."""
    if EXAMPLES <= GROUPED_ABOVE or selection == "--include":
        return [(selection, SETTINGS_OPERATIONS)]
    import httpx

    document = httpx.get(f"{url}/openapi.json", timeout=30).json()
    ids = sorted(
        op["operationId"]
        for path in document["paths"].values()
        for op in path.values()
        if isinstance(op, dict) and "operationId" in op and not re.match(SETTINGS_OPERATIONS, op["operationId"])
    )
    chunks = [ids[i : i + GROUP_SIZE] for i in range(0, len(ids), GROUP_SIZE)]
    return [("--include", "^(" + "|".join(map(re.escape, chunk)) + ")$") for chunk in chunks]


def _merged(summaries: list[dict]) -> dict:
    """One part's summary from its processes': test cases and operations added up, warnings pooled."""
    if len(summaries) == 1:
        return summaries[0]
    out: dict = {"warnings": sorted({w for s in summaries for w in s["warnings"]})}
    cases = [re.search(r"(\d+) generated, (\d+) passed", s.get("test_cases", "")) for s in summaries]
    if all(cases):
        out["test_cases"] = f"{sum(int(c[1]) for c in cases)} generated, {sum(int(c[2]) for c in cases)} passed"
    selected = [re.search(r"(\d+) selected / (\d+) total", s.get("operations", "")) for s in summaries]
    if all(selected):
        out["operations"] = f"{sum(int(m[1]) for m in selected)} selected / {selected[0][2]} total"
    return out


def _summary(stdout: str) -> dict:
    summary = {}
    for label in ("Operations", "Test cases"):  # schemathesis's own summary lines
        found = re.search(rf"{label}:\s*(.+)", stdout)
        if found:
            summary[label.lower().replace(" ", "_")] = found.group(1).strip()
    summary["warnings"] = re.findall(r"⚠️\s*(.+)", stdout)
    return summary


@pytest.mark.slow
@pytest.mark.parametrize("kind", ["sqlite", "postgresql"])
def test_schemathesis_finds_no_server_error(kind, request, tmp_path, figures):
    exe = shutil.which("schemathesis", path=str(Path(sys.executable).parent))
    if exe is None:
        pytest.skip("schemathesis is not installed (it comes with the [dev] extra)")
    server = ServerProcess(make_database_url(kind, tmp_path, request)).start()
    runs = {}
    try:
        with server.client() as admin:
            for body in EXAMPLE_LIBRARIES.values():
                assert admin.post("/v1/libraries", json=body).status_code == 201
            created = admin.post("/v1/keys", json={"role": "agent", "libraries": [EXAMPLE_LIBRARY]})
            agent_key = created.json()["key"]
        env = {
            **os.environ,
            "SCHEMATHESIS_HOOKS": "tests.support.fuzz_hooks",
            "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
            "ASSETBRIDGE_FUZZ_URL": server.url,
            "ASSETBRIDGE_FUZZ_KEY": ADMIN_KEY,
            "ASSETBRIDGE_FUZZ_LIBRARIES": ",".join(EXAMPLE_LIBRARIES),
        }
        for role, key in (("agent", agent_key), ("admin", ADMIN_KEY)):
            for part, selection in (("others", "--exclude"), ("settings", "--include")):
                if (role, part) == ("agent", "settings") and not FULL:
                    continue  # an agent key only ever gets 403 there (tests/server/test_auth.py); full runs only
                parts = []
                for flag, regex in _groups(server.url, selection):
                    # a guard against a hang, not a time limit: the full run's 34 operations x 500 examples
                    # took 19-25 min on PostgreSQL with the machine shared
                    out = subprocess.run(
                        [exe, "run", f"{server.url}/openapi.json", "-H", f"Authorization: Bearer {key}",
                         "-n", str(EXAMPLES), "--checks", CHECKS, "--seed", "1", "--workers", "1",
                         f"{flag}-operation-id-regex", regex],
                        capture_output=True, text=True, timeout=max(600, 6 * EXAMPLES), cwd=tmp_path, env=env,
                    )  # fmt: skip
                    where = f"{role} key, {part} ({flag} {regex})"
                    assert out.returncode == 0, f"{where}:\n{out.stdout[-6000:]}\n{out.stderr[-2000:]}"
                    assert MISMATCH not in out.stdout, f"{where}:\n{out.stdout[-6000:]}"
                    parts.append(_summary(out.stdout))
                runs[f"{role}_{part}"] = _merged(parts)
    finally:
        server.stop()
    admin_run = runs["admin_others"]
    figures(
        f"fuzz_api_{kind}",
        examples_per_operation=EXAMPLES,
        exit_code=0,
        operations=admin_run.get("operations", "?"),
        test_cases="; ".join(f"{name} {run.get('test_cases', '?')}" for name, run in runs.items()),
        warnings=sorted({f"{name}: {w}" for name, run in runs.items() for w in run["warnings"]}),
    )

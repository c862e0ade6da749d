"""The OpenAPI document is one that client generators accept, and stays so.

Checked on the live server's /openapi.json: operation ids are the short route names, every
reused schema (the tensor encodings above all) is a named component, and the routes that need a
key declare the bearer scheme. Then openapi-python-client generates a client with no warning and
no missing operation, and that generated code drives create library -> submit -> bridge ->
export against the live server; openapi-typescript (npm) turns the document into types.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from tests.support.live import ADMIN_KEY

IN_CI = os.environ.get("CI", "").lower() in ("1", "true", "yes")
TYPESCRIPT_GENERATOR = "openapi-typescript@7.13.0"


@pytest.fixture(scope="module")
def document(server) -> dict:
    with server.client(key=None) as client:
        response = client.get("/openapi.json")
    response.raise_for_status()
    return response.json()


def _operations(document: dict):
    for path, item in document["paths"].items():
        for method, operation in item.items():
            yield path, method, operation


def test_operation_ids_are_short_and_unique(document):
    ids = [op["operationId"] for _, _, op in _operations(document)]
    assert len(ids) == len(set(ids)), sorted(ids)
    assert {"submit_asset", "bridge", "bridge_batch", "export_library", "import_library"} <= set(ids)
    assert all("/" not in i and "_v1_" not in i for i in ids), ids


def _inline_objects(node, where: tuple = ()):
    """Places, outside the top level of components/schemas, where an object schema is spelled out."""
    if isinstance(node, dict):
        top_level_component = len(where) == 3 and where[:2] == ("components", "schemas")
        if "properties" in node and not top_level_component and where[-1:] != ("properties",):
            yield "/".join(map(str, where))
        for key, value in node.items():
            yield from _inline_objects(value, (*where, key))
    elif isinstance(node, list):
        for i, value in enumerate(node):
            yield from _inline_objects(value, (*where, i))


def test_every_reused_schema_is_a_named_component(document):
    schemas = document["components"]["schemas"]
    assert {"Vector", "Matrix", "B64Tensor", "BridgeRequest", "BridgeBatchRequest"} <= set(schemas)
    assert list(_inline_objects(document)) == []
    refs = json.dumps(schemas["Vector"])
    assert "#/components/schemas/B64Tensor" in refs
    body = document["paths"]["/v1/libraries/{name}/bridge"]["post"]["requestBody"]
    assert body["content"]["application/json"]["schema"] == {"$ref": "#/components/schemas/BridgeRequest"}
    # Every $ref resolves.
    text = json.dumps(document)
    for ref in {part.split('"')[0] for part in text.split('"$ref": "#/components/schemas/')[1:]}:
        assert ref in schemas, ref


def test_keys_are_a_security_scheme_not_a_parameter(document):
    assert document["components"]["securitySchemes"]["apiKey"] == {
        "type": "http",
        "scheme": "bearer",
        "description": "an API key: Authorization: Bearer <key>",
    }
    assert document["security"] == [{"apiKey": []}]
    for path, method, operation in _operations(document):
        names = [p["name"].lower() for p in operation.get("parameters", ())]
        assert "authorization" not in names, (method, path)
        if path in ("/healthz", "/readyz", "/metrics"):
            assert operation["security"] == []


def _require_tool(found: bool, what: str) -> None:
    if not found:
        if IN_CI:
            pytest.fail(f"{what} is not installed (CI installs it: .ci/run)")
        pytest.skip(f"{what} is not installed")


@pytest.fixture(scope="module")
def generated_client(document, tmp_path_factory) -> Path:
    generator = Path(sys.executable).with_name("openapi-python-client")
    _require_tool(generator.exists(), "openapi-python-client")
    out = tmp_path_factory.mktemp("generated")
    spec = out / "openapi.json"
    spec.write_text(json.dumps(document))
    env = {**os.environ, "PATH": f"{generator.parent}{os.pathsep}{os.environ.get('PATH', '')}"}  # its ruff hook
    run = subprocess.run(
        [str(generator), "generate", "--path", str(spec), "--meta", "none", "--output-path", str(out / "abclient")],
        capture_output=True,
        text=True,
        env=env,
        timeout=300,
    )
    output = run.stdout + run.stderr
    assert run.returncode == 0, output
    assert "warning" not in output.lower(), output
    assert "not be generated" not in output and "unable to process" not in output.lower(), output
    return out


def test_the_generated_client_has_every_operation(document, generated_client):
    modules = {p.stem for p in (generated_client / "abclient" / "api").rglob("*.py") if p.stem != "__init__"}
    assert modules == {op["operationId"] for _, _, op in _operations(document)}


def test_the_generated_client_drives_the_server(server, generated_client, lib_name):
    script = textwrap.dedent(
        f"""
        import io, json
        import numpy as np
        from safetensors.numpy import load
        from abclient import AuthenticatedClient
        from abclient.api.libraries import create_library
        from abclient.api.assets import submit_asset
        from abclient.api.bridge import bridge
        from abclient.api.sharing import export_library
        from abclient.models import AssetSubmission, BridgeRequest, LibraryCreate, LibraryOut, SubmitResponse
        from abclient.models import BridgeResponse, B64Tensor

        client = AuthenticatedClient(base_url={server.url!r}, token={ADMIN_KEY!r})
        made = create_library.sync(client=client, body=LibraryCreate(
            name={lib_name!r}, feature_space="generated-client", dim=4, prompt_len=2, k_max=8))
        assert isinstance(made, LibraryOut), made
        for i, shift in enumerate((0.0, 2.0)):
            sent = submit_asset.sync({lib_name!r}, client=client, body=AssetSubmission(
                mean=[shift] * 4, std=[1.0] * 4, prompt=[[float(i)] * 4, [float(i)] * 4], uncertainty=0.1))
            assert isinstance(sent, SubmitResponse), sent
        answer = bridge.sync({lib_name!r}, client=client, body=BridgeRequest(mean=[1.0] * 4, std=[1.0] * 4))
        assert isinstance(answer, BridgeResponse), answer
        weights = answer.weights.to_dict()
        prompt = answer.prompt
        if isinstance(prompt, B64Tensor):
            import base64
            prompt = np.frombuffer(base64.b64decode(prompt.b64), "<f4").reshape(prompt.shape).tolist()
        raw = export_library.sync_detailed({lib_name!r}, client=client)
        assert raw.status_code == 200, raw
        tensors = load(raw.content)
        print(json.dumps({{"weights": weights, "prompt": prompt, "exported": sorted(tensors)}}))
        """
    )
    run = subprocess.run(
        [sys.executable, "-c", script],
        capture_output=True,
        text=True,
        env={**os.environ, "PYTHONPATH": str(generated_client / "abclient" / "..")},
        timeout=120,
    )
    assert run.returncode == 0, run.stdout + run.stderr
    seen = json.loads(run.stdout.strip().splitlines()[-1])
    assert len(seen["weights"]) == 2
    assert sum(seen["weights"].values()) == pytest.approx(1.0, abs=1e-5)
    assert len(seen["prompt"]) == 2 and len(seen["prompt"][0]) == 4
    assert any(name.startswith("prompt") or "prompt" in name for name in seen["exported"]), seen["exported"]
    with server.client() as admin:
        assert admin.get(f"/v1/libraries/{lib_name}").json()["size"] == 2


def test_openapi_typescript_accepts_the_document(document, tmp_path):
    npx = shutil.which("npx")
    _require_tool(npx is not None, "npx (Node.js)")
    spec = tmp_path / "openapi.json"
    spec.write_text(json.dumps(document))
    out = tmp_path / "assetbridge.d.ts"
    run = subprocess.run(
        [npx, "--yes", TYPESCRIPT_GENERATOR, str(spec), "--output", str(out)],
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "npm_config_update_notifier": "false"},
    )
    assert run.returncode == 0, run.stdout + run.stderr
    assert "error" not in run.stderr.lower(), run.stderr
    types = out.read_text()
    for name in ("Vector", "Matrix", "B64Tensor", "BridgeRequest", "submit_asset", "bridge_batch"):
        assert name in types, name

"""schemathesis hooks for tests/server/test_fuzz_api.py: valid generated requests take the shapes the document states.

JSON Schema cannot say that a tensor's length is another resource's field, that a matrix's rows are
equally long, that `mean` and `std` have one length, or that a base64 string holds exactly
prod(shape) x 4 bytes; the document says the first as the `x-assetbridge-shape` extension on each
such field (schemas/asset.py SHAPE_OF) and the rest in words. A generated client would have to
honour them, and so must a fuzzer, or every valid case it sends is refused for a rule it could not
see. This hook is that client: for a case generated as valid it reads the operation's request
schema from the served document, and reshapes each field the extension marks to the target library's
axes (GET /v1/libraries/{name}; axes of 4 where the library does not exist, which is then a 404),
keeping the generated numbers, their encoding and their sign rule. It leaves every other field as
generated, and leaves invalid (negative) cases alone. An import's body, a library file, is taken
from that library's own export: a valid file is not something a schema generates.

A generated library name is almost never one that exists, so nearly every valid case would end in a
404 before any of the logic behind it ran. Half of the valid cases (chosen by the generated name's
hash, so a seed replays them) go to one of the libraries in ASSETBRIDGE_FUZZ_LIBRARIES instead, as a
client that knows its library would send them.

Loaded by SCHEMATHESIS_HOOKS=tests.support.fuzz_hooks; ASSETBRIDGE_FUZZ_URL and ASSETBRIDGE_FUZZ_KEY
(an admin key) say where the server is.
"""

from __future__ import annotations

import base64
import hashlib
import math
import os
from datetime import UTC, datetime, timedelta
from functools import cache
from typing import Any

import httpx
import numpy as np
import schemathesis
from schemathesis.transport.serialization import Binary

from assetbridge.schemas.asset import SHAPE_OF
from assetbridge.schemas.insight import MAX_BUCKETS_EXTENSION
from assetbridge.schemas.library import SAME_SPEC
from assetbridge.schemas.tensor import FLOAT32_MAX
from assetbridge.server.routes.insight import BUCKETS

FALLBACK_AXES = {"dim": 4, "prompt_len": 2}


@cache
def _http() -> httpx.Client:
    key = os.environ["ASSETBRIDGE_FUZZ_KEY"]
    return httpx.Client(base_url=os.environ["ASSETBRIDGE_FUZZ_URL"], headers={"Authorization": f"Bearer {key}"})


@cache
def _document() -> dict[str, Any]:
    response = _http().get("/openapi.json")
    response.raise_for_status()
    return response.json()


def _library(name: str) -> dict[str, Any] | None:
    # not cached: a fuzzed request may create, change or delete the library between two cases
    response = _http().get(f"/v1/libraries/{name}")
    return response.json() if response.status_code == 200 else None


def _export(name: str) -> bytes | None:
    response = _http().get(f"/v1/libraries/{name}/export")
    return response.content if response.status_code == 200 else None


def _resolve(node: Any) -> Any:
    while isinstance(node, dict) and "$ref" in node:
        node = _document()["components"]["schemas"][node["$ref"].rsplit("/", 1)[-1]]
    return node


def _numbers(value: Any) -> list[float]:
    """The generated numbers a tensor value holds, whatever its encoding."""
    if isinstance(value, bool):
        return []
    if isinstance(value, (int, float)):
        return [float(value)]
    if isinstance(value, list):
        return [x for item in value for x in _numbers(item)]
    if isinstance(value, dict) and isinstance(value.get("b64"), str):
        raw = base64.b64decode(value["b64"] + "===", validate=False)
        return np.frombuffer(raw[: len(raw) // 4 * 4], dtype="<f4").astype(float).tolist()
    return []


def _tensor(value: Any, shape: list[int], schema: dict[str, Any]) -> Any:
    number = next(choice for choice in _resolve(schema)["anyOf"] if choice.get("type") == "array")
    while "items" in number:
        number = number["items"]
    low, high = number.get("minimum", -FLOAT32_MAX), number.get("maximum", FLOAT32_MAX)
    pool = np.asarray([x for x in _numbers(value) if math.isfinite(x)] or [0.0], dtype=np.float64)
    if low >= 0:
        pool = np.abs(pool)
    array = np.resize(np.clip(pool, low, high), math.prod(shape)).astype("<f4").reshape(shape)
    if isinstance(value, dict):
        return {"dtype": "float32", "shape": shape, "b64": base64.b64encode(array.tobytes()).decode()}
    return array.tolist()


def _fit(value: Any, schema: Any, axes: dict[str, int]) -> Any:
    if isinstance(schema, dict) and SHAPE_OF in schema:
        return _tensor(value, [axes[axis] for axis in schema[SHAPE_OF]], schema)
    schema = _resolve(schema)
    if not isinstance(schema, dict):
        return value
    if isinstance(value, dict) and "properties" in schema:
        return {key: _fit(item, schema["properties"].get(key), axes) for key, item in value.items()}
    if isinstance(value, list) and "items" in schema:
        return [_fit(item, schema["items"], axes) for item in value]
    return value


def _one_key_per_body(case: Any) -> None:
    """An Idempotency-Key names one request (its description says so): a generated key that another
    case with another body sent too becomes this body's own."""
    headers = case.headers or {}
    key = headers.get("Idempotency-Key")
    if isinstance(key, str) and key:
        body = case.body.data if isinstance(case.body, Binary) else case.body
        body = body if isinstance(body, bytes) else repr(body).encode()
        headers["Idempotency-Key"] = f"{key[:239]}-{hashlib.sha256(body).hexdigest()[:16]}"


def _fit_sources(case: Any, name: str, library: dict[str, Any], known: list[str]) -> None:
    """Keep the sources that meet the document's SAME_SPEC rule; with none left, merge one known library
    into the other (they share a shape)."""
    schema = _resolve({"$ref": "#/components/schemas/MergeRequest"})["properties"]["sources"]
    sources = case.body.get("sources")
    if not schema.get(SAME_SPEC) or not isinstance(sources, list) or len(known) < 2:
        return

    def fits(source: Any) -> bool:
        other = _library(source) if isinstance(source, str) and source != name else None
        return other is not None and all(other[k] == library[k] for k in ("feature_space", "dim", "prompt_len"))

    kept = [source for source in sources if fits(source)]
    if kept:
        case.body["sources"] = kept
    else:
        case.path_parameters["name"], case.body["sources"] = known[0], known[1:2]


def _fit_since(query: dict[str, Any], path: str, method: str) -> None:
    """Move `since` as late as the document's MAX_BUCKETS_EXTENSION requires, if it parses at all."""
    parameters = _document()["paths"][path][method.lower()]["parameters"]
    since = next(p for p in parameters if p["name"] == "since")
    limit = next((c[MAX_BUCKETS_EXTENSION] for c in [since["schema"], *since["schema"].get("anyOf", [])]
                  if MAX_BUCKETS_EXTENSION in c), None)  # fmt: skip
    try:
        moment = datetime.fromisoformat(query["since"])
    except ValueError:
        return
    moment = moment if moment.tzinfo else moment.replace(tzinfo=UTC)
    width = timedelta(seconds=BUCKETS.get(query.get("interval", "hour"), 3600))
    earliest = datetime.now(UTC) - width * (limit - 2) if limit else None
    if earliest is not None and moment < earliest:
        query["since"] = earliest.isoformat()


@schemathesis.hook
def map_case(context: Any, case: Any) -> Any:
    meta = case.meta
    if meta is not None and meta.generation.mode.is_negative:
        return case
    _fit_case(case)
    _one_key_per_body(case)  # last: over the body as it will be sent
    return case


def _fit_case(case: Any) -> None:
    name = (case.path_parameters or {}).get("name")
    known = os.environ.get("ASSETBRIDGE_FUZZ_LIBRARIES", "").split(",")
    if isinstance(name, str) and known[0] and hashlib.sha256(name.encode()).digest()[0] % 2 == 0:
        name = case.path_parameters["name"] = known[hashlib.sha256(name.encode()).digest()[1] % len(known)]
    library = _library(name) if isinstance(name, str) else None
    if case.path.endswith("/import"):
        # a valid file, to a library that may not exist: that answer is the 404
        exported = next((f for f in map(_export, [name] * (library is not None) + known) if f is not None), None)
        if exported is not None:
            case.body = type(case.body)(exported) if isinstance(case.body, Binary) else exported
        return
    if case.path.endswith("/activity") and case.query and isinstance(case.query.get("since"), str):
        _fit_since(case.query, case.path, case.method)
    if case.path.endswith("/merge") and library is not None and isinstance(case.body, dict):
        _fit_sources(case, name, library, known)
    operation = _document()["paths"].get(case.path, {}).get(case.method.lower(), {})
    schema = operation.get("requestBody", {}).get("content", {}).get("application/json", {}).get("schema")
    if schema is not None and isinstance(case.body, (dict, list)):
        axes = {axis: library[axis] for axis in FALLBACK_AXES} if library is not None else FALLBACK_AXES
        case.body = _fit(case.body, schema, axes)


@schemathesis.hook
def before_add_examples(context: Any, examples: list[Any]) -> None:
    """The examples phase's cases, made from the document's examples, take the same route."""
    examples[:] = [map_case(context, case) for case in examples]

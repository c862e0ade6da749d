"""The OpenAPI document's examples: one small library and requests that fit it.

Every example here is a request the server accepts once the libraries in EXAMPLE_LIBRARIES exist
(tests/schemas/test_examples.py holds each to its model and the library's shape, and the API fuzz
test creates them, so schemathesis's examples phase sends these and expects them served). The values
are made up: four channels, a prompt of two tokens.
"""

from __future__ import annotations

from typing import Any

EXAMPLE_LIBRARY = "example"
EXAMPLE_SOURCE = "example-b"  # a second library of the same shape, for merge
_SPEC: dict[str, Any] = {"feature_space": "duet-vit-b16@1", "dim": 4, "prompt_len": 2}
EXAMPLE_LIBRARIES: dict[str, dict[str, Any]] = {
    name: {"name": name, **_SPEC} for name in (EXAMPLE_LIBRARY, EXAMPLE_SOURCE)
}

MOMENTS: dict[str, Any] = {"mean": [0.12, -0.5, 0.33, 1.0], "std": [0.9, 1.1, 0.75, 1.3]}
ASSET: dict[str, Any] = {
    "prompt": [[0.01, -0.02, 0.03, 0.0], [0.1, 0.0, -0.1, 0.05]],
    **MOMENTS,
    "uncertainty": 0.42,
    "agent_id": "robot-7",
}
BRIDGE: dict[str, Any] = {**MOMENTS, "weights": "support"}
BRIDGES: dict[str, Any] = {"targets": [MOMENTS, {"mean": [0.0, 0.0, 0.5, 0.8], "std": [1.0, 1.0, 1.0, 1.0]}]}
SOURCE_STATS: dict[str, Any] = {"layers": [MOMENTS]}
LIBRARY_CREATE: dict[str, Any] = {**EXAMPLE_LIBRARIES[EXAMPLE_LIBRARY], "k_max": 32}
LIBRARY_UPDATE: dict[str, Any] = {"tau": 0.6}
MERGE: dict[str, Any] = {"sources": [EXAMPLE_SOURCE]}
KEY_CREATE: dict[str, Any] = {"role": "agent", "libraries": [EXAMPLE_LIBRARY]}

"""The OpenAPI document's examples are requests the server takes, and its extensions say what JSON Schema cannot.

The examples (assetbridge.schemas.examples) fit their models and the example library's shape; the
live fuzz test (tests/server/test_fuzz_api.py) sends them to a server holding those libraries and
fails on any that is refused.
"""

from __future__ import annotations

import pytest

from assetbridge.core import LibrarySpec
from assetbridge.schemas import (
    AssetSubmission,
    BridgeBatchRequest,
    BridgeRequest,
    LibraryCreate,
    LibraryOut,
    LibraryUpdate,
    MergeRequest,
    Moments,
    SourceStats,
)
from assetbridge.schemas.asset import SHAPE_OF
from assetbridge.schemas.examples import EXAMPLE_LIBRARIES, EXAMPLE_LIBRARY
from assetbridge.schemas.keys import KeyCreate
from assetbridge.schemas.tensor import MAX_VALUE

REQUESTS = [AssetSubmission, BridgeRequest, BridgeBatchRequest, SourceStats, Moments, LibraryCreate, LibraryUpdate,
            MergeRequest, KeyCreate]  # fmt: skip
SPEC = LibrarySpec.from_mapping(LibraryCreate.model_validate(EXAMPLE_LIBRARIES[EXAMPLE_LIBRARY]))


@pytest.mark.parametrize("model", REQUESTS, ids=lambda m: m.__name__)
def test_every_request_model_documents_one_example_it_accepts(model):
    examples = model.model_json_schema()["examples"]
    assert len(examples) == 1
    parsed = model.model_validate(examples[0])
    if hasattr(parsed, "check_spec"):
        parsed.check_spec(SPEC)  # raises SpecMismatch if the example does not fit the example library


def test_the_example_libraries_are_two_of_one_shape_so_one_merges_into_the_other():
    first, second = (LibraryCreate.model_validate(b).to_spec() for b in EXAMPLE_LIBRARIES.values())
    assert first.mismatch(second) is None and len(EXAMPLE_LIBRARIES) == 2
    assert MergeRequest.model_json_schema()["examples"][0]["sources"] != [EXAMPLE_LIBRARY]


def _shaped_fields(schema: dict, found: list) -> list:
    if isinstance(schema, dict):
        if SHAPE_OF in schema:
            found.append(schema[SHAPE_OF])
        for value in schema.values():
            _shaped_fields(value, found)
    elif isinstance(schema, list):
        for value in schema:
            _shaped_fields(value, found)
    return found


def test_every_request_tensor_says_which_library_fields_give_its_shape_and_the_bound_on_its_values():
    axes = _shaped_fields(AssetSubmission.model_json_schema(), [])
    assert sorted(map(tuple, axes)) == [("dim",), ("dim",), ("prompt_len", "dim")]
    assert {a for shape in axes for a in shape} <= set(LibraryOut.model_fields)
    defs = AssetSubmission.model_json_schema()["$defs"]
    for name, low in (("InputVector", -MAX_VALUE), ("InputScale", 0.0), ("InputMatrix", -MAX_VALUE)):
        number = defs[name]["anyOf"][0]
        while "items" in number:
            number = number["items"]
        assert (number["minimum"], number["maximum"]) == (low, MAX_VALUE), name
    assert _shaped_fields(BridgeBatchRequest.model_json_schema(), []) == [["dim"], ["dim"]]

"""The wire contract: tensor encodings and the validation that refuses bad input, naming the field."""

from __future__ import annotations

import base64
import dataclasses
import unicodedata

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from pydantic import ValidationError

from assetbridge.core import Bridge, Library, LibrarySpec
from assetbridge.schemas import (
    AssetSubmission,
    BridgeRequest,
    BridgeResponse,
    LibraryCreate,
    LibraryUpdate,
    Matrix,
    SourceStats,
    SpecMismatch,
    Vector,
)


def b64(array, dtype="float32"):
    array = np.asarray(array, dtype=dtype)
    return {
        "dtype": dtype,
        "shape": list(array.shape),
        "b64": base64.b64encode(array.astype(array.dtype.newbyteorder("<")).tobytes()).decode(),
    }


def error_locs(exc: ValidationError):
    return [tuple(e["loc"]) for e in exc.errors()]


finite32 = st.floats(allow_nan=False, allow_infinity=False, width=32)


@given(arrays(np.float32, st.tuples(st.integers(1, 5), st.integers(1, 7)), elements=finite32))
def test_matrix_round_trips_bit_for_bit_in_both_encodings(array):
    for encoding in ("list", "b64"):
        wire = Matrix(array, encoding).encode()
        back = Matrix.decode(wire)
        assert back.encoding == encoding
        np.testing.assert_array_equal(back.array, array)


def test_float64_payloads_are_accepted_and_stored_as_float32():
    v = Vector.decode(b64([1.5, 2.5], "float64"))
    assert v.array.dtype == np.float32 and v.array.tolist() == [1.5, 2.5]


def test_torch_like_and_numpy_inputs_are_accepted():
    assert Vector(np.arange(3)).array.dtype == np.float32
    assert Vector.decode(np.ones(3)).shape == (3,)


@pytest.mark.parametrize(
    "value, message",
    [
        ([1.0, float("nan")], "NaN or Inf"),
        ([1.0, float("inf")], "NaN or Inf"),
        ([1e39], "NaN or Inf"),  # overflows float32
        ([[1.0], [2.0, 3.0]], "ragged"),
        (["1.0"], "numbers only"),
        ([True, False], "numbers only"),
        ([[1.0]], "1-D"),
        ("abc", "JSON list"),
        ({"dtype": "int8", "shape": [2], "b64": "AAA="}, "unknown dtype"),
        ({"dtype": "float32", "shape": [2], "b64": "@@@"}, "not valid base64"),
        ({"dtype": "float32", "shape": [3], "b64": b64([1.0, 2.0])["b64"]}, "needs 12"),
        ({"dtype": "float32", "shape": [-1], "b64": ""}, "non-negative"),
        ({"dtype": "float32", "shape": [1 << 30], "b64": ""}, "exceeds the limit"),
        ({"dtype": "float32", "shape": [1], "b64": "AAAAAA==", "extra": 1}, "exactly the keys"),
        (b64([np.nan]), "NaN or Inf"),
        ([1.0, -2e8], "magnitude above 1e+08"),  # finite, but a distance over it overflows float32
        (b64([3e38]), "magnitude above 1e+08"),
    ],
)
def test_bad_tensors_are_refused_naming_the_field(value, message):
    with pytest.raises(ValidationError) as info:
        BridgeRequest.model_validate({"mean": value, "std": [1.0]})
    assert ("mean",) in error_locs(info.value)
    assert message in str(info.value)


def test_answers_carry_any_finite_float32_so_a_client_reads_what_an_older_server_stored():
    assert Vector.decode([3e38]).shape == (1,) and Matrix.decode([[-3e38]]).shape == (1, 1)


def test_std_must_match_mean_and_be_non_negative():
    with pytest.raises(ValidationError) as info:
        BridgeRequest.model_validate({"mean": [0.0, 1.0], "std": [1.0]})
    assert error_locs(info.value) == [("std",)]
    with pytest.raises(ValidationError) as info:
        BridgeRequest.model_validate({"mean": [0.0, 1.0], "std": [1.0, -0.1]})
    assert error_locs(info.value) == [("std",)] and "std must be >= 0" in str(info.value)


def test_negative_or_non_finite_uncertainty_is_refused():
    base = {"prompt": [[0.0, 0.0]], "mean": [0.0, 0.0], "std": [1.0, 1.0]}
    for u in (-0.1, float("nan"), float("inf")):
        with pytest.raises(ValidationError) as info:
            AssetSubmission.model_validate({**base, "uncertainty": u})
        assert error_locs(info.value) == [("uncertainty",)]


EXPLICIT_BIDI = {"LRE", "RLE", "PDF", "LRO", "RLO", "LRI", "RLI", "FSI", "PDI"}
# Unicode's Cc, then its Bidi_Control (PropList.txt): the explicit embeddings, overrides and isolates, which
# unicodedata knows by their bidirectional class, and the three marks
BIDI = sorted(
    {chr(c) for c in range(0x110000) if unicodedata.bidirectional(chr(c)) in EXPLICIT_BIDI}
    | {"\u061c", "\u200e", "\u200f"}
)
CONTROL = [chr(c) for c in (*range(0x20), *range(0x7F, 0xA0))] + BIDI


@given(
    st.text(st.characters(exclude_categories=["Cc", "Cs"], exclude_characters=BIDI), min_size=1, max_size=128),
    st.sampled_from(CONTROL),
    st.data(),
)
def test_names_take_any_printable_text_and_refuse_every_control_character(name, control, data):
    """Control characters and the bidirectional formatting ones, which reorder a name as it is shown."""
    base = {"prompt": [[0.0, 0.0]], "mean": [0.0, 0.0], "std": [1.0, 1.0], "uncertainty": 0.5}
    assert AssetSubmission.model_validate({**base, "agent_id": name}).agent_id == name
    assert (
        LibraryCreate.model_validate({"name": "n", "feature_space": name, "dim": 2, "prompt_len": 1}).feature_space
        == name
    )
    at = data.draw(st.integers(0, len(name) - 1))
    bad = name[:at] + control + name[at + 1 :]
    with pytest.raises(ValidationError) as info:
        AssetSubmission.model_validate({**base, "agent_id": bad})
    assert error_locs(info.value) == [("agent_id",)]
    assert f"U+{ord(control):04X}" in str(info.value) and f"at position {bad.index(control)}" in str(info.value)
    with pytest.raises(ValidationError) as info:
        LibraryCreate.model_validate({"name": "n", "feature_space": bad, "dim": 2, "prompt_len": 1})
    assert error_locs(info.value) == [("feature_space",)]
    with pytest.raises(ValidationError, match="at most 128 characters"):  # the length rule's own message first
        AssetSubmission.model_validate({**base, "agent_id": name + "x" * 128})


def test_the_documented_pattern_of_names_is_the_rule_the_server_checks():
    """The OpenAPI document states the rule as a pattern; it accepts exactly the characters the validator does."""
    import re

    from assetbridge.schemas.library import first_control

    for schema in (
        LibraryCreate.model_json_schema()["properties"]["feature_space"],
        AssetSubmission.model_json_schema()["properties"]["agent_id"]["anyOf"][0],
    ):
        pattern = re.compile(schema["pattern"])
        every = [chr(c) for c in range(0x110000) if not 0xD800 <= c < 0xE000]
        assert [ch for ch in every if (pattern.fullmatch(ch) is None) != (first_control(ch) is not None)] == []
        assert len([ch for ch in every if pattern.fullmatch(ch) is None]) == len(CONTROL) == 65 + 12


def test_submission_is_checked_against_the_library_spec():
    spec = LibrarySpec(dim=2, prompt_len=3)
    good = AssetSubmission.model_validate(
        {"prompt": np.zeros((3, 2)).tolist(), "mean": [0, 0], "std": [1, 1], "uncertainty": 0.5}
    )
    good.check_spec(spec)
    wrong_prompt = good.model_copy(update={"prompt": Matrix(np.zeros((2, 2)))})
    with pytest.raises(SpecMismatch) as info:
        wrong_prompt.check_spec(spec)
    assert info.value.loc == ("body", "prompt") and "[3, 2]" in info.value.msg
    wrong_width = AssetSubmission.model_validate(
        {"prompt": np.zeros((3, 2)).tolist(), "mean": [0, 0, 0], "std": [1, 1, 1], "uncertainty": 0.5}
    )
    with pytest.raises(SpecMismatch) as info:
        wrong_width.check_spec(spec)
    assert info.value.loc == ("body", "mean")


def test_source_stats_name_the_bad_layer():
    spec = LibrarySpec(dim=2, prompt_len=1)
    stats = SourceStats.model_validate({"layers": [{"mean": [0, 0], "std": [1, 1]}, {"mean": [0], "std": [1]}]})
    with pytest.raises(SpecMismatch) as info:
        stats.check_spec(spec)
    assert info.value.loc == ("body", "layers", 1, "mean")


@pytest.mark.parametrize(
    "body, field",
    [
        ({"name": "a/b"}, "name"),
        ({"name": "x" * 65}, "name"),
        ({"name": ""}, "name"),
        ({"dim": 0}, "dim"),
        ({"prompt_len": -1}, "prompt_len"),
        ({"k_max": 0}, "k_max"),
        ({"lam": -1}, "lam"),
        ({"tau": 1.5}, "tau"),
        ({"merge_rule": "mean"}, "merge_rule"),
        ({"colour": "red"}, "colour"),
    ],
)
def test_library_creation_refuses_bad_fields_by_name(body, field):
    good = {"name": "lib-1.a_b", "feature_space": "duet@abc", "dim": 8, "prompt_len": 4}
    with pytest.raises(ValidationError) as info:
        LibraryCreate.model_validate({**good, **body})
    assert (field,) in error_locs(info.value)


def test_library_creation_defaults_follow_the_spec():
    lib = LibraryCreate.model_validate({"name": "x", "feature_space": "f", "dim": 768, "prompt_len": 4})
    assert (lib.k_max, lib.lam, lib.tau, lib.merge_rule) == (32, 0.4, 0.7, "paper")


def test_library_update_needs_a_change_and_no_nulls():
    with pytest.raises(ValidationError):
        LibraryUpdate.model_validate({})
    with pytest.raises(ValidationError):
        LibraryUpdate.model_validate({"k_max": None})
    assert LibraryUpdate.model_validate({"tau": 0.5}).tau == 0.5


@pytest.mark.parametrize("encoding", ["list", "b64"])
def test_bridge_response_answers_in_the_request_encoding(encoding):
    lib = Library(LibrarySpec(dim=3, prompt_len=2))
    lib.submit(np.ones((2, 3)), np.r_[np.zeros(3), np.ones(3)], 0.1)
    request = BridgeRequest.model_validate({"mean": Vector(np.zeros(3)).encode(encoding), "std": [1.0, 1.0, 1.0]})
    assert request.answer_encoding == encoding
    body = BridgeResponse.from_bridge(lib.bridge(request.stats()), request.answer_encoding).model_dump(mode="json")
    assert body["empty"] is False and list(body["weights"].values()) == [1.0]
    assert isinstance(body["prompt"], list) == (encoding == "list")
    assert Matrix.decode(body["prompt"]).array.tolist() == [[1.0] * 3] * 2


def test_empty_bridge_response_says_so():
    lib = Library(LibrarySpec(dim=3, prompt_len=2))
    body = BridgeResponse.from_bridge(lib.bridge(np.zeros(6)), "b64").model_dump(mode="json")
    assert body["empty"] is True and body["prompt"] is None and body["weights"] == {}


json_values = st.recursive(
    st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=8),
    lambda children: st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=6), children, max_size=4),
    max_leaves=20,
)
b64_objects = st.fixed_dictionaries(
    {
        "dtype": st.sampled_from(["float32", "float64", "int8", "", "FLOAT32"]) | json_values,
        "shape": st.lists(st.integers(-2, 1 << 40), max_size=3) | json_values,
        "b64": st.binary(max_size=64).map(lambda b: base64.b64encode(b).decode()) | st.text(max_size=12) | json_values,
    }
)


@given(json_values | b64_objects)
def test_the_tensor_decoder_answers_a_tensor_or_a_value_error(value):
    for cls in (Vector, Matrix):
        try:
            tensor = cls.decode(value)
        except ValueError:
            continue
        assert tensor.array.dtype == np.float32 and np.all(np.isfinite(tensor.array)) and tensor.array.ndim == cls.ndim


@given(json_values | b64_objects)
def test_a_request_with_any_tensor_value_is_valid_or_a_validation_error(value):
    try:
        BridgeRequest.model_validate({"mean": value, "std": value})
    except ValidationError:
        pass


def test_the_wire_bridge_carries_every_field_of_core_bridge_and_nothing_else():
    """One answer type: BridgeResponse is core.Bridge with stats split into mean and std, the
    version named library_version and `empty` spelt out; served_by and network_s are the receiver's."""
    core_fields = {f.name for f in dataclasses.fields(Bridge)} | {"empty"}
    renamed = {"stats": {"mean", "std"}, "version": {"library_version"}, "served_by": set(), "network_s": set()}
    expected = set().union(*(renamed.get(name, {name}) for name in core_fields))
    assert set(BridgeResponse.model_fields) == expected


@pytest.mark.parametrize("encoding", ["b64", "list"])
def test_a_bridge_survives_the_wire_round_trip(encoding):
    lib = Library(LibrarySpec(dim=3, prompt_len=2, k_max=4))
    rng = np.random.default_rng(0)
    for _ in range(3):
        lib.submit(rng.normal(size=(2, 3)), np.r_[rng.normal(size=3), rng.uniform(0.5, 1, size=3)], 0.3)
    sent = lib.bridge(np.r_[np.zeros(3), np.ones(3)])
    received = BridgeResponse.model_validate_json(
        BridgeResponse.from_bridge(sent, encoding).model_dump_json()
    ).to_bridge()
    assert received.weights == sent.weights and received.version == sent.version
    assert np.array_equal(received.prompt, sent.prompt) and np.array_equal(received.stats, sent.stats)
    assert (received.residual, received.objective, received.served_by) == (sent.residual, sent.objective, "remote")
    empty = BridgeResponse.from_bridge(Library(LibrarySpec(dim=3, prompt_len=2)).bridge(np.ones(6)), encoding)
    assert empty.to_bridge() == Bridge.nothing(0)

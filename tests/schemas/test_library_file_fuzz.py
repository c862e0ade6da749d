"""The library file decoder refuses every malformed file with LibraryFileError, and only that."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from safetensors.numpy import save

from assetbridge.core import Library, LibrarySpec
from assetbridge.schemas.library_file import LibraryFile, LibraryFileError


def good_file() -> bytes:
    lib = Library(LibrarySpec(dim=4, prompt_len=2, k_max=4, feature_space="f"))
    rng = np.random.default_rng(0)
    for _ in range(3):
        lib.submit(rng.normal(size=(2, 4)), np.r_[rng.normal(size=4), np.ones(4)], 0.5)
    return LibraryFile.from_library(lib).encode()


GOOD = good_file()


def split(data: bytes) -> tuple[dict, bytes]:
    (n,) = struct.unpack("<Q", data[:8])
    return json.loads(data[8 : 8 + n]), data[8 + n :]


def join(header: dict, body: bytes) -> bytes:
    raw = json.dumps(header).encode()
    return struct.pack("<Q", len(raw)) + raw + body


def decode_refuses(data: bytes) -> None:
    try:
        LibraryFile.decode(data)
    except LibraryFileError:
        return
    raise AssertionError("a malformed file was accepted")


@settings(max_examples=300)
@given(st.integers(0, len(GOOD) - 1))
def test_every_truncation_is_refused(cut):
    decode_refuses(GOOD[:cut])


@settings(max_examples=300)
@given(st.integers(8, len(GOOD) - 1), st.integers(1, 255))
def test_every_flipped_byte_is_refused(position, mask):
    data = bytearray(GOOD)
    data[position] ^= mask
    decode_refuses(bytes(data))


@given(st.binary(max_size=4096))
def test_random_bytes_are_refused(data):
    decode_refuses(data)


@pytest.mark.parametrize("length", [0, 1 << 24, (1 << 64) - 1])
def test_header_lengths_that_lie_are_refused(length):
    decode_refuses(struct.pack("<Q", length) + GOOD[8:])


@given(
    st.sampled_from(["prompts", "stats", "uncertainty", "counts"]),
    st.sampled_from(["F16", "I32", "U8", "BOOL", "F64", "I64"]),
)
def test_wrong_dtypes_are_refused(name, dtype):
    header, body = split(GOOD)
    if header[name]["dtype"] == dtype:
        return
    header[name]["dtype"] = dtype
    decode_refuses(join(header, body))


@given(
    st.sampled_from(["prompts", "stats", "uncertainty", "counts"]), st.lists(st.integers(0, 9), min_size=1, max_size=3)
)
def test_shape_lies_are_refused(name, shape):
    header, body = split(GOOD)
    if header[name]["shape"] == shape:
        return
    header[name]["shape"] = shape
    decode_refuses(join(header, body))


def test_duplicate_tensor_names_are_refused():
    header, body = split(GOOD)
    raw = json.dumps(header)
    duplicated = raw.replace('"counts":', '"counts": ' + json.dumps(header["counts"]) + ', "counts":', 1)
    data = struct.pack("<Q", len(duplicated)) + duplicated.encode() + body
    decode_refuses(data)


def test_extra_and_missing_tensors_are_refused():
    f = LibraryFile.decode(GOOD)
    tensors = {"prompts": f.prompts, "stats": f.stats, "uncertainty": f.uncertainty, "counts": f.counts}
    decode_refuses(save({**tensors, "weights": np.zeros(2, np.float32)}))
    decode_refuses(save({k: v for k, v in tensors.items() if k != "counts"}))


def test_the_good_file_round_trips():
    f = LibraryFile.decode(GOOD)
    assert f.size == 3 and f.spec.dim == 4 and f.counts.tolist() == [1, 1, 1]


def test_an_agent_id_holding_nul_is_refused():
    """A file the server could not store on PostgreSQL (its text holds no U+0000), though written
    and checksummed correctly, is refused on decoding, like a submission naming such an agent."""
    lib = Library(LibrarySpec(dim=4, prompt_len=2, k_max=4, feature_space="f"))
    lib.submit(np.zeros((2, 4)), np.r_[np.zeros(4), np.ones(4)], 0.5, agent_id="robot\x00one")
    with pytest.raises(LibraryFileError, match="NUL"):
        LibraryFile.decode(LibraryFile.from_library(lib).encode())


def test_values_beyond_the_wire_bound_are_refused_as_a_submission_would_be():
    """A file is a second door into a library: 3e38 is finite, but the first distance over it is Inf."""
    lib = Library(LibrarySpec(dim=4, prompt_len=2, k_max=4, feature_space="f"))
    lib.submit(np.full((2, 4), 3e38), np.r_[np.zeros(4), np.ones(4)], 0.5)
    with pytest.raises(LibraryFileError, match="magnitude above"):
        LibraryFile.decode(LibraryFile.from_library(lib).encode())


def test_a_source_action_prior_round_trips_bit_for_bit_and_a_bad_one_is_refused():
    f = LibraryFile.decode(GOOD)
    assert f.source_actions is None and "source_actions" not in split(GOOD)[0]  # none: a file older readers read
    prior = np.array([0.3, 0.09, 0.61])
    f.source_actions = prior
    again = LibraryFile.decode(f.encode())
    assert again.source_actions is not None and np.array_equal(again.source_actions, prior)
    assert np.array_equal(again.to_library().source_actions, prior / prior.sum())
    for bad in (np.array([0.5, 0.0, 0.5]), np.array([0.5, 0.6]), np.array([1.0]), np.full((2, 2), 0.25)):
        f.source_actions = bad  # encode() writes what it is given, with a valid checksum: decode must judge it
        with pytest.raises(LibraryFileError, match="source_actions"):
            LibraryFile.decode(f.encode())

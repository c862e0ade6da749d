"""Export, import and merge: bit-for-bit round trips, refused files change nothing."""

from __future__ import annotations

import json
import struct

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from safetensors.numpy import save

from assetbridge.schemas.library_file import LibraryFile
from tests.support.bodies import DIM, LEN, asset_body, make_library
from tests.support.scale import scaled


def snapshot(client, name):
    lib = client.get(f"/v1/libraries/{name}").json()
    items = client.get(f"/v1/libraries/{name}/assets", params={"include": "tensors"}).json()["items"]
    return (
        lib["version"],
        lib["size"],
        [(a["count"], a["prompt"]["b64"], a["mean"]["b64"], a["std"]["b64"], a["uncertainty"]) for a in items],
    )


@pytest.fixture
def filled(admin, library, rng):
    for i in range(4):
        admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng, agent_id=f"r{i}"))
    layers = [{"mean": rng.normal(size=8).tolist(), "std": rng.uniform(0.5, 1, size=8).tolist()} for _ in range(3)]
    admin.put(f"/v1/libraries/{library}/source-stats", json={"layers": layers, "actions": [0.25, 0.25, 0.5]})
    return library


def test_export_then_import_into_an_empty_library_is_bit_for_bit(admin, filled, lib_name):
    r = admin.get(f"/v1/libraries/{filled}/export")
    assert r.status_code == 200 and r.headers["content-type"] == "application/octet-stream"
    target = lib_name + "-copy"
    make_library(admin, target, k_max=4)
    result = admin.post(f"/v1/libraries/{target}/import", content=r.content)
    assert result.status_code == 200, result.text
    assert result.json()["added"] == 4 and result.json()["merged"] == 0
    src, dst = snapshot(admin, filled)[2], snapshot(admin, target)[2]
    assert sorted(src) == sorted(dst)
    a, b = (admin.get(f"/v1/libraries/{n}/source-stats").json() for n in (filled, target))
    assert a["layers"] == b["layers"] and a["actions"] == b["actions"]


def test_exported_file_holds_the_spec_tensors(admin, filled):
    data = admin.get(f"/v1/libraries/{filled}/export").content
    f = LibraryFile.decode(data)
    assert f.prompts.shape == (4, 2, 8) and f.stats.shape == (4, 16) and f.source_stats.shape == (3, 16)
    assert f.counts.tolist() == [1, 1, 1, 1] and f.agent_ids == ["r0", "r1", "r2", "r3"]
    assert f.source_actions is not None and f.source_actions.tolist() == [0.25, 0.25, 0.5]
    assert f.provenance["library"] == filled


def test_import_into_a_full_library_merges_under_its_budget(admin, filled, lib_name, rng):
    target = lib_name + "-small"
    make_library(admin, target, k_max=2)
    result = admin.post(
        f"/v1/libraries/{target}/import", content=admin.get(f"/v1/libraries/{filled}/export").content
    ).json()
    assert result == {"added": 2, "merged": 2, "library_version": result["library_version"]}
    lib = admin.get(f"/v1/libraries/{target}").json()
    assert lib["size"] == 2 and lib["submissions"] == 4


def tampered_files(data: bytes):
    yield "truncated", data[: len(data) // 2]
    yield "empty", b""
    yield "garbage", b"\x00" * 64
    flipped = bytearray(data)
    flipped[-5] ^= 0xFF
    yield "bit flip in a tensor", bytes(flipped)
    (n,) = struct.unpack("<Q", data[:8])
    header = json.loads(data[8 : 8 + n])
    header["__metadata__"]["spec"] = header["__metadata__"]["spec"].replace('"k_max": 4', '"k_max": 5')
    raw = json.dumps(header).encode()
    yield "metadata edit", struct.pack("<Q", len(raw)) + raw + data[8 + n :]
    yield "huge header length", struct.pack("<Q", 1 << 40) + data[8:]
    yield "pickle", b"\x80\x04\x95" + b"cos\nsystem\n" + b"." * 32
    yield "foreign safetensors", save({"weights": np.zeros((2, 2), np.float32)})


def test_tampered_or_foreign_files_are_refused_and_change_nothing(admin, filled, lib_name):
    data = admin.get(f"/v1/libraries/{filled}/export").content
    target = lib_name + "-t"
    make_library(admin, target, k_max=4)
    before = snapshot(admin, target)
    for label, bad in tampered_files(data):
        r = admin.post(f"/v1/libraries/{target}/import", content=bad)
        assert r.status_code == 422, (label, r.text)
        assert snapshot(admin, target) == before, label


def test_a_file_naming_an_agent_with_nul_is_refused_and_changes_nothing(admin, lib_name):
    """Written and checksummed correctly, but PostgreSQL's text cannot hold U+0000: 422 on every store."""
    from assetbridge.core import Library, LibrarySpec

    make_library(admin, lib_name)
    lib = Library(LibrarySpec(dim=DIM, prompt_len=LEN, feature_space="test@1"))
    lib.submit(np.zeros((LEN, DIM)), np.r_[np.zeros(DIM), np.ones(DIM)], 0.5, agent_id="robot\x00one")
    before = snapshot(admin, lib_name)
    r = admin.post(f"/v1/libraries/{lib_name}/import", content=LibraryFile.from_library(lib).encode())
    assert r.status_code == 422 and "NUL" in r.text, r.text
    assert snapshot(admin, lib_name) == before


def test_file_of_another_feature_space_is_refused(admin, filled, lib_name):
    data = admin.get(f"/v1/libraries/{filled}/export").content
    other = lib_name + "-other"
    admin.post("/v1/libraries", json={"name": other, "feature_space": "hamt@2", "dim": 8, "prompt_len": 2})
    r = admin.post(f"/v1/libraries/{other}/import", content=data)
    assert r.status_code == 422 and "feature_space" in r.json()["detail"][0]["msg"]
    wide = lib_name + "-wide"
    make_library(admin, wide, dim=16)
    assert admin.post(f"/v1/libraries/{wide}/import", content=data).status_code == 422


def test_merge_aggregates_sources_under_the_target_budget(admin, lib_name, rng):
    a, b, target = lib_name + "-a", lib_name + "-b", lib_name + "-m"
    for name in (a, b):
        make_library(admin, name, k_max=8)
        for _ in range(3):
            admin.post(f"/v1/libraries/{name}/assets", json=asset_body(rng))
    make_library(admin, target, k_max=4)
    result = admin.post(f"/v1/libraries/{target}/merge", json={"sources": [a, b]})
    assert result.status_code == 200, result.text
    assert result.json()["added"] == 4 and result.json()["merged"] == 2
    lib = admin.get(f"/v1/libraries/{target}").json()
    assert lib["size"] == 4 and lib["submissions"] == 6
    assert admin.get(f"/v1/libraries/{a}").json()["size"] == 3  # sources untouched
    assert admin.post(f"/v1/libraries/{target}/merge", json={"sources": ["nope"]}).status_code == 404
    assert admin.post(f"/v1/libraries/{target}/merge", json={"sources": [target]}).status_code == 422
    assert admin.post(f"/v1/libraries/{target}/merge", json={"sources": []}).status_code == 422


def test_events_record_what_changed_and_who(admin, library, rng, server):
    admin.post(f"/v1/libraries/{library}/assets", json=asset_body(rng))
    admin.patch(f"/v1/libraries/{library}", json={"tau": 0.6})
    events = admin.get(f"/v1/libraries/{library}/events").json()["items"]
    assert [e["kind"] for e in events] == ["library_created", "asset_added", "library_updated"]
    assert {e["actor"] for e in events} == {"env-admin"}
    assert events[1]["detail"]["size"] == 1


@settings(max_examples=scaled(30, 300), suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data())
def test_mutated_exports_posted_to_import_are_422_and_change_nothing(admin, filled, data):
    """A real export, truncated, with bytes flipped, or replaced by noise, sent through the live route."""
    original = admin.get(f"/v1/libraries/{filled}/export").content
    # positions are drawn from a fixed range and taken modulo the length: the export's length varies
    # a little between calls (its header), and a strategy whose bounds follow it is flaky to Hypothesis
    anywhere = st.integers(0, 2**31)
    kind = data.draw(st.sampled_from(["truncate", "flip", "noise"]))
    if kind == "truncate":
        body = original[: data.draw(anywhere) % len(original)]
    elif kind == "flip":
        position = 8 + data.draw(anywhere) % (len(original) - 8)
        mutated = bytearray(original)
        mutated[position] ^= data.draw(st.integers(1, 255))
        body = bytes(mutated)
    else:
        body = data.draw(st.binary(max_size=4096))
    before = snapshot(admin, filled)
    r = admin.post(f"/v1/libraries/{filled}/import", content=body, headers={"Content-Type": "application/octet-stream"})
    assert r.status_code == 422, (kind, r.status_code, r.text[:300])
    assert snapshot(admin, filled) == before


def test_an_import_applies_once_a_retry_replays_and_a_second_copy_needs_force(admin, filled, lib_name):
    data = admin.get(f"/v1/libraries/{filled}/export").content
    target = lib_name + "-once"
    make_library(admin, target, k_max=16)
    first = admin.post(f"/v1/libraries/{target}/import", content=data, headers={"Idempotency-Key": "copy-1"})
    assert first.status_code == 200 and first.json()["added"] == 4
    before = snapshot(admin, target)
    # a retry of the same request (lost answer): the first answer again, nothing applied
    again = admin.post(f"/v1/libraries/{target}/import", content=data, headers={"Idempotency-Key": "copy-1"})
    assert again.status_code == 200 and again.json() == first.json() and again.headers["Idempotent-Replay"] == "true"
    assert snapshot(admin, target) == before
    # the same key with another file: 422 naming the header, nothing applied
    other = admin.get(f"/v1/libraries/{target}/export").content
    clash = admin.post(f"/v1/libraries/{target}/import", content=other, headers={"Idempotency-Key": "copy-1"})
    assert clash.status_code == 422 and clash.json()["detail"][0]["loc"] == ["header", "Idempotency-Key"]
    # the same file again without a key (or with a new one): 409, nothing applied
    for headers in ({}, {"Idempotency-Key": "copy-2"}):
        dup = admin.post(f"/v1/libraries/{target}/import", content=data, headers=headers)
        assert dup.status_code == 409 and "force=true" in dup.json()["detail"], dup.text
    assert snapshot(admin, target) == before
    lib = admin.get(f"/v1/libraries/{target}").json()
    assert lib["size"] == 4 and lib["submissions"] == 4
    # force: imported again, on purpose
    forced = admin.post(f"/v1/libraries/{target}/import", params={"force": "true"}, content=data)
    assert forced.status_code == 200 and admin.get(f"/v1/libraries/{target}").json()["submissions"] == 8


def test_imports_are_recorded_with_their_origin_and_exports_carry_the_deployment(admin, filled, lib_name):
    data = admin.get(f"/v1/libraries/{filled}/export").content
    deployment = LibraryFile.decode(data).provenance["deployment"]
    assert deployment.startswith("dep_")
    assert (
        LibraryFile.decode(admin.get(f"/v1/libraries/{filled}/export").content).provenance["deployment"] == deployment
    )
    target = lib_name + "-rec"
    make_library(admin, target)
    admin.post(f"/v1/libraries/{target}/import", content=data)
    event = [e for e in admin.get(f"/v1/libraries/{target}/events").json()["items"] if e["kind"] == "imported"][-1]
    import hashlib

    assert event["detail"]["checksum"] == hashlib.sha256(data).hexdigest()
    assert event["detail"]["deployment"] == deployment and event["detail"]["forced"] is False
    assert event["detail"]["exported_version"] == admin.get(f"/v1/libraries/{filled}").json()["version"]
    assert event["actor"] == "env-admin"


def test_a_merge_retried_under_its_idempotency_key_applies_once(admin, lib_name, rng):
    source, target = lib_name + "-src", lib_name + "-dst"
    make_library(admin, source)
    make_library(admin, target)
    for _ in range(3):
        admin.post(f"/v1/libraries/{source}/assets", json=asset_body(rng))
    first = admin.post(f"/v1/libraries/{target}/merge", json={"sources": [source]}, headers={"Idempotency-Key": "m-1"})
    again = admin.post(f"/v1/libraries/{target}/merge", json={"sources": [source]}, headers={"Idempotency-Key": "m-1"})
    assert first.status_code == again.status_code == 200 and again.json() == first.json()
    assert again.headers["Idempotent-Replay"] == "true"
    assert admin.get(f"/v1/libraries/{target}").json()["submissions"] == 3
    other = admin.post(
        f"/v1/libraries/{target}/merge", json={"sources": [source, target]}, headers={"Idempotency-Key": "m-1"}
    )
    assert other.status_code == 422


def test_submission_counts_saturate_and_a_file_over_the_bound_is_refused(admin, filled, lib_name):
    """An imported file may say an asset carries up to MAX_COUNT submissions; imports and merges that add
    such counts saturate there instead of overflowing the database's BIGINT (the full fuzz run found the
    500). A count above the bound is a 422 naming counts, and changes nothing."""
    from dataclasses import replace

    from assetbridge.core import MAX_COUNT

    f = LibraryFile.decode(admin.get(f"/v1/libraries/{filled}/export").content)
    heavy = replace(f, counts=np.full(f.size, MAX_COUNT, dtype=np.int64)).encode()
    target, other = lib_name + "-heavy", lib_name + "-sum"
    make_library(admin, target, k_max=2)
    make_library(admin, other, k_max=2)
    for name in (target, other):
        for _ in range(2):
            r = admin.post(f"/v1/libraries/{name}/import", params={"force": "true"}, content=heavy)
            assert r.status_code == 200, r.text
    merged = admin.post(f"/v1/libraries/{target}/merge", json={"sources": [other]})
    assert merged.status_code == 200, merged.text
    lib = admin.get(f"/v1/libraries/{target}").json()
    assert lib["submissions"] == MAX_COUNT
    assert all(a["count"] == MAX_COUNT for a in admin.get(f"/v1/libraries/{target}/assets").json()["items"])
    before = snapshot(admin, target)
    over = replace(f, counts=np.full(f.size, MAX_COUNT + 1, dtype=np.int64)).encode()
    r = admin.post(f"/v1/libraries/{target}/import", params={"force": "true"}, content=over)
    assert r.status_code == 422 and "counts must be between 1 and" in r.text, r.text
    assert snapshot(admin, target) == before

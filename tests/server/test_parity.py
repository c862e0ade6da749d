"""The server and core.Library (the client's LocalLibrary) follow one budget rule: the same
submissions, library merges, imports and k_max cuts leave the same assets, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest

from assetbridge.client import LocalLibrary
from assetbridge.core import Library, LibrarySpec, merge_libraries
from assetbridge.schemas.library_file import LibraryFile
from tests.support.bodies import DIM, LEN, b64, decode, make_library


def stored(admin, name) -> list[tuple[bytes, bytes, float, int]]:
    items = admin.get(f"/v1/libraries/{name}/assets", params={"include": "tensors", "limit": 500}).json()["items"]
    return [
        (
            decode(a["prompt"]).tobytes(),
            np.r_[decode(a["mean"]), decode(a["std"])].tobytes(),
            a["uncertainty"],
            a["count"],
        )
        for a in items
    ]


def local_assets(library: Library) -> list[tuple[bytes, bytes, float, int]]:
    return [(a.prompt.tobytes(), a.stats.tobytes(), a.uncertainty, a.count) for a in library.assets]


def submit_both(admin, name, local: LocalLibrary, rng, n: int, spread: float = 1.0) -> None:
    for _ in range(n):
        prompt = rng.normal(size=(LEN, DIM)).astype(np.float32)
        mean = (spread * rng.normal(size=DIM)).astype(np.float32)
        std = rng.uniform(0.5, 1.5, size=DIM).astype(np.float32)
        u = float(rng.uniform(0, 2))
        body = {"prompt": b64(prompt), "mean": b64(mean), "std": b64(std), "uncertainty": u}
        r = admin.post(f"/v1/libraries/{name}/assets", json=body)
        assert r.status_code in (200, 201), r.text
        assert r.json()["action"] == local.submit(prompt, np.r_[mean, std], u)


@pytest.mark.parametrize("merge_rule", ["paper", "count_weighted"])
def test_server_and_local_library_hold_the_same_assets_bit_for_bit(admin, lib_name, rng, merge_rule):
    spec = LibrarySpec(dim=DIM, prompt_len=LEN, k_max=5, feature_space="test@1", merge_rule=merge_rule)
    make_library(admin, lib_name, k_max=5, merge_rule=merge_rule)
    local = LocalLibrary(spec)
    submit_both(admin, lib_name, local, rng, 17)  # 5 inserts, 12 merges
    assert stored(admin, lib_name) == local_assets(local.library)

    # a lower budget merges nearest pairs on both sides
    assert admin.patch(f"/v1/libraries/{lib_name}", json={"k_max": 3}).status_code == 200
    assert local.library.set_k_max(3) == 2
    assert stored(admin, lib_name) == local_assets(local.library)

    # a library merge absorbs the other's assets heaviest first under the target's budget
    other = lib_name + "-other"
    make_library(admin, other, k_max=4, merge_rule=merge_rule)
    other_local = LocalLibrary(
        LibrarySpec(dim=DIM, prompt_len=LEN, k_max=4, feature_space="test@1", merge_rule=merge_rule)
    )
    submit_both(admin, other, other_local, rng, 7, spread=3.0)
    r = admin.post(f"/v1/libraries/{lib_name}/merge", json={"sources": [other]})
    assert r.status_code == 200, r.text
    assert r.json()["merged"] == merge_libraries(local.library, [other_local.library])["merged"] == 4
    assert stored(admin, lib_name) == local_assets(local.library)

    # an import of an exported file does the same as merging that library in
    data = admin.get(f"/v1/libraries/{other}/export").content
    assert admin.post(f"/v1/libraries/{lib_name}/import", content=data).status_code == 200
    merge_libraries(local.library, [LibraryFile.decode(data).to_library()])
    assert stored(admin, lib_name) == local_assets(local.library)
    assert sum(count for *_, count in stored(admin, lib_name)) == local.library.submissions == 17 + 2 * 7

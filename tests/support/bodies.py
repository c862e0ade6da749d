"""Small request builders shared by the server tests."""

from __future__ import annotations

import base64

import numpy as np

DIM, LEN = 8, 2


def make_library(client, name, dim=DIM, prompt_len=LEN, **extra):
    r = client.post(
        "/v1/libraries", json={"name": name, "feature_space": "test@1", "dim": dim, "prompt_len": prompt_len, **extra}
    )
    assert r.status_code == 201, r.text
    return r.json()


def asset_body(rng, dim=DIM, length=LEN, **extra):
    return {
        "prompt": rng.normal(size=(length, dim)).tolist(),
        "mean": rng.normal(size=dim).tolist(),
        "std": rng.uniform(0.5, 1.5, size=dim).tolist(),
        "uncertainty": float(rng.uniform(0, 2)),
        **extra,
    }


def b64(array) -> dict:
    array = np.ascontiguousarray(array, dtype="<f4")
    return {"dtype": "float32", "shape": list(array.shape), "b64": base64.b64encode(array.tobytes()).decode()}


def decode(tensor) -> np.ndarray:
    if isinstance(tensor, dict):
        return np.frombuffer(base64.b64decode(tensor["b64"]), dtype="<f4").reshape(tensor["shape"])
    return np.asarray(tensor, dtype=np.float32)

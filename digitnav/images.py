"""The images (scikit-learn's digits) and the visual domains that corrupt them."""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import numpy as np

FAMILIES = (
    "clean",
    "gaussian_noise",
    "salt_pepper",
    "blur",
    "contrast",
    "brightness",
    "pixel_shift",
    "occlusion",
    "camera",  # feature level: a fixed random affine map on the visual tokens (rotation, scale, bias)
    "sensor",  # feature level: a fixed per-channel gain (some channels reversed) and offset of the visual tokens
    "crosstalk",  # feature level: channels leak into each other through a fixed rank-8 map, plus an offset
    "motion_blur",  # a directional smear (horizontal or vertical, fixed per domain)
    "dead_pixels",  # a damaged sensor: a fixed set of pixels (per domain) always reads 0
    "gamma",  # a sensor's tone curve: x -> x ** gamma, darkening the strokes
    "uneven_light",  # a fixed lighting ramp per domain: the image fades towards one side
)


FEATURE_FAMILIES = ("camera", "sensor", "crosstalk")  # act on the visual tokens, not the pixels


@lru_cache(maxsize=1)
def digits() -> tuple[np.ndarray, np.ndarray]:
    """(images (1797, 8, 8) float32 in [0, 1], labels (1797,) int64)."""
    from sklearn.datasets import load_digits

    data = load_digits()
    return (data.images / 16.0).astype(np.float32), data.target.astype(np.int64)


def split_pools(seed: int = 0, fractions: tuple[float, float, float] = (0.6, 0.2, 0.2)) -> dict[str, np.ndarray]:
    """Image indices for train / seen / unseen, stratified by label."""
    _, labels = digits()
    rng = np.random.default_rng(seed)
    pools: dict[str, list[int]] = {"train": [], "seen": [], "unseen": []}
    for digit in range(10):
        idx = rng.permutation(np.flatnonzero(labels == digit))
        a = int(len(idx) * fractions[0])
        b = a + int(len(idx) * fractions[1])
        pools["train"] += idx[:a].tolist()
        pools["seen"] += idx[a:b].tolist()
        pools["unseen"] += idx[b:].tolist()
    return {k: np.array(sorted(v)) for k, v in pools.items()}


@dataclass(frozen=True)
class Domain:
    """A visual domain: a corruption family, a severity 1..5 and a seed for its fixed parts."""

    family: str = "clean"
    severity: int = 0
    seed: int = 0

    @property
    def name(self) -> str:
        return "clean" if self.family == "clean" else f"{self.family}-{self.severity}"

    def render(self, images: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Corrupt (n, 8, 8) images in [0, 1]; per-image randomness from rng."""
        s = self.severity
        x: np.ndarray = images.astype(np.float32).copy()
        if self.family == "clean" or self.family in FEATURE_FAMILIES:
            return x
        if self.family == "gaussian_noise":
            x = x + rng.normal(scale=[0.15, 0.25, 0.35, 0.45, 0.6][s - 1], size=x.shape)
        elif self.family == "salt_pepper":
            p = [0.06, 0.12, 0.2, 0.3, 0.4][s - 1]
            u = rng.random(x.shape)
            x[u < p / 2] = 0.0
            x[u > 1 - p / 2] = 1.0
        elif self.family == "blur":
            for _ in range([1, 2, 3, 4, 5][s - 1]):
                x = _box_blur(x, 0.75)
        elif self.family == "contrast":
            c = [0.35, 0.2, 0.1, 0.06, 0.03][s - 1]
            x = (x - x.mean(axis=(1, 2), keepdims=True)) * c + 0.5  # washed out towards grey
        elif self.family == "brightness":
            x = x + [0.4, 0.55, 0.7, 0.8, 0.9][s - 1]
        elif self.family == "pixel_shift":
            signs = np.random.default_rng(self.seed).choice([-1, 1], size=2)
            dy, dx = np.array([(1, 0), (0, 1), (1, 1), (2, 0), (2, 1)][s - 1]) * signs
            x = np.roll(x, (int(dy), int(dx)), axis=(1, 2))
        elif self.family == "motion_blur":
            length = [2, 3, 4, 5, 6][s - 1]
            axis = 1 + int(np.random.default_rng(self.seed).integers(0, 2))
            x = np.asarray(sum(np.roll(x, k, axis=axis) for k in range(length))) / length
        elif self.family == "dead_pixels":
            mask = np.random.default_rng(self.seed).random((8, 8)) < [0.3, 0.45, 0.6, 0.7, 0.8][s - 1]
            x[:, mask] = 0.0
        elif self.family == "gamma":
            x = x ** [1.5, 2.2, 3.0, 4.0, 6.0][s - 1]
        elif self.family == "uneven_light":
            angle = np.random.default_rng(self.seed).uniform(0, 2 * np.pi)
            yy, xx = np.mgrid[0:8, 0:8] / 7.0 - 0.5
            ramp = (np.cos(angle) * xx + np.sin(angle) * yy) / 0.71 + 0.5  # 0..1 across the image
            strength = [0.4, 0.6, 0.75, 0.85, 0.95][s - 1]
            x = x * (1 - strength * np.clip(ramp, 0, 1))[None]
        elif self.family == "occlusion":
            size = [3, 4, 5, 5, 6][s - 1]
            for img in x:
                r, c = rng.integers(0, 8 - size + 1, size=2)
                img[r : r + size, c : c + size] = 0.0 if s < 4 else rng.random()
        else:
            raise ValueError(f"unknown corruption family {self.family!r}; expected one of {FAMILIES}")
        return np.clip(x, 0.0, 1.0).astype(np.float32)

    def token_map(self, dim: int) -> tuple[np.ndarray, np.ndarray] | None:
        """A feature-level family's fixed affine map on visual tokens, v -> v @ A + b: (A (C, C), b (C,)), else None."""
        if self.family not in FEATURE_FAMILIES:
            return None
        s = self.severity - 1
        if self.family == "camera":
            rng = np.random.default_rng(10_000 + self.seed)
            strength = [0.3, 0.5, 0.7, 0.78, 0.85][s]
            q, _ = np.linalg.qr(rng.normal(size=(dim, dim)))
            a = (1 - strength) * np.eye(dim) + strength * q * rng.uniform(0.6, 1.4, size=dim)
            b = strength * rng.normal(size=dim)
        elif self.family == "sensor":
            rng = np.random.default_rng(20_000 + self.seed)
            flipped = [0.1, 0.2, 0.3, 0.4, 0.5][s]  # share of channels whose polarity is reversed
            signs = np.where(rng.random(dim) < flipped, -1.0, 1.0)
            a = np.diag(signs * np.exp(0.5 * rng.normal(size=dim)))
            b = 0.5 * rng.normal(size=dim)
        else:  # crosstalk
            rng = np.random.default_rng(30_000 + self.seed)
            strength = [0.3, 0.45, 0.6, 0.75, 0.9][s]
            u, v = rng.normal(size=(dim, 8)) / np.sqrt(dim), rng.normal(size=(8, dim))
            a = np.eye(dim) + strength * u @ v
            b = strength * rng.normal(size=dim)
        return a.astype(np.float32), b.astype(np.float32)


def _box_blur(x: np.ndarray, weight: float) -> np.ndarray:
    padded = np.pad(x, ((0, 0), (1, 1), (1, 1)), mode="edge")
    neighbours = sum(padded[:, 1 + dy : 9 + dy, 1 + dx : 9 + dx] for dy in (-1, 0, 1) for dx in (-1, 0, 1)) / 9.0
    return (1 - weight) * x + weight * neighbours

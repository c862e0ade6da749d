"""Environment-level visual shifts of the RGB view, and the public contract for anyone's own.

A shift is any callable `corrupt(image, rng) -> image` on one rendered view:
`image` is (H, W, 3) uint8, `rng` a numpy Generator for per-view randomness (noise);
it returns an array of the same shape and dtype. A domain applies one shift to every
view of every step of an episode; its fixed parts (the direction of a warp, the
colour of a cast) come from the domain's seed, so two domains of one family differ.

`Domain(family, severity, seed)` builds the benchmark's own families through the same
contract; `checked(corrupt)` wraps a user's callable with the shape and dtype check.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

Corruption = Callable[[np.ndarray, np.random.Generator], np.ndarray]

FAMILIES = (
    "clean",
    "blur",  # Gaussian blur of the whole view
    "noise",  # additive Gaussian pixel noise, fresh per view
    "contrast",  # washed out towards grey
    "brightness",  # everything lighter, clipped
    "dark",  # everything darker (gain below one)
    "colour_cast",  # a fixed tint mixed into every pixel: colours are named in missions, so it is semantic
    "hue_rotation",  # colours rotated around the grey axis by a fixed angle
    "pixelate",  # the view averaged over square blocks
    "warp",  # a fixed small rotation and shift of the image plane, like a knocked camera
    "haze",  # mixed towards a light grey, like fog or a fogged lens (appended last: earlier indices seed domains)
)


def check_view(out: object, like: np.ndarray, name: str = "corrupt") -> np.ndarray:
    """The output of a shift, validated: an ndarray of the input's shape and dtype uint8."""
    if not isinstance(out, np.ndarray):
        raise TypeError(f"{name} must return a numpy array, got {type(out).__name__}")
    if out.shape != like.shape:
        raise ValueError(f"{name} must return the view's shape {like.shape}, got {out.shape}")
    if out.dtype != np.uint8:
        raise ValueError(f"{name} must return dtype uint8 (like the view), got {out.dtype}")
    return out


def checked(corrupt: Corruption, name: str | None = None) -> Corruption:
    """A user's shift with the contract enforced on every call."""
    if not callable(corrupt):
        raise TypeError(f"a shift must be callable as corrupt(image, rng), got {type(corrupt).__name__}")
    label = name if name else str(getattr(corrupt, "__name__", "corrupt"))

    def run(image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        return check_view(corrupt(image, rng), image, label)

    run.__name__ = label
    return run


def _gaussian_kernel(sigma: float) -> np.ndarray:
    radius = max(1, int(np.ceil(3 * sigma)))
    x = np.arange(-radius, radius + 1)
    k = np.exp(-0.5 * (x / sigma) ** 2)
    return k / k.sum()


def _blur(x: np.ndarray, sigma: float) -> np.ndarray:
    k = _gaussian_kernel(sigma)
    r = len(k) // 2
    for axis in (0, 1):
        pad = [(0, 0)] * 3
        pad[axis] = (r, r)
        p = np.pad(x, pad, mode="edge")
        n = x.shape[axis]
        terms = [w * np.take(p, np.arange(i, i + n), axis=axis) for i, w in enumerate(k)]
        x = terms[0]
        for term in terms[1:]:  # the order sum() added them in, so the pixels stay bit for bit
            x = x + term
    return x


def _rotation_about_grey(angle: float) -> np.ndarray:
    axis = np.ones(3) / np.sqrt(3)
    c, s = np.cos(angle), np.sin(angle)
    cross = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return c * np.eye(3) + s * cross + (1 - c) * np.outer(axis, axis)


@dataclass(frozen=True)
class Domain:
    """A visual domain: a family, a severity 1..5 and a seed for its fixed parts."""

    family: str = "clean"
    severity: int = 0
    seed: int = 0

    def __post_init__(self) -> None:
        if self.family not in FAMILIES:
            raise ValueError(f"unknown shift family {self.family!r}; expected one of {FAMILIES}")
        if self.family != "clean" and not 1 <= self.severity <= 5:
            raise ValueError(f"severity must be 1..5, got {self.severity}")

    @property
    def name(self) -> str:
        return "clean" if self.family == "clean" else f"{self.family}-{self.severity}"

    def __call__(self, image: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """Corrupt one (H, W, 3) uint8 view."""
        if self.family == "clean":
            return image
        s = self.severity - 1
        fixed = np.random.default_rng([self.seed, FAMILIES.index(self.family)])
        x = image.astype(np.float32) / 255.0
        if self.family == "blur":
            x = _blur(x, [0.8, 1.2, 1.6, 2.0, 2.6][s])
        elif self.family == "noise":
            x = x + rng.normal(scale=[0.15, 0.25, 0.35, 0.5, 0.7][s], size=x.shape)
        elif self.family == "contrast":
            c = [0.8, 0.7, 0.6, 0.5, 0.35][s]
            x = (x - x.mean()) * c + 0.5
        elif self.family == "brightness":
            x = x + [0.2, 0.3, 0.4, 0.5, 0.6][s]
        elif self.family == "dark":
            x = x * [0.5, 0.35, 0.25, 0.22, 0.18][s]
        elif self.family == "colour_cast":
            tint = fixed.dirichlet(np.ones(3))
            mix = [0.3, 0.45, 0.6, 0.7, 0.8][s]
            x = (1 - mix) * x + mix * tint * x.mean(axis=-1, keepdims=True) * 3
        elif self.family == "hue_rotation":
            angle = [30, 60, 90, 120, 150][s] * np.pi / 180 * fixed.choice([-1, 1])
            x = x @ _rotation_about_grey(angle).T
        elif self.family == "pixelate":
            block = [2, 3, 4, 6, 8][s]
            h, w = x.shape[:2]
            hb, wb = -(-h // block), -(-w // block)
            padded = np.pad(x, ((0, hb * block - h), (0, wb * block - w), (0, 0)), mode="edge")
            means = padded.reshape(hb, block, wb, block, 3).mean(axis=(1, 3))
            x = np.repeat(np.repeat(means, block, 0), block, 1)[:h, :w]
        elif self.family == "warp":
            angle = [3, 6, 9, 12, 16][s] * np.pi / 180 * fixed.choice([-1, 1])
            shift = [1, 2, 3, 4, 5][s] * fixed.choice([-1, 1], size=2)
            x = _warp(x, angle, shift)
        elif self.family == "haze":
            x = x + [0.08, 0.12, 0.16, 0.22, 0.3][s] * (0.75 - x)
        return (np.clip(x, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def _warp(x: np.ndarray, angle: float, shift: np.ndarray) -> np.ndarray:
    """Rotate by angle about the centre and translate by shift pixels (nearest neighbour, black outside)."""
    h, w = x.shape[:2]
    yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
    cy, cx = (h - 1) / 2, (w - 1) / 2
    c, s = np.cos(angle), np.sin(angle)
    sy = c * (yy - cy - shift[0]) - s * (xx - cx - shift[1]) + cy
    sx = s * (yy - cy - shift[0]) + c * (xx - cx - shift[1]) + cx
    iy, ix = np.rint(sy).astype(int), np.rint(sx).astype(int)
    inside = (iy >= 0) & (iy < h) & (ix >= 0) & (ix < w)
    out = np.zeros_like(x)
    out[inside] = x[iy[inside], ix[inside]]
    return out

"""The library file: one safetensors file that moves a library between deployments.

docs/method.md, "Sharing across deployments". Tensors:
    prompts      (K, L, C) float32
    stats        (K, 2C)   float32   rows [mean; std]
    uncertainty  (K,)      float64   (float64 so export -> import is bit for bit)
    counts       (K,)      int64     submissions each asset carries
    source_stats (M, 2C)   float32   optional
    source_actions (A,)    float64   optional: the source's action prior (the prior test); written only
                                     when the library has one, so files without it stay readable by
                                     readers older than it
Metadata (strings): format tag, the library spec, asset and agent ids,
provenance, and a SHA-256 checksum over all of it. Decoding validates the
whole file before anything uses it; nothing is ever unpickled.
"""

from __future__ import annotations

import hashlib
import json
import re
import struct
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from safetensors import SafetensorError
from safetensors.numpy import load as st_load
from safetensors.numpy import save as st_save

from assetbridge.core import MAX_COUNT, Library, LibrarySpec, check_action_prior

from .library import ID_PATTERN, NUL
from .tensor import MAX_VALUE

FORMAT = "assetbridge.library/1"
TENSOR_DTYPES = {
    "prompts": np.float32,
    "stats": np.float32,
    "uncertainty": np.float64,
    "counts": np.int64,
    "source_stats": np.float32,
    "source_actions": np.float64,
}
REQUIRED = ("prompts", "stats", "uncertainty", "counts")
MAX_HEADER_BYTES = 16 << 20


class LibraryFileError(ValueError):
    """The file is truncated, tampered with, malformed or does not fit; nothing was changed."""


@dataclass
class LibraryFile:
    spec: LibrarySpec
    asset_ids: list[str]
    agent_ids: list[str | None]
    prompts: np.ndarray  # (K, L, C) float32
    stats: np.ndarray  # (K, 2C) float32
    uncertainty: np.ndarray  # (K,) float64
    counts: np.ndarray  # (K,) int64
    source_stats: np.ndarray | None = None  # (M, 2C) float32
    source_actions: np.ndarray | None = None  # (A,) float64
    provenance: dict[str, Any] = field(default_factory=dict)

    @property
    def size(self) -> int:
        return len(self.asset_ids)

    @classmethod
    def from_library(cls, library: Library, provenance: dict[str, Any] | None = None) -> LibraryFile:
        spec = library.spec
        k = library.size
        return cls(
            spec=spec,
            asset_ids=[a.id for a in library.assets],
            agent_ids=[a.agent_id for a in library.assets],
            prompts=np.stack([a.prompt for a in library.assets]).astype(np.float32)
            if k
            else np.zeros((0, spec.prompt_len, spec.dim), np.float32),
            stats=library.stats_matrix().astype(np.float32),
            uncertainty=np.array([a.uncertainty for a in library.assets], dtype=np.float64),
            counts=np.array([a.count for a in library.assets], dtype=np.int64),
            source_stats=library.source_stats,
            source_actions=library.source_actions,
            provenance=dict(provenance or {}),
        )

    def to_library(self) -> Library:
        """A fresh in-memory Library holding exactly these assets (ids and counts kept)."""
        from assetbridge.core import Asset

        library = Library(self.spec)
        for i, asset_id in enumerate(self.asset_ids):
            library.assets.append(
                Asset(
                    id=asset_id,
                    prompt=self.prompts[i].copy(),
                    stats=self.stats[i].copy(),
                    uncertainty=float(self.uncertainty[i]),
                    count=int(self.counts[i]),
                    agent_id=self.agent_ids[i],
                )
            )
        library.submissions = min(sum(int(c) for c in self.counts), MAX_COUNT)  # Python ints: no int64 wrap
        library.source_stats = None if self.source_stats is None else self.source_stats.copy()
        library.source_actions = None if self.source_actions is None else check_action_prior(self.source_actions)
        library.version = 1
        return library

    # ---- bytes -----------------------------------------------------------------

    def encode(self) -> bytes:
        tensors: dict[str, np.ndarray] = {
            "prompts": np.ascontiguousarray(self.prompts, dtype=np.float32),
            "stats": np.ascontiguousarray(self.stats, dtype=np.float32),
            "uncertainty": np.ascontiguousarray(self.uncertainty, dtype=np.float64),
            "counts": np.ascontiguousarray(self.counts, dtype=np.int64),
        }
        if self.source_stats is not None:
            tensors["source_stats"] = np.ascontiguousarray(self.source_stats, dtype=np.float32)
        if self.source_actions is not None:
            tensors["source_actions"] = np.ascontiguousarray(self.source_actions, dtype=np.float64)
        metadata = self._metadata()
        metadata["checksum"] = _checksum(tensors, metadata)
        return st_save(tensors, metadata=metadata)

    def _metadata(self) -> dict[str, str]:
        spec = self.spec
        return {
            "format": FORMAT,
            "spec": json.dumps(spec.as_dict(), sort_keys=True),
            "asset_ids": json.dumps(self.asset_ids),
            "agent_ids": json.dumps(self.agent_ids),
            "provenance": json.dumps(self.provenance, sort_keys=True, default=str),
        }

    @staticmethod
    def peek(data: bytes) -> tuple[LibrarySpec, int, dict[str, Any]]:
        """(spec, number of assets, provenance) from the file's header alone: no tensor is read
        and nothing is checked beyond the header (decode does that; the server decodes on import)."""
        metadata = _read_metadata(data)
        try:
            spec = LibrarySpec(**json.loads(metadata["spec"]))
            size = len(json.loads(metadata["asset_ids"]))
            provenance = json.loads(metadata.get("provenance", "{}"))
        except (KeyError, TypeError, ValueError) as exc:
            raise LibraryFileError(f"bad metadata: {exc}") from None
        return spec, size, provenance if isinstance(provenance, dict) else {}

    @classmethod
    def decode(cls, data: bytes) -> LibraryFile:
        """Parse and validate a library file; raise LibraryFileError saying what is wrong."""
        metadata = _read_metadata(data)
        try:
            tensors = st_load(data)
        except (SafetensorError, ValueError, TypeError) as exc:
            raise LibraryFileError(f"not a valid safetensors file: {exc}") from None
        unknown = set(tensors) - set(TENSOR_DTYPES)
        missing = [name for name in REQUIRED if name not in tensors]
        if unknown or missing:
            raise LibraryFileError(f"unexpected tensors {sorted(unknown)} / missing tensors {missing}")
        for name, array in tensors.items():
            if array.dtype != TENSOR_DTYPES[name]:
                raise LibraryFileError(
                    f"tensor {name!r} has dtype {array.dtype}, expected {np.dtype(TENSOR_DTYPES[name])}"
                )
        claimed = metadata.pop("checksum", None)
        if claimed is None or claimed != _checksum(tensors, metadata):
            raise LibraryFileError("checksum mismatch: the file was altered or is incomplete")
        try:
            spec_fields = json.loads(metadata["spec"])
            spec = LibrarySpec(**spec_fields)
            asset_ids = json.loads(metadata["asset_ids"])
            agent_ids = json.loads(metadata["agent_ids"])
            provenance = json.loads(metadata.get("provenance", "{}"))
        except (KeyError, TypeError, ValueError) as exc:
            raise LibraryFileError(f"bad metadata: {exc}") from None
        out = cls(
            spec=spec,
            asset_ids=asset_ids,
            agent_ids=agent_ids,
            prompts=tensors["prompts"],
            stats=tensors["stats"],
            uncertainty=tensors["uncertainty"],
            counts=tensors["counts"],
            source_stats=tensors.get("source_stats"),
            source_actions=tensors.get("source_actions"),
            provenance=provenance if isinstance(provenance, dict) else {},
        )
        out._validate()
        return out

    def _validate(self) -> None:
        spec, k = self.spec, len(self.asset_ids)
        shapes = {
            "prompts": (self.prompts.shape, (k, spec.prompt_len, spec.dim)),
            "stats": (self.stats.shape, (k, 2 * spec.dim)),
            "uncertainty": (self.uncertainty.shape, (k,)),
            "counts": (self.counts.shape, (k,)),
        }
        for name, (got, want) in shapes.items():
            if got != want:
                raise LibraryFileError(f"tensor {name!r} has shape {list(got)}, the spec and ids say {list(want)}")
        if self.source_stats is not None and (
            self.source_stats.ndim != 2 or self.source_stats.shape[1] != 2 * spec.dim
        ):
            raise LibraryFileError(
                f"source_stats has shape {list(self.source_stats.shape)}, expected [M, {2 * spec.dim}]"
            )
        if self.source_actions is not None:
            try:
                check_action_prior(self.source_actions)
            except ValueError as exc:
                raise LibraryFileError(f"tensor 'source_actions': {exc}") from None
        if not all(isinstance(i, str) and re.fullmatch(ID_PATTERN, i) for i in self.asset_ids):
            raise LibraryFileError("asset_ids must be 1-64 characters of A-Z, a-z, 0-9, '_' and '-'")
        if len(set(self.asset_ids)) != k:
            raise LibraryFileError("asset_ids must be unique")
        # no NUL (PostgreSQL cannot store it); other control characters, which the API refuses in new
        # names, are kept: a library written before that refusal must still round-trip through a file,
        # and whatever prints a name escapes them (client.cli.shown)
        if len(self.agent_ids) != k or not all(
            a is None or (isinstance(a, str) and len(a) <= 128 and NUL not in a) for a in self.agent_ids
        ):
            raise LibraryFileError("agent_ids must list one string (at most 128 characters, no NUL) or null per asset")
        for name in ("prompts", "stats", "uncertainty", "source_stats"):
            array = getattr(self, name)
            if array is not None and not np.all(np.isfinite(array)):
                raise LibraryFileError(f"tensor {name!r} holds NaN or Inf")
            if name != "uncertainty" and array is not None and array.size and np.max(np.abs(array)) > MAX_VALUE:
                raise LibraryFileError(f"tensor {name!r} holds a value of magnitude above {MAX_VALUE:g}")
        if k and np.any(self.stats[:, spec.dim :] < 0):
            raise LibraryFileError("stats hold a negative std")
        if np.any(self.uncertainty < 0):
            raise LibraryFileError("uncertainty must be >= 0")
        if np.any(self.counts < 1) or np.any(self.counts > MAX_COUNT):
            raise LibraryFileError(f"counts must be between 1 and {MAX_COUNT} (2^53 - 1) submissions per asset")

    def check_fits(self, spec: LibrarySpec) -> None:
        """The target library must share the feature space and shapes; never reshaped."""
        name = spec.mismatch(self.spec)
        if name is not None:
            raise LibraryFileError(
                f"file {name} {getattr(self.spec, name)!r} does not match the library's {getattr(spec, name)!r}"
            )


def _read_metadata(data: bytes) -> dict[str, str]:
    if len(data) < 8:
        raise LibraryFileError("file is truncated: no safetensors header")
    (header_len,) = struct.unpack("<Q", data[:8])
    if header_len > MAX_HEADER_BYTES or 8 + header_len > len(data):
        raise LibraryFileError(f"header claims {header_len} bytes; the file is truncated or corrupt")
    try:
        header = json.loads(data[8 : 8 + header_len], object_pairs_hook=_refuse_duplicates)
    except LibraryFileError:
        raise
    except (UnicodeDecodeError, ValueError, RecursionError):
        raise LibraryFileError("header is not valid JSON") from None
    metadata = header.get("__metadata__") if isinstance(header, dict) else None
    if not isinstance(metadata, dict) or metadata.get("format") != FORMAT:
        raise LibraryFileError(f"not an assetbridge library file (expected format {FORMAT!r})")
    if not all(isinstance(v, str) for v in metadata.values()):
        raise LibraryFileError("metadata values must be strings")
    return dict(metadata)


def _refuse_duplicates(pairs: list[tuple[str, object]]) -> dict[str, object]:
    keys = [k for k, _ in pairs]
    if len(keys) != len(set(keys)):
        raise LibraryFileError(f"the header names {sorted({k for k in keys if keys.count(k) > 1})} more than once")
    return dict(pairs)


def _checksum(tensors: dict[str, np.ndarray], metadata: dict[str, str]) -> str:
    digest = hashlib.sha256()
    for name in sorted(tensors):
        array = tensors[name]
        digest.update(f"{name}:{array.dtype.str}:{list(array.shape)}\n".encode())
        digest.update(np.ascontiguousarray(array).tobytes())
    for key in sorted(metadata):
        if key != "checksum":
            digest.update(f"{key}={metadata[key]}\n".encode())
    return digest.hexdigest()

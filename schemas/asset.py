"""Assets, submissions and source statistics on the wire.

Field-level checks (rank, finiteness, std >= 0, u >= 0) happen on parsing; the
fit to a particular library (L, C) is checked by ``check_spec`` once the
library is known, and raises SpecMismatch naming the field.
"""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    BaseModel,
    Field,
    SerializerFunctionWrapHandler,
    StringConstraints,
    TypeAdapter,
    ValidationError,
    ValidationInfo,
    field_validator,
    model_serializer,
)

from assetbridge.core import MAX_ACTIONS, Asset, LibrarySpec, check_action_prior, stack_stats

from . import examples
from .errors import SpecMismatch
from .library import NoControl, Open, Page, Strict, strict_with_example
from .tensor import InputMatrix, InputScale, InputVector, Matrix, Vector

# Where a tensor's shape is the target library's, the OpenAPI document says which of the library's
# fields (GET /v1/libraries/{name}) give each axis, as this extension on the field: JSON Schema cannot
# state a length that another resource fixes, so the description says it in words and this in data
# (docs/compatibility.md, "What the document states").
SHAPE_OF = "x-assetbridge-shape"


def _shaped(*axes: str, what: str) -> Any:
    shape = ", ".join(axes) + ("," if len(axes) == 1 else "")
    return Field(
        description=f"{what}: shape ({shape}), the target library's {' and '.join(axes)}",
        json_schema_extra={SHAPE_OF: list(axes)},
    )


Uncertainty = Annotated[
    float, Field(ge=0, allow_inf_nan=False, description="entropy of the action distribution with the prompt")
]
AgentId = Annotated[str, StringConstraints(min_length=1, max_length=128), NoControl]

_AGENT_ID: TypeAdapter[str] = TypeAdapter(AgentId)


def checked_agent_id(agent_id: str | None) -> str | None:
    """agent_id as the server will take it (AgentId), or a ValueError saying why it would refuse it: for
    agents to fail when they are made, not at their first upload hours later."""
    if agent_id is None:
        return None
    try:
        return _AGENT_ID.validate_python(agent_id)
    except ValidationError as exc:
        raise ValueError(f"agent_id {agent_id!r}: {exc.errors()[0]['msg']}") from None


def check_width(vector: Vector, dim: int, loc: tuple[str | int, ...]) -> None:
    if vector.shape != (dim,):
        raise SpecMismatch(
            loc, f"expected shape [{dim}] (the library's dim), got {list(vector.shape)}", "shape_mismatch"
        )


class Moments(Strict):
    """Statistics of one layer: mean and std over the candidate tokens, each (C,)."""

    model_config = strict_with_example(examples.MOMENTS)

    mean: InputVector = _shaped("dim", what="per-channel mean")
    std: InputScale = _shaped("dim", what="per-channel standard deviation, >= 0")

    @field_validator("std")
    @classmethod
    def _std_fits_mean(cls, std: Vector, info: ValidationInfo) -> Vector:
        # Fields validate in order, so a valid mean is in info.data by now.
        mean = info.data.get("mean")
        if mean is not None and mean.shape != std.shape:
            raise ValueError(f"std has shape {list(std.shape)} but mean has {list(mean.shape)}")
        if np.any(std.array < 0):
            raise ValueError("std must be >= 0 everywhere")
        return std

    def stats(self) -> np.ndarray:
        """(2C,) = [mean; std]."""
        return stack_stats(self.mean.array, self.std.array)


class AssetSubmission(Moments):
    """A new asset (P*, Gamma*, u*): prompt (L, C), mean and std (C,), u >= 0."""

    model_config = strict_with_example(examples.ASSET)

    prompt: InputMatrix = _shaped("prompt_len", "dim", what="the soft prompt")
    uncertainty: Uncertainty
    agent_id: AgentId | None = None

    def check_spec(self, spec: LibrarySpec, where: tuple[str | int, ...] = ("body",)) -> None:
        expected = (spec.prompt_len, spec.dim)
        if self.prompt.shape != expected:
            raise SpecMismatch(
                (*where, "prompt"),
                f"expected shape {list(expected)} (prompt_len, dim), got {list(self.prompt.shape)}",
                "shape_mismatch",
            )
        check_width(self.mean, spec.dim, (*where, "mean"))


class SourceStats(Strict):
    """Source statistics Gamma_S^(l), l = 1..M, of the policy's watched layers, and optionally the
    source's action prior."""

    model_config = strict_with_example(examples.SOURCE_STATS)

    layers: Annotated[list[Moments], Field(min_length=1, max_length=64)]
    actions: InputVector | None = Field(
        default=None,
        description="the source's action prior (A,): the frozen policy's mean action distribution on clean "
        f"source steps, for agents with the prior test; 2 to {MAX_ACTIONS:,} positive values summing to 1. "
        "Omitted: the library's stays as it is. Servers up to 0.2.0 refuse the field.",
    )

    @field_validator("actions")
    @classmethod
    def _a_probability_vector(cls, actions: Vector | None) -> Vector | None:
        if actions is not None:
            check_action_prior(actions.array)  # its ValueError names the field through pydantic
        return actions

    def check_spec(self, spec: LibrarySpec) -> None:
        for i, layer in enumerate(self.layers):
            check_width(layer.mean, spec.dim, ("body", "layers", i, "mean"))

    def matrix(self) -> np.ndarray:
        """(M, 2C)."""
        return np.stack([layer.stats() for layer in self.layers])


class AssetOut(BaseModel):
    """An asset; prompt, mean and std only with include=tensors."""

    id: str
    count: int
    uncertainty: float
    agent_id: str | None
    created_at: datetime
    updated_at: datetime
    prompt: Matrix | None = None
    mean: Vector | None = None
    std: Vector | None = None

    def to_asset(self) -> Asset:
        """The asset as core.Asset; it must have been read with its tensors (include=tensors)."""
        if self.prompt is None or self.mean is None or self.std is None:
            raise ValueError(f"asset {self.id} was read without its tensors (include=tensors)")
        stats = stack_stats(self.mean.array, self.std.array)
        return Asset(self.id, self.prompt.array, stats, self.uncertainty, self.count, self.agent_id)

    @model_serializer(mode="wrap")
    def _omit_absent_tensors(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        data = handler(self)
        for name in ("prompt", "mean", "std"):
            if data.get(name) is None:
                data.pop(name, None)
        return data


class AssetPage(Page[AssetOut]):
    """A page of a library's assets, read in one snapshot with the library's version and submissions."""

    library_version: int = Field(description="the library version this page was read at")
    library_submissions: int = Field(description="the library's accepted submissions at that version")


class SubmitResponse(BaseModel):
    action: Open[Literal["added", "merged"]] = Field(description="added or merged; a newer server may add outcomes")
    asset: AssetOut
    library_version: int

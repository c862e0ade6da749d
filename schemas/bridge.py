"""Bridge requests and answers on the wire."""

from __future__ import annotations

from dataclasses import replace

from pydantic import BaseModel, Field

from assetbridge.core import Bridge, BridgeMethod, LibrarySpec, ServedBy, WeightsShown, split_stats, stack_stats

from . import examples
from .asset import Moments, check_width
from .library import Strict, strict_with_example
from .tensor import Encoding, Matrix, Vector

_WEIGHTS = (
    "`all`: every asset's weight, zeros included, in the library's order; `support`: only the assets the bridge "
    "mixes (weight > 0), for large libraries (a K = 4,096 answer with base64 tensors is 185 KB of JSON listing "
    "every weight, 28 KB listing the support)"
)


class BridgeRequest(Moments):
    """The target statistics Gamma_t (mean, std: (C,)) of the last fusion layer, without prompt."""

    model_config = strict_with_example(examples.BRIDGE)

    method: BridgeMethod = "exact"
    encoding: Encoding | None = Field(
        default=None, description="encoding of the tensors in the answer; default: the one `mean` came in"
    )
    weights: WeightsShown = Field(default="all", description=_WEIGHTS)

    @property
    def answer_encoding(self) -> Encoding:
        return self.encoding or self.mean.encoding

    def check_spec(self, spec: LibrarySpec) -> None:
        check_width(self.mean, spec.dim, ("body", "mean"))


class BridgeResponse(BaseModel):
    """core.Bridge on the wire: weights by asset id (every asset's, or the support's when the request
    asks for `support`); prompt P_b (L, C); mean/std of Gamma_b = A w;
    residual = W2(Gamma_t, Gamma_b); objective = J. All null but the version when empty.

    Its fields are core.Bridge's (stats split into mean and std, version named
    library_version, served_by and network_s left to the receiver), checked in
    tests/schemas/test_wire.py."""

    empty: bool
    weights: dict[str, float]
    prompt: Matrix | None = None
    mean: Vector | None = None
    std: Vector | None = None
    residual: float | None = None
    objective: float | None = None
    library_version: int

    @classmethod
    def from_bridge(cls, bridge: Bridge, encoding: Encoding) -> BridgeResponse:
        if bridge.empty or bridge.prompt is None or bridge.stats is None:
            return cls(empty=True, weights={}, library_version=bridge.version)
        mean, std = split_stats(bridge.stats)
        # made from a bridge the library solved, so nothing to validate (validating decoded and checked
        # every tensor again: a tenth of a cached bridge's time in the server)
        return cls.model_construct(
            empty=False,
            weights=bridge.weights,
            prompt=Matrix(bridge.prompt, encoding),
            mean=Vector(mean, encoding),
            std=Vector(std, encoding),
            residual=bridge.residual,
            objective=bridge.objective,
            library_version=bridge.version,
        )

    def to_bridge(self, served_by: ServedBy = "remote", network_s: float = 0.0) -> Bridge:
        """The answer as core.Bridge (float32 tensors); an empty one is served by "none"."""
        if self.empty or self.prompt is None or self.mean is None or self.std is None:
            return replace(Bridge.nothing(self.library_version), network_s=network_s)
        return Bridge(
            weights=self.weights,
            prompt=self.prompt.array,
            stats=stack_stats(self.mean.array, self.std.array),
            residual=self.residual,
            objective=self.objective,
            version=self.library_version,
            served_by=served_by,
            network_s=network_s,
        )


MAX_BATCH = 64  # targets in one batch bridge


class BridgeBatchRequest(Strict):
    """Several targets bridged on one library version in one request (a gateway serving several
    robots, or an agent bridging several windows): each target is [mean; std] of its own."""

    model_config = strict_with_example(examples.BRIDGES)

    targets: list[Moments] = Field(min_length=1, max_length=MAX_BATCH)
    method: BridgeMethod = "exact"
    encoding: Encoding | None = Field(
        default=None, description="encoding of the tensors in the answers; default: the one the first `mean` came in"
    )
    weights: WeightsShown = Field(default="all", description=_WEIGHTS)

    @property
    def answer_encoding(self) -> Encoding:
        return self.encoding or self.targets[0].mean.encoding

    def check_spec(self, spec: LibrarySpec) -> None:
        for i, target in enumerate(self.targets):
            check_width(target.mean, spec.dim, ("body", "targets", i, "mean"))


class BridgeBatchResponse(BaseModel):
    """One answer per target, in order, all computed on the same library version."""

    answers: list[BridgeResponse]
    library_version: int

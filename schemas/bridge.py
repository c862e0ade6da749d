"""Bridge requests and answers on the wire."""

from __future__ import annotations

from pydantic import BaseModel, Field

from assetbridge.core import BridgeMethod, LibraryBridge, LibrarySpec

from .asset import Moments, check_width
from .tensor import Encoding, Matrix, Vector


class BridgeRequest(Moments):
    """The target statistics Gamma_t (mean, std: (C,)) of the last fusion layer, without prompt."""

    method: BridgeMethod = "exact"
    encoding: Encoding | None = Field(
        default=None, description="encoding of the tensors in the answer; default: the one `mean` came in"
    )

    @property
    def answer_encoding(self) -> Encoding:
        return self.encoding or self.mean.encoding

    def check_spec(self, spec: LibrarySpec) -> None:
        check_width(self.mean, spec.dim, ("body", "mean"))


class BridgeResponse(BaseModel):
    """weights by asset id; prompt P_b = sum w_j P_j (L, C); mean/std of Gamma_b = A w;
    residual = W2(Gamma_t, Gamma_b); objective = J. All null but the version when empty."""

    empty: bool
    weights: dict[str, float]
    prompt: Matrix | None = None
    mean: Vector | None = None
    std: Vector | None = None
    residual: float | None = None
    objective: float | None = None
    library_version: int

    @classmethod
    def from_bridge(cls, bridge: LibraryBridge, encoding: Encoding) -> BridgeResponse:
        if bridge.empty:
            return cls(empty=True, weights={}, library_version=bridge.version)
        half = bridge.stats.shape[0] // 2
        return cls(
            empty=False,
            weights=bridge.weight_map(),
            prompt=Matrix(bridge.prompt, encoding),
            mean=Vector(bridge.stats[:half], encoding),
            std=Vector(bridge.stats[half:], encoding),
            residual=bridge.residual,
            objective=bridge.objective,
            library_version=bridge.version,
        )

"""The agent side: HTTP clients, the library interface (local / remote / cached), the
policy adapter, the adaptation pieces and the IDEA step loop. No fastapi, no sqlalchemy.

The HTTP clients and the libraries need no torch: the step loop and the policy adapter
(which do) load on first use, so an operator's tool that only talks to a server starts
without importing torch.
"""

from __future__ import annotations

from importlib import import_module
from typing import TYPE_CHECKING, Any

from assetbridge.core import Bridge
from assetbridge.schemas.version import __version__

from .errors import (
    APIError,
    AssetBridgeError,
    BadRequest,
    ClientTooOld,
    Conflict,
    Forbidden,
    InvalidRequest,
    NotFound,
    PayloadTooLarge,
    RateLimited,
    ServerError,
    ServerUnreachable,
    Unauthorized,
)
from .http import AssetBridgeClient, AsyncAssetBridgeClient
from .library import AssetLibrary, CachedRemoteLibrary, LocalLibrary, RemoteLibrary

if TYPE_CHECKING:
    from .agent import (
        UNSUPERVISED,
        UNSUPERVISED_REFINED,
        Agent,
        AgentConfig,
        IdeaAgent,
        SourceAgent,
        StepResult,
        StepTrace,
        TentAgent,
    )
    from .policy import HookedPolicy, Policy, PolicyOutput

_NEEDS_TORCH = {
    **dict.fromkeys(
        (
            "Agent",
            "AgentConfig",
            "IdeaAgent",
            "SourceAgent",
            "StepResult",
            "StepTrace",
            "TentAgent",
            "UNSUPERVISED",
            "UNSUPERVISED_REFINED",
        ),
        "agent",
    ),
    **dict.fromkeys(("HookedPolicy", "Policy", "PolicyOutput"), "policy"),
}


def __getattr__(name: str) -> Any:
    module = _NEEDS_TORCH.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f".{module}", __name__), name)


__all__ = [
    "__version__",
    "UNSUPERVISED",
    "UNSUPERVISED_REFINED",
    "APIError",
    "Agent",
    "AgentConfig",
    "AssetBridgeClient",
    "AssetBridgeError",
    "AssetLibrary",
    "AsyncAssetBridgeClient",
    "BadRequest",
    "ClientTooOld",
    "Bridge",
    "CachedRemoteLibrary",
    "Conflict",
    "Forbidden",
    "HookedPolicy",
    "IdeaAgent",
    "InvalidRequest",
    "LocalLibrary",
    "NotFound",
    "PayloadTooLarge",
    "RateLimited",
    "Policy",
    "PolicyOutput",
    "RemoteLibrary",
    "ServerError",
    "ServerUnreachable",
    "SourceAgent",
    "StepResult",
    "StepTrace",
    "TentAgent",
    "Unauthorized",
]

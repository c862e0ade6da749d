"""The agent side: HTTP clients, the library interface (local / remote / cached), the
policy adapter, the adaptation pieces and the IDEA step loop. No fastapi, no sqlalchemy."""

from assetbridge.core import Bridge

from .agent import AgentConfig, IdeaAgent, SourceAgent, StepResult, StepTrace, TentAgent
from .errors import (
    APIError,
    AssetBridgeError,
    BadRequest,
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
from .policy import HookedPolicy, Policy, PolicyOutput

__all__ = [
    "APIError",
    "AgentConfig",
    "AssetBridgeClient",
    "AssetBridgeError",
    "AssetLibrary",
    "AsyncAssetBridgeClient",
    "BadRequest",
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

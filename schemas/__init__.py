"""The wire contract: what crosses the network, and its validation."""

from .asset import AssetOut, AssetPage, AssetSubmission, Moments, SourceStats, SubmitResponse
from .bridge import BridgeRequest, BridgeResponse
from .errors import ErrorBody, ErrorItem, SpecMismatch
from .keys import KeyCreate, KeyCreated, KeyOut, Role
from .library import (
    ID_PATTERN,
    LIBRARY_NAME_PATTERN,
    NAMES_LIBRARY,
    EventOut,
    ImportResult,
    LibraryCreate,
    LibraryName,
    LibraryOut,
    LibraryRef,
    LibraryUpdate,
    MergeRequest,
    MergeResult,
    Page,
)
from .tensor import ENCODINGS, Encoding, Matrix, Tensor, Vector

__all__ = [
    "ENCODINGS",
    "ID_PATTERN",
    "LIBRARY_NAME_PATTERN",
    "AssetOut",
    "AssetPage",
    "AssetSubmission",
    "BridgeRequest",
    "BridgeResponse",
    "Encoding",
    "ErrorBody",
    "ErrorItem",
    "EventOut",
    "ImportResult",
    "KeyCreate",
    "KeyCreated",
    "KeyOut",
    "LibraryCreate",
    "LibraryName",
    "LibraryRef",
    "NAMES_LIBRARY",
    "LibraryOut",
    "LibraryUpdate",
    "Matrix",
    "MergeRequest",
    "MergeResult",
    "Moments",
    "Page",
    "Role",
    "SourceStats",
    "SpecMismatch",
    "SubmitResponse",
    "Tensor",
    "Vector",
]

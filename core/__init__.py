"""The IDEA method's math on numpy arrays: W2, the bridge solver, the budget rule,
and an in-memory Library. No I/O, no framework."""

from .bridge import (
    BRIDGE_METHODS,
    BridgeMethod,
    BridgeSolution,
    bridge_weights,
    center_stats,
    evaluate_bridge,
    retrieval_weights,
    solve_bridge,
)
from .budget import MERGE_RULES, MergeRule, blend, closest_pair, heaviest_first, keep_share, nearest_asset
from .distance import gaussian_w2, pairwise_w2, split_stats, stack_stats, stats_w2
from .library import (
    Asset,
    Library,
    LibraryBridge,
    LibrarySpec,
    SubmitOutcome,
    merge_into,
    merge_libraries,
    new_asset_id,
)

__all__ = [
    "BRIDGE_METHODS",
    "MERGE_RULES",
    "Asset",
    "BridgeMethod",
    "BridgeSolution",
    "Library",
    "LibraryBridge",
    "LibrarySpec",
    "MergeRule",
    "SubmitOutcome",
    "blend",
    "bridge_weights",
    "center_stats",
    "closest_pair",
    "evaluate_bridge",
    "gaussian_w2",
    "heaviest_first",
    "keep_share",
    "merge_into",
    "merge_libraries",
    "nearest_asset",
    "new_asset_id",
    "pairwise_w2",
    "retrieval_weights",
    "solve_bridge",
    "split_stats",
    "stack_stats",
    "stats_w2",
]

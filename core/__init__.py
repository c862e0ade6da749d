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
)
from .budget import (
    MERGE_RULES,
    MergeRule,
    blend,
    closest_pair,
    heaviest_first,
    keep_share,
    merge_target,
    nearest_asset,
)
from .distance import gaussian_w2, pairwise_w2, split_stats, stack_stats, stats_w2
from .hull import Hull, solve_bridge
from .library import (
    Asset,
    Bridge,
    Library,
    LibrarySpec,
    ServedBy,
    SubmitOutcome,
    merge_into,
    merge_libraries,
    new_asset_id,
)

__all__ = [
    "BRIDGE_METHODS",
    "MERGE_RULES",
    "Asset",
    "Bridge",
    "BridgeMethod",
    "BridgeSolution",
    "Hull",
    "Library",
    "LibrarySpec",
    "MergeRule",
    "ServedBy",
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
    "merge_target",
    "nearest_asset",
    "new_asset_id",
    "pairwise_w2",
    "retrieval_weights",
    "solve_bridge",
    "split_stats",
    "stack_stats",
    "stats_w2",
]

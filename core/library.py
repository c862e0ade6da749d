"""An in-memory asset library: the one class behind the server's cache and the
client's offline mode.

It holds up to k_max assets of one feature space, inserts or merges
submissions under that budget, and answers bridges from matrices cached per
library version (A, A^T A and the stacked prompts), so a bridge costs one
matrix-vector product, a small K x K solve and one K x (L*C) product.
"""

from __future__ import annotations

import uuid
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from .bridge import BridgeMethod, WeightsShown, check_finite_target
from .budget import MERGE_RULES, MergeRule, PairDistances, blend, heaviest_first, keep_share, merge_target
from .hull import Hull

# The most submissions an asset or a library counts: the largest integer a JSON number holds exactly (and far
# inside the database's BIGINT). Counters saturate there; a library file may not carry more per asset.
MAX_COUNT = 2**53 - 1
# The most actions a source action prior may name (a policy's fixed action set; BabyAI-C's is 7)
MAX_ACTIONS = 4096
# How far a stored action prior's sum may be from 1 (it travels as float32 on the wire): it is renormalised
ACTION_PRIOR_TOLERANCE = 1e-4
STACKED_PROMPTS_MAX_K = 128  # libraries up to this size keep their prompts stacked for bridges (1.5 MB at C = 768)


def check_action_prior(values: ArrayLike) -> np.ndarray:
    """A source action prior (A,) as float64, summing to 1: the frozen policy's mean action distribution on
    source steps, which the prior test compares each window's decisions with (docs/method.md, "The prior
    test"). ValueError unless it is 2 to MAX_ACTIONS finite positive numbers that sum to 1 (within
    ACTION_PRIOR_TOLERANCE: it may have travelled as float32)."""
    prior = np.asarray(values, dtype=np.float64)
    if prior.ndim != 1 or not 2 <= len(prior) <= MAX_ACTIONS:
        raise ValueError(
            f"an action prior is a vector of 2 to {MAX_ACTIONS} probabilities, got shape {list(prior.shape)}"
        )
    if not np.isfinite(prior).all() or (prior <= 0).any():
        raise ValueError("an action prior's probabilities must be finite and positive (no action at zero)")
    if abs(float(prior.sum()) - 1.0) > ACTION_PRIOR_TOLERANCE:
        raise ValueError(f"an action prior must sum to 1, got {float(prior.sum()):.6g}")
    return prior / prior.sum()


@dataclass(frozen=True)
class LibrarySpec:
    """What every asset of a library shares. dim = C, prompt_len = L."""

    dim: int
    prompt_len: int
    k_max: int = 32
    lam: float = 0.4
    tau: float = 0.7
    feature_space: str = ""
    merge_rule: MergeRule = "paper"

    def __post_init__(self) -> None:
        if self.dim < 1 or self.prompt_len < 1 or self.k_max < 1:
            raise ValueError("dim, prompt_len and k_max must be >= 1")
        if not (self.lam >= 0 and np.isfinite(self.lam)):
            raise ValueError("lam must be finite and >= 0")
        if self.merge_rule not in MERGE_RULES:
            raise ValueError(f"unknown merge rule {self.merge_rule!r}")

    @property
    def stats_dim(self) -> int:
        return 2 * self.dim

    @classmethod
    def from_mapping(cls, fields: Any) -> LibrarySpec:
        """The spec from any mapping or object carrying its fields (extra fields are ignored)."""
        get = fields.get if isinstance(fields, dict) else (lambda name: getattr(fields, name))
        values: dict[str, Any] = {name: get(name) for name in SPEC_FIELDS}
        return cls(**values)

    def as_dict(self) -> dict[str, Any]:
        return {name: getattr(self, name) for name in SPEC_FIELDS}

    def mismatch(self, other: LibrarySpec) -> str | None:
        """The first field that keeps other's assets out of this library, None if they fit.

        Assets move between libraries (merges, imports) only within one feature
        space and one shape; they are never reshaped. k_max, lam, tau and the merge
        rule are the receiving library's own.
        """
        return next((name for name in SHARED_FIELDS if getattr(self, name) != getattr(other, name)), None)


SPEC_FIELDS = ("dim", "prompt_len", "k_max", "lam", "tau", "feature_space", "merge_rule")
SHARED_FIELDS = ("feature_space", "dim", "prompt_len")


@dataclass
class Asset:
    """One reusable adaptation: prompt (L, C), stats (2C,) = [mean; std], uncertainty u >= 0.

    count: how many submissions this asset carries (1 + everything merged into it).
    """

    id: str
    prompt: np.ndarray
    stats: np.ndarray
    uncertainty: float
    count: int = 1
    agent_id: str | None = None


@dataclass(frozen=True)
class SubmitOutcome:
    action: Literal["added", "merged"]
    asset: Asset
    version: int


ServedBy = Literal["local", "remote", "cache", "none"]


@dataclass(frozen=True)
class Bridge:
    """A bridge answer, the one type from core through the wire to the client's step loop.

    weights: by asset id, in library order, every asset present (zeros included);
    empty (no weights) when the library has no assets, and then every tensor is None.
    prompt: P_b = sum_j w_j P_j, (L, C) float32; stats: Gamma_b = A w, (2C,);
    residual: W2(Gamma_t, Gamma_b); objective: J (docs/method.md, "The bridge");
    version: the library version it was computed on. served_by says who computed
    it: "local" (core in this process), "remote" (the server), "cache" (the
    client's synced copy) or "none" (empty); network_s is the time the client
    spent on the network for it.
    """

    weights: dict[str, float]
    prompt: np.ndarray | None
    stats: np.ndarray | None
    residual: float | None
    objective: float | None
    version: int
    served_by: ServedBy = "local"
    network_s: float = 0.0

    @property
    def empty(self) -> bool:
        return not self.weights

    @property
    def asset_ids(self) -> tuple[str, ...]:
        return tuple(self.weights)

    @property
    def weight_vector(self) -> np.ndarray:
        """(K,) float64, in asset_ids order."""
        return np.fromiter(self.weights.values(), dtype=np.float64, count=len(self.weights))

    @classmethod
    def nothing(cls, version: int) -> Bridge:
        """The answer of an empty library."""
        return cls({}, None, None, None, None, version, "none")


def new_asset_id() -> str:
    return uuid.uuid4().hex


@dataclass
class Library:
    """Assets in insertion order, a version bumped by every change, and the submissions accepted."""

    spec: LibrarySpec
    assets: list[Asset] = field(default_factory=list)
    source_stats: np.ndarray | None = None  # (M, 2C)
    source_actions: np.ndarray | None = None  # (A,) float64: the source's action prior (check_action_prior)
    version: int = 0
    submissions: int = 0
    # the statistics prepared for bridges (core.hull), kept current by every change below
    _hull: Hull | None = field(default=None, repr=False, compare=False)
    _hull_version: int = field(default=-1, repr=False, compare=False)
    # (version, (K, L, C) float32 prompts stacked) for a small library, made at its first bridge of
    # a version: stacking the support's prompts anew was a tenth of a server's CPU per bridge
    _stacked: tuple[int, np.ndarray] | None = field(default=None, repr=False, compare=False)
    # (version, asset ids, every id with weight 0.0) for the answer's weights: a bridge copies the zeros
    # and sets its support (building the mapping from every asset anew was a tenth of a K = 4,096 bridge)
    _zeros: tuple[int, list[str], dict[str, float]] | None = field(default=None, repr=False, compare=False)

    @property
    def size(self) -> int:
        return len(self.assets)

    def get(self, asset_id: str) -> Asset:
        for asset in self.assets:
            if asset.id == asset_id:
                return asset
        raise KeyError(asset_id)

    def stats_matrix(self) -> np.ndarray:
        """(K, 2C) float32 statistics in asset order."""
        if not self.assets:
            return np.zeros((0, self.spec.stats_dim), dtype=np.float32)
        return np.stack([a.stats for a in self.assets])

    # ---- changes -------------------------------------------------------------

    def submit(
        self,
        prompt: ArrayLike,
        stats: ArrayLike,
        uncertainty: float,
        *,
        count: int = 1,
        asset_id: str | None = None,
        agent_id: str | None = None,
    ) -> SubmitOutcome:
        """Insert below the budget, else average into the nearest asset (core.budget.merge_target;
        docs/method.md, "The budget").

        prompt: (L, C); stats: (2C,). count > 1 for assets that already carry
        several submissions (imports, library merges).
        """
        incoming = Asset(
            id=asset_id or new_asset_id(),
            prompt=np.asarray(prompt, dtype=np.float32).reshape(self.spec.prompt_len, self.spec.dim),
            stats=np.asarray(stats, dtype=np.float32).reshape(self.spec.stats_dim),
            uncertainty=float(uncertainty),
            count=int(count),
            agent_id=agent_id,
        )
        self.submissions = min(self.submissions + incoming.count, MAX_COUNT)
        hull = self.hull()  # its rows are the statistics matrix, kept current: nothing to stack per submission
        k = merge_target(hull.stats, self.spec.k_max, incoming.stats)
        if k is None:
            self.assets.append(incoming)
            hull.append(incoming.stats, incoming.uncertainty, limit=self.spec.k_max)
            return SubmitOutcome("added", incoming, self._bump())
        self.assets[k] = merged = merge_into(self.assets[k], incoming, self.spec.merge_rule)
        hull.replace(k, merged.stats, merged.uncertainty)
        return SubmitOutcome("merged", merged, self._bump(same_ids=True))  # a merge keeps the kept asset's id

    def applied(self, changes: Iterable[tuple[int | None, Asset]]) -> Library:
        """A copy with changes decided elsewhere applied in order, each one submission: (None, asset)
        appends, (k, asset) writes over asset k (the server's group commit makes the decisions of
        `submit` itself). The hull is copied and kept current, O(K C) once and O(C) per change, so
        bridges running on this library are untouched and the copy needs no rebuild."""
        copy = replace(self, assets=list(self.assets), _hull=None, _hull_version=-1, _stacked=None)
        if self._hull is not None and self._hull_version == self.version:
            copy._hull, copy._hull_version = self._hull.copy(), self.version
        for index, asset in changes:
            if index is None:
                copy.assets.append(asset)
                if copy._hull is not None:
                    copy._hull.append(asset.stats, asset.uncertainty, limit=self.spec.k_max)
            else:
                same = copy.assets[index].id == asset.id  # a merge keeps the id
                copy.assets[index] = asset
                if copy._hull is not None:
                    copy._hull.replace(index, asset.stats, asset.uncertainty)
            copy.submissions = min(copy.submissions + 1, MAX_COUNT)
            copy._bump(same_ids=index is not None and same)
        return copy

    def remove(self, asset_id: str) -> Asset:
        asset = self.get(asset_id)
        index = self.assets.index(asset)
        del self.assets[index]
        if self._hull is not None and self._hull_version == self.version:
            self._hull.delete(index)
        self._bump()
        return asset

    def set_k_max(self, k_max: int) -> int:
        """Change the budget; a lower one merges nearest pairs until it holds. Returns merges done."""
        self.spec = replace(self.spec, k_max=k_max)
        merges = 0
        if self.size > k_max:
            pairs = PairDistances(self.stats_matrix())
            slots: list[Asset | None] = list(self.assets)
            while self.size - merges > k_max:
                i, j = pairs.closest()
                kept, absorbed = slots[i], slots[j]
                assert kept is not None and absorbed is not None  # dead slots never win: their distances are inf
                slots[i], slots[j] = merge_into(kept, absorbed, self.spec.merge_rule), None
                pairs.merge(i, j, slots[i].stats)  # type: ignore[union-attr]
                merges += 1
            self.assets = [a for a in slots if a is not None]
        if merges:
            self._hull = None  # rebuilt at the next bridge
        self._bump()
        return merges

    def update_spec(self, **changes: Any) -> None:
        """Change lam, tau or merge_rule (k_max goes through set_k_max)."""
        k_max = changes.pop("k_max", None)
        self.spec = replace(self.spec, **changes)
        if k_max is not None:
            self.set_k_max(k_max)
        else:
            self._bump()

    def set_source_stats(self, layers: ArrayLike, actions: ArrayLike | None = None) -> None:
        """layers: (M, 2C); actions, if given, the source's action prior (A,) (check_action_prior), else the
        library's stays as it is."""
        prior = None if actions is None else check_action_prior(actions)
        self.source_stats = np.asarray(layers, dtype=np.float32).reshape(-1, self.spec.stats_dim)
        if prior is not None:
            self.source_actions = prior
        self._bump()

    def _bump(self, same_ids: bool = False) -> int:
        """The next version; a hull that was current and has seen the change stays current, and so does
        the zero mapping of the answers' weights when the change kept every asset's id (a merge)."""
        current = self._hull is not None and self._hull_version == self.version
        zeros = self._zeros
        self.version += 1
        if current:
            self._hull_version = self.version
        if same_ids and zeros is not None and zeros[0] == self.version - 1:
            self._zeros = (self.version, zeros[1], zeros[2])  # read only: each answer copies the dict
        return self.version

    # ---- bridges ---------------------------------------------------------------

    def bridge(self, target: ArrayLike, method: BridgeMethod = "exact", weights: WeightsShown = "all") -> Bridge:
        """Bridge for target statistics (2C,). K = 0 answers an empty Bridge; a non-finite target is a ValueError.
        weights: "all" lists every asset's weight in the library's order, "support" only the positive ones."""
        target = np.asarray(target, dtype=np.float64).reshape(self.spec.stats_dim)
        if not self.assets:
            check_finite_target(target)
            return Bridge.nothing(self.version)
        solution = self.hull().solve(target, self.spec.lam, method)
        return Bridge(
            weights=self._weights_by_id(solution.weights, weights == "all"),
            prompt=self._mixed_prompt(solution.weights),
            stats=solution.stats.astype(np.float32),
            residual=solution.residual,
            objective=solution.objective,
            version=self.version,
        )

    def _weights_by_id(self, weights: np.ndarray, everything: bool = True) -> dict[str, float]:
        """{asset id: w_j} for every asset in the library's order, or (everything False) for the support only."""
        zeros = self._zeros
        if zeros is None or zeros[0] != self.version:
            ids = [a.id for a in self.assets]
            zeros = self._zeros = (self.version, ids, dict.fromkeys(ids, 0.0))
        out, ids = zeros[2].copy() if everything else {}, zeros[1]
        support = np.flatnonzero(weights)
        for j, w in zip(support.tolist(), weights[support].tolist()):  # noqa: B905 - Python 3.9 (same index set)
            out[ids[j]] = w
        return out

    def _mixed_prompt(self, weights: np.ndarray) -> np.ndarray:
        """P_b = sum_j w_j P_j, float32 (L, C). Up to STACKED_PROMPTS_MAX_K assets, one float32
        product with a stack of every prompt kept per version (gathering the support's rows was a
        fresh allocation of up to a third of a megabyte per bridge, which cost more than the
        product; summing in float32 costs a few units in the last place of the float32 answer); a
        larger library sums its support's prompts only, in float64."""
        shape = (self.spec.prompt_len, self.spec.dim)
        if self.size > STACKED_PROMPTS_MAX_K:
            support = np.flatnonzero(weights)
            prompts = np.empty((len(support), shape[0] * shape[1]))  # float64: each row cast as it is copied
            for row, j in enumerate(support.tolist()):  # into one buffer: a fifth faster than np.stack
                prompts[row] = self.assets[j].prompt.reshape(-1)
            return (weights[support] @ prompts).reshape(shape).astype(np.float32)  # summed in float64
        stacked = self._stacked
        if stacked is None or stacked[0] != self.version:
            stacked = self._stacked = (self.version, np.stack([a.prompt.reshape(-1) for a in self.assets]))
        return (weights.astype(np.float32) @ stacked[1]).reshape(shape)

    def stacked_nbytes(self) -> int:
        """Memory held by the stack of prompts (core.Library._mixed_prompt), in bytes."""
        return 0 if self._stacked is None else self._stacked[1].nbytes

    def hull(self) -> Hull:
        """The statistics prepared for bridges at this version (built once, then kept current)."""
        if self._hull is None or self._hull_version != self.version:
            self._hull = Hull.of(self.stats_matrix(), [a.uncertainty for a in self.assets])
            self._hull_version = self.version
        return self._hull


def merge_into(kept: Asset, incoming: Asset, rule: MergeRule) -> Asset:
    """kept averaged with incoming (P, Gamma and u alike); kept's id, summed counts."""
    share = keep_share(rule, kept.count, incoming.count)
    return Asset(
        id=kept.id,
        prompt=blend(kept.prompt, incoming.prompt, share),
        stats=blend(kept.stats, incoming.stats, share),
        uncertainty=share * kept.uncertainty + (1.0 - share) * incoming.uncertainty,
        count=min(kept.count + incoming.count, MAX_COUNT),
        agent_id=kept.agent_id,
    )


def merge_libraries(target: Library, sources: Iterable[Library]) -> dict[str, int]:
    """Submit every source asset into target, heaviest first, under target's budget."""
    incoming = heaviest_first(a for lib in sources for a in lib.assets)
    tally = {"added": 0, "merged": 0}
    for asset in incoming:
        outcome = target.submit(
            asset.prompt, asset.stats, asset.uncertainty, count=asset.count, agent_id=asset.agent_id
        )
        tally[outcome.action] += 1
    return tally

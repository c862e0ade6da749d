"""The IDEA step loop (docs/method.md, "The paper's step loop") and the baselines behind the same interface.

Every agent has ``step(observation) -> StepResult`` (the action and a trace
record) and ``reset()`` (between episodes). IdeaAgent runs, at each step:

1. forward without prompt: tokens Z^(l), logits, Gamma_t; d_0 = sum_l alpha_l d^(l);
2. a bridge for Gamma_t from the library (empty library: random Gaussian prompt);
3. forward with P_b: d_p; covered if d_p < tau * d_0 -> act with P_b;
4. otherwise update alpha by the Fisher rule from step 1's tokens (step 1 made again
   with grad: the forward of a step that does not optimise builds no graph), optimise P
   from P_b for O AdamW steps, act with P*, and submit (P*, Gamma_t, u*).

AgentConfig's defaults are the paper's. The options beyond it (docs/method.md,
"Options beyond the paper") change the loop so:

- window W > 1: Gamma_t and the discrepancies pool the rows of the last W steps;
  a new prompt is optimised and submitted at most once per W steps, on the
  window's observations, and uncovered steps in between act unprompted;
- gate g: a bridge is used only if its residual W2 is at most g times the
  window's W2 to the source statistics (the library explains most of the shift);
  otherwise the agent abstains (acts unprompted, or adapts when adapt is on);
  with a gate the paper's d_p < tau d_0 test is not run;
- objective "entropy-kl": windowed entropy anchored by KL(pi_0 || pi_P);
- init "neutral": optimisation starts from a prompt fitted to change nothing
  (IdeaAgent(neutral_prompt=...)), not from a random Gaussian one;
- candidates (alignment mode, docs/method.md "Alignment and the acceptance test"): a non-empty
  tuple replaces the loop above. Every step is one forward with the asset chosen last; every
  `decide_every` steps the agent makes its candidates from the window's input moments (the
  closed-form alignment "align", a bridge from the library "bridge", the library's nearest asset
  unmixed "nearest"), scores each and the identity
  on the window's observations by a label-free test (one batched forward each), and acts with the
  best only if it beats the identity by `accept_margin`; an accepted alignment is shared as an
  input_map asset addressed by the window's input moments. A jump of those moments between the
  newest block and the rest of the window (`change`) restarts the window.
- reuse R > 1: the prompt a step acted with (a covered bridge's, or a new one) acts for
  the next R - 1 steps too, each one prompted forward and nothing else (no statistics, bridge
  or coverage test; those steps add no rows to the window). For a robot that stays in one
  environment for a while: a step then costs about one forward plus 1/R of a covered step.
"""

from __future__ import annotations

import time
from collections import deque
from collections.abc import Iterable
from dataclasses import asdict, dataclass, field, replace
from typing import Any, Literal, Protocol

import numpy as np
import torch

from assetbridge.core import Bridge, BridgeMethod, check_action_prior, stats_w2
from assetbridge.schemas.asset import checked_agent_id

from .adapt import (
    FisherMode,
    Objective,
    Optimised,
    decay_alpha,
    entropy,
    fisher_traces,
    layer_discrepancies,
    layer_moments,
    moment_discrepancies,
    optimise_prompt,
    optimise_window,
    update_alpha,
)
from .align import (
    ACCEPT_TESTS,
    IDENTITY,
    AcceptTest,
    Choice,
    Moments,
    alignment_map,
    candidate_readings,
    choose,
    paired_upper,
    score_candidates,
    step_probabilities,
    step_scores,
    window_score,
)
from .errors import AssetBridgeError
from .library import AssetLibrary, source_actions_of
from .policy import Policy, PolicyOutput, batch_layers, pair, policy_device

Weighting = Literal["fisher", "decay", "uniform"]


CANDIDATES = ("align", "bridge", "nearest", "refine")  # alignment mode's candidates besides the identity
LIBRARY_CANDIDATES = ("bridge", "nearest")  # those the library gives
OWN_CANDIDATES = ("align", "refine")  # those the agent makes itself (and shares when they act)


@dataclass
class AgentConfig:
    """Knobs of IdeaAgent; defaults follow the paper (tau and the bridge's lambda come from the library)."""

    tau: float | None = None  # coverage ratio; None: the library's
    beta: float = 0.1  # EMA rate of the layer weights
    steps: int = 50  # AdamW steps per new asset (O)
    lr: float = 3e-3
    weight_decay: float = 0.01
    fisher: FisherMode = "exact"
    weighting: Weighting = "fisher"  # fisher | decay (baseline) | uniform
    bridge_method: BridgeMethod = "exact"
    init_scale: float = 0.02  # std of the random prompt for the first asset
    adapt: bool = True  # False: use the library only, never optimise or submit
    keep_decision: float = 0.0  # > 0: KL to the unprompted decision during optimisation (not in the paper)
    seed: int = 0
    # ---- beyond the paper (docs/method.md); the defaults above and here reproduce the paper
    window: int = 1  # W: statistics over the last W steps; one prompt optimised per W steps
    gate: float | None = None  # use a bridge only if residual <= gate * W2(window, source); None: paper's test
    objective: Objective = "discrepancy"  # discrepancy (paper) | entropy-kl
    kl_weight: float = 1.0  # weight of KL(pi_0 || pi_P) in the entropy-kl objective
    init: Literal["random", "neutral"] = "random"  # start of a new prompt when there is no bridge
    reuse: int = 1  # R: the prompt a step acted with acts for the next R - 1 steps (one forward each)
    # True: a covered step tests and acts with the bridge of the statistics up to the step before (one step
    # behind), so its unprompted and prompted forwards run as one batch (HookedPolicy.pair) where the policy can
    pipeline: bool = False
    # ---- alignment mode (docs/method.md, "Alignment and the acceptance test"); () keeps the loop above
    # of "align", "bridge" and "nearest" (the library's one asset nearest the window's moments, unmixed):
    # what the test weighs against the identity
    candidates: tuple[str, ...] = ()
    # entropy | confidence | prior (the mean entropy plus the window's mean decision's KL from the source's,
    # IdeaAgent(source_actions=...); a fixed action set) | off (act with the first candidate, untested)
    accept: AcceptTest = "entropy"
    accept_margin: float = 0.0  # a candidate must score below (1 - margin) x the identity's
    # z > 0: and its mean per-step gain over the identity, on the same steps, must stay below zero at
    # mean + z x its standard error (align.paired_upper): a gain the window's noise could make is not taken
    accept_z: float = 0.0
    # n > 1: the test weighs each candidate by its mean gap to the identity's score over its last n decisions
    # since the window last restarted (this one included), not this window's alone: a sequential decision
    # that one noisy window cannot overturn (docs/method.md, "Evidence over several decisions")
    accept_memory: int = 1
    # True: the test scores each candidate on the steps where it acted (the last align_window of them), not
    # on the window's: a candidate not yet tried since the last restart acts for decide_every steps first,
    # and every ONPOLICY_RECHECK-th decision the runner-up acts for one block so its evidence stays current
    # (docs/method.md, "Judged on its own steps"). No extra forward: the scores are the acting forward's.
    accept_onpolicy: bool = False
    # True: a library candidate (bridge, nearest) acts only where no candidate of the agent's own (align,
    # refine) passes the test; False: the lowest score of all that pass
    prefer_own: bool = False
    decide_every: int = 8  # steps between decisions
    align_window: int = 32  # steps whose input rows make the moments and whose observations the test scores
    # "window": the moments are the last align_window steps'; "running": every step's since the last restart
    # (a detected change, or reset) up to RUNNING_STEPS, while the test still scores the last align_window
    align_moments: Literal["window", "running"] = "window"
    align_shrink: float = 1.0  # 1: the source's moments exactly; s: s of the way; 0: the identity
    # False: the alignment never lowers a channel's std, only raises it and moves its mean (align.alignment_map)
    align_attenuate: bool = True
    change: float | None = None  # restart the window when W2(block, rest) > change * W2(rest, source)
    # with change: also check for a change every this many steps between decisions (the block: these steps),
    # and on one restart and decide at once; None: only at decisions (the block: decide_every steps)
    change_every: int | None = None
    # "refine": the alignment sharpened by refine_steps AdamW steps of entropy + kl_weight x KL to the
    # alignment's own decisions, on the window but its newest decide_every steps; it is scored only if it
    # beats the alignment on those held-out steps (docs/method.md, "A refinement the test can trust")
    refine_steps: int = 5
    refine_lr: float = 1e-2
    refine_every: int = 1  # optimise at most every this many decisions; between, the last offset carries over
    refine_fit: int = 24  # the refinement is fitted on at most this many steps before the held-out ones
    share: bool = True  # submit accepted alignments to the library

    def __post_init__(self) -> None:
        if self.window < 1:
            raise ValueError(f"window must be >= 1, got {self.window}")
        if self.reuse < 1:
            raise ValueError(f"reuse must be >= 1, got {self.reuse}")
        if self.gate is not None and not self.gate > 0:
            raise ValueError(f"gate must be > 0 or None, got {self.gate}")
        if self.objective not in ("discrepancy", "entropy-kl"):
            raise ValueError(f"objective must be 'discrepancy' or 'entropy-kl', got {self.objective!r}")
        if self.init not in ("random", "neutral"):
            raise ValueError(f"init must be 'random' or 'neutral', got {self.init!r}")
        unknown = [c for c in self.candidates if c not in CANDIDATES]
        if unknown:
            raise ValueError(f"candidates must be among {CANDIDATES}, got {unknown}")
        if self.accept not in ACCEPT_TESTS:
            raise ValueError(f"accept must be one of {ACCEPT_TESTS}, got {self.accept!r}")
        if not 0.0 <= self.accept_margin < 1.0:
            raise ValueError(f"accept_margin must be in [0, 1), got {self.accept_margin}")
        if not (np.isfinite(self.accept_z) and self.accept_z >= 0.0):
            raise ValueError(f"accept_z must be a finite number >= 0, got {self.accept_z}")
        if self.accept_onpolicy and (self.accept == "off" or self.accept_z > 0 or self.accept_memory > 1):
            raise ValueError("accept_onpolicy needs a test (not 'off') and neither accept_z nor accept_memory")
        if self.accept_onpolicy and "refine" in self.candidates:
            raise ValueError("accept_onpolicy does not judge a refinement (it is scored on steps it never saw)")
        if self.accept == "prior" and self.accept_z > 0:
            raise ValueError("accept_z needs a test scored step by step; the prior test scores a window whole")
        if self.accept_memory < 1:
            raise ValueError(f"accept_memory must be >= 1, got {self.accept_memory}")
        if self.decide_every < 1 or self.align_window < self.decide_every:
            raise ValueError(f"need 1 <= decide_every <= align_window, got {self.decide_every} and {self.align_window}")
        if self.align_moments not in ("window", "running"):
            raise ValueError(f"align_moments must be 'window' or 'running', got {self.align_moments!r}")
        if not 0.0 <= self.align_shrink <= 1.0:
            raise ValueError(f"align_shrink must be in [0, 1], got {self.align_shrink}")
        if self.change is not None and not self.change > 0:
            raise ValueError(f"change must be > 0 or None, got {self.change}")
        if self.change_every is not None and not 1 <= self.change_every <= self.decide_every:
            raise ValueError(f"change_every must be None or in [1, decide_every], got {self.change_every}")
        if "refine" in self.candidates and "align" not in self.candidates:
            raise ValueError("candidate 'refine' starts from the alignment: candidates must hold 'align' too")
        if min(self.refine_steps, self.refine_every, self.refine_fit) < 1 or not self.refine_lr > 0:
            raise ValueError(
                f"need refine_steps, refine_every and refine_fit >= 1 and refine_lr > 0, got {self.refine_steps}, "
                f"{self.refine_every}, {self.refine_fit} and {self.refine_lr}"
            )


RUNNING_STEPS = 4096  # the most steps running moments hold (a restart on a detected change empties them)
ONPOLICY_RECHECK = 4  # accept_onpolicy: every this many decisions the runner-up acts for one block

# Our unsupervised default for a policy with an embed point (docs/method.md, "Alignment and the acceptance
# test"): half-way alignment of the input embeddings, bridges from the library, the window's mean entropy as
# the test, decisions every 8 steps over 32, the window restarted on a jump of its moments. Chosen on
# BabyAI-C's val domains (reports/babyai_align_probe.md); the source statistics need the input moments
# (adapt.source_stats(..., window=32, inputs=True)). The held-out refinement of the alignment (candidate
# "refine") gained on val but is not in it: with it the default cost 3.1x a plain forward on DigitNav-C
# against the 3x goal (docs/method.md, "A refinement the test can trust").
UNSUPERVISED = AgentConfig(
    candidates=("align", "bridge"),
    accept="entropy",
    align_shrink=0.5,
    decide_every=8,
    align_window=32,
    change=1.0,
)
# The default with the refinement, as measured (3 AdamW steps on 8 steps, optimised every 16 decisions at most).
UNSUPERVISED_REFINED = replace(
    UNSUPERVISED, candidates=("align", "bridge", "refine"), refine_steps=3, refine_every=16, refine_fit=8
)


@dataclass
class StepTrace:
    """What one step did and what it cost (seconds)."""

    step: int
    action: int
    candidates: int
    skipped: str | None = None
    covered: bool | None = None
    d0: float | None = None
    dp: float | None = None
    d_star: float | None = None
    gate: float | None = None  # residual W2 / the window's W2 to the source (with AgentConfig.gate)
    abstained: bool = False  # the gate refused the bridge: acted unprompted
    reused: bool = False  # acted with an earlier step's prompt (AgentConfig.reuse), nothing else computed
    chosen: str | None = None  # alignment mode: the candidate acted with (identity, align, bridge, ...)
    scores: dict[str, float] = field(default_factory=dict)  # alignment mode, decision steps: each candidate's
    bar: float | None = None  # the score a candidate had to beat at this decision
    # AgentConfig.accept_z > 0: each candidate's paired upper bound on its gain over the identity (< 0 passes)
    upper: dict[str, float] = field(default_factory=dict)
    restarted: bool = False  # the window was restarted at this step (a change of environment)
    # AgentConfig.accept_memory > 1: each candidate's mean gap to the identity's score over the decisions
    # the test weighed (this one's gap is scores[k] - scores["identity"]); the choice is made on these
    pooled: dict[str, float] = field(default_factory=dict)
    # alignment mode with 'refine': the alignment's and the refinement's scores on the held-out steps
    refine_held: tuple[float, float] | None = None
    bridge_weights: dict[str, float] = field(default_factory=dict)
    bridge_served_by: str | None = None
    library_version: int | None = None
    optimised: bool = False
    submitted: str | None = None
    uncertainty: float | None = None
    alpha: list[float] = field(default_factory=list)
    forward_s: float = 0.0
    network_s: float = 0.0
    optimisation_s: float = 0.0
    total_s: float = 0.0

    def as_dict(self) -> dict[str, Any]:
        return asdict(self)

    @property
    def from_library(self) -> bool:
        """The step acted with an asset the library gave: a chosen bridge or nearest asset (alignment
        mode), or a covered bridge (the step loop; a step reusing an earlier prompt is not counted)."""
        if self.chosen is not None:
            return self.chosen in LIBRARY_CANDIDATES
        return bool(self.covered) and not self.optimised and not self.reused


@dataclass
class StepResult:
    action: int
    trace: StepTrace


class Agent(Protocol):
    """What runs a robot's steps: SourceAgent, TentAgent, IdeaAgent, or anyone's own with these two
    methods (the benchmarks' runners take any of them)."""

    def reset(self) -> None:
        """A new episode begins."""
        ...

    def step(self, observation: Any) -> StepResult:
        """Act on one observation."""
        ...


class SourceAgent:
    """No adaptation: the frozen policy as trained."""

    name = "source"

    def __init__(self, policy: Policy) -> None:
        self.policy = policy
        self._step = 0

    def step(self, observation: Any) -> StepResult:
        start = time.perf_counter()
        with torch.no_grad():
            logits = self.policy(observation, None).logits
        trace = StepTrace(self._step, int(torch.argmax(logits)), int(logits.shape[0]))
        trace.forward_s = trace.total_s = time.perf_counter() - start
        self._step += 1
        return StepResult(trace.action, trace)

    def reset(self) -> None:
        pass


class TentAgent:
    """Tent (Wang et al., 2021): one entropy-minimisation step per observation on the
    LayerNorm affine parameters of the given modules; acts on the forward before
    the update. reset_each_episode restores the parameters in reset()."""

    name = "tent"

    def __init__(
        self, policy: Policy, modules: Iterable[torch.nn.Module], lr: float = 1e-3, reset_each_episode: bool = False
    ) -> None:
        self.policy = policy
        self.params = [
            p
            for m in modules
            for layer in m.modules()
            if isinstance(layer, torch.nn.LayerNorm)
            for p in layer.parameters()
        ]
        if not self.params:
            raise ValueError("Tent needs LayerNorm layers in the given modules")
        self._initial = [p.detach().clone() for p in self.params]
        self.optimiser = torch.optim.Adam(self.params, lr=lr, betas=(0.9, 0.999))
        self._initial_state = self.optimiser.state_dict()
        self.reset_each_episode = reset_each_episode
        self._step = 0

    def step(self, observation: Any) -> StepResult:
        start = time.perf_counter()
        for p in self.params:
            p.requires_grad_(True)
        logits = self.policy(observation, None).logits
        logp = torch.log_softmax(logits, dim=-1)
        loss = -(logp.exp() * logp).sum()
        self.optimiser.zero_grad(set_to_none=True)
        loss.backward()
        self.optimiser.step()
        trace = StepTrace(self._step, int(torch.argmax(logits.detach())), int(logits.shape[0]))
        trace.uncertainty = float(loss.detach())
        trace.total_s = time.perf_counter() - start
        self._step += 1
        return StepResult(trace.action, trace)

    def reset(self) -> None:
        if self.reset_each_episode:
            with torch.no_grad():
                for p, p0 in zip(self.params, self._initial, strict=True):
                    p.copy_(p0)
            self.optimiser.load_state_dict(self._initial_state)


class IdeaAgent:
    """IDEA on one robot: bridges from the shared library, new assets where it does not cover."""

    def __init__(
        self,
        policy: Policy,
        library: AssetLibrary,
        source: np.ndarray | None = None,
        config: AgentConfig | None = None,
        agent_id: str | None = None,
        name: str = "idea",
        neutral_prompt: np.ndarray | None = None,
        source_actions: np.ndarray | None = None,
    ) -> None:
        self.policy = policy
        self.library = library
        self.config = config or AgentConfig()
        self.agent_id = checked_agent_id(agent_id)
        self.name = name
        source = source if source is not None else library.source_stats()
        if source is None:
            raise ValueError("IdeaAgent needs source statistics: pass source= or put them in the library")
        # Every tensor the agent makes lives on the policy's device (docs/method.md, "Devices
        # and precision"): the source statistics and the neutral prompt there; alpha, read every
        # step, on the CPU with the step's M discrepancies.
        self.device = policy_device(policy)
        self.source_stats = np.asarray(source, dtype=np.float64)
        self.source_inputs: np.ndarray | None = None
        if self.config.candidates:
            if getattr(policy, "embed", None) is None:
                raise ValueError("alignment mode (AgentConfig.candidates) needs a policy with an embed point")
            if self.source_stats.shape != (policy.num_layers + 1, 2 * policy.dim):
                raise ValueError(
                    f"alignment mode needs source statistics with the input moments first: shape "
                    f"{(policy.num_layers + 1, 2 * policy.dim)} (adapt.source_stats(..., inputs=True)), "
                    f"got {self.source_stats.shape}"
                )
            self.source_inputs, self.source_stats = self.source_stats[0], self.source_stats[1:]
        if self.source_stats.shape != (policy.num_layers, 2 * policy.dim):
            raise ValueError(
                f"source statistics have shape {self.source_stats.shape}, expected {(policy.num_layers, 2 * policy.dim)}"
            )
        self.source = torch.as_tensor(self.source_stats, dtype=torch.float64, device=self.device)
        # the source's action prior (A,), for the prior test: align.source_prior of the frozen policy's
        # decisions on source steps (adapt.source_actions)
        # (given, else the library's where the prior test needs it, as the source statistics are)
        self.source_actions: np.ndarray | None = None
        prior_test = self.config.accept == "prior" and bool(self.config.candidates)
        if source_actions is None and prior_test:
            source_actions = source_actions_of(library)
        if source_actions is not None:
            try:
                self.source_actions = check_action_prior(np.asarray(source_actions, np.float64).reshape(-1))
            except ValueError as exc:
                raise ValueError(f"source_actions: {exc} (align.source_prior makes one)") from None
        if prior_test and self.source_actions is None:
            raise ValueError(
                "AgentConfig(accept='prior') needs the source's action prior: IdeaAgent(source_actions=...) "
                "(adapt.source_actions), or a library that holds one (set_source_stats(layers, actions))"
            )
        if self.config.init == "neutral" and neutral_prompt is None:
            raise ValueError("AgentConfig(init='neutral') needs IdeaAgent(neutral_prompt=...)")
        self.neutral_prompt = (
            None
            if neutral_prompt is None
            else torch.as_tensor(np.asarray(neutral_prompt), dtype=torch.float64, device=self.device)
        )
        m = policy.num_layers
        self.alpha = (
            decay_alpha(m)
            if self.config.weighting == "decay"
            else torch.full((m,), 1.0 / m, dtype=torch.float64, device="cpu")
        )
        self.generator = torch.Generator().manual_seed(self.config.seed)  # CPU: the same draws on every device
        self._step = 0
        self._window: deque[tuple[Any, list[torch.Tensor]]] = deque(maxlen=self.config.window)
        self._since_optimised = self.config.window  # the first uncovered step may optimise
        self._reused: tuple[torch.Tensor, int] | None = None  # (prompt, steps it may still act for)
        # pipeline: the bridge of the last step's statistics, which the next step tests and acts with
        # (its prompt, and its residual's ratio to the window's W2 from the source for the gate)
        self._ahead: tuple[torch.Tensor, float] | None = None
        # alignment mode: the window's input moments and observations, and the asset acted with
        running = self.config.align_moments == "running"
        self._moments = Moments(policy.dim, RUNNING_STEPS if running else self.config.align_window)
        self._observed: deque[Any] = deque(maxlen=self.config.align_window)
        # the identity's score of each observation in the window (the frozen policy's never changes):
        # from the step's own forward when it acted unprompted, else computed once at the next decision
        self._plain_scores: deque[float | None] = deque(maxlen=self.config.align_window)
        # the prior test: the identity's action distribution of each observation, kept beside its score
        self._plain_probs: deque[np.ndarray | None] = deque(maxlen=self.config.align_window)
        self._acting: tuple[str, torch.Tensor | None] = (IDENTITY, None)
        self._since_decision = 0
        self._since_check = 0  # steps since the last check for a change (AgentConfig.change_every)
        self._since_shared = self.config.align_window
        # "refine": the last refinement's offset from its alignment, and the decisions it has served
        self._refined: tuple[torch.Tensor, int] | None = None
        # accept_memory: each candidate's score gaps to the identity at its last decisions since a restart
        self._gaps: dict[str, deque[float]] = {}
        # accept_onpolicy: each candidate's (score, action distribution) on the steps it acted, since a restart
        self._own: dict[str, deque[tuple[float, np.ndarray | None]]] = {}
        self._decisions = 0

    @property
    def acting(self) -> tuple[str, np.ndarray | None]:
        """Alignment mode: the candidate the agent acts with now (its name, and its asset as a (4, C)
        array; None for the identity)."""
        name, asset = self._acting
        return name, None if asset is None else asset.detach().cpu().numpy()

    @property
    def tau(self) -> float:
        return self.config.tau if self.config.tau is not None else self.library.spec.tau

    def reset(self) -> None:
        pass  # alpha, the window and the library persist across episodes (the robot stays where it is)

    def forget(self) -> None:
        """Drop the window (call it when the robot is known to have moved to another environment)."""
        self._window.clear()
        self._since_optimised = self.config.window
        self._reused = None
        self._ahead = None
        self._moments.clear()
        self._observed.clear()
        self._plain_scores.clear()
        self._plain_probs.clear()
        self._acting, self._since_decision, self._since_check = (IDENTITY, None), 0, 0
        self._refined = None
        self._gaps.clear()
        self._own.clear()

    def step(self, observation: Any) -> StepResult:
        start = time.perf_counter()
        cfg = self.config
        if cfg.candidates:
            return self._align_step(observation, start)
        if self._reused is not None:
            return self._reuse_step(observation, start)
        if cfg.pipeline and self._ahead is not None:
            return self._pipelined_step(observation, start)
        with torch.no_grad():  # 1. no prompt; no graph (a covered step needs none: 0.6 of a 2.6 ms forward)
            plain = self.policy(observation, None)
        trace = self._opened(observation, plain, start)
        if trace.candidates < 2:
            trace.skipped = "fewer than 2 candidates: no statistics, the decision is forced"
            return self._finish(trace, plain.logits, start)
        target, d0, _ = self._discrepancies([layers for _, layers in self._window])
        trace.d0 = d0

        bridge = self._bridge(target, trace)  # 2.
        self._look_ahead(bridge, target)
        usable = bridge is not None and bridge.prompt is not None
        if bridge is not None and usable and cfg.gate is not None:
            gate = float(bridge.residual or 0.0) / max(float(stats_w2(target, self.source_stats[-1])), 1e-12)
            trace.gate = gate
            usable = gate <= cfg.gate
            trace.abstained = not usable
        prompt_b = None
        if bridge is not None and usable:
            prompt_b = torch.as_tensor(bridge.prompt, dtype=torch.float64, device=self.device)
            with torch.no_grad():
                bridged = self.policy(observation, prompt_b)  # 3.
            if cfg.gate is None:
                trace.dp = self._discrepancy(self._prompted_window(bridged, prompt_b))
                trace.covered = trace.dp < self.tau * d0
            else:
                trace.covered = True  # the gate is the coverage test
            if trace.covered or not cfg.adapt or self._since_optimised < cfg.window:
                if trace.covered:
                    self._keep(prompt_b)
                return self._finish(trace, bridged.logits, start)
            init = prompt_b
        else:
            trace.covered = False
            if not cfg.adapt or self._since_optimised < cfg.window:
                return self._finish(trace, plain.logits, start)
            init = self._fresh_prompt()

        return self._optimise_step(observation, init, target, trace, start)

    def _optimise_step(
        self, observation: Any, init: torch.Tensor, target: np.ndarray, trace: StepTrace, start: float
    ) -> StepResult:
        """4-6: a new asset from init on this step's window, acted with and submitted."""
        cfg = self.config
        self._ahead = None  # the next step bridges afresh: the library has the new asset
        if cfg.weighting == "fisher":  # 4. the same forward again, with grad, for the Fisher traces
            plain = self.policy(observation, None)
            traces = fisher_traces(plain.logits, plain.layers, cfg.fisher, self.generator)
            self.alpha = update_alpha(self.alpha, traces.double().cpu(), cfg.beta)
            trace.alpha = self.alpha.tolist()
        opt_start = time.perf_counter()
        optimised = self._optimise(observation, init)
        self._since_optimised = 0
        trace.optimisation_s = time.perf_counter() - opt_start
        trace.optimised, trace.d_star = True, optimised.losses[-1]
        with torch.no_grad():
            adapted = self.policy(observation, optimised.prompt)
        trace.uncertainty = entropy(adapted.logits)
        self._keep(optimised.prompt)
        net_start = time.perf_counter()
        try:
            trace.submitted = self.library.submit(
                optimised.prompt.float().cpu().numpy(), target, trace.uncertainty, agent_id=self.agent_id
            )
        except AssetBridgeError as exc:  # a RemoteLibrary without spool: act anyway
            trace.submitted = f"failed: {exc.__class__.__name__}"
        trace.network_s += time.perf_counter() - net_start
        return self._finish(trace, adapted.logits, start)

    def _look_ahead(self, bridge: Bridge | None, target: np.ndarray) -> None:
        """pipeline: keep this step's bridge for the next step to test and act with."""
        if not self.config.pipeline:
            return
        if bridge is None or bridge.prompt is None:
            self._ahead = None
            return
        gate = float(bridge.residual or 0.0) / max(float(stats_w2(target, self.source_stats[-1])), 1e-12)
        self._ahead = (torch.as_tensor(bridge.prompt, dtype=torch.float64, device=self.device), gate)

    def _opened(self, observation: Any, plain: PolicyOutput, start: float) -> StepTrace:
        """A new step's trace after its unprompted forward, the observation's statistics in the window."""
        trace = StepTrace(self._step, 0, int(plain.logits.shape[0]), alpha=self.alpha.tolist())
        trace.forward_s = time.perf_counter() - start
        self._step += 1
        self._since_optimised += 1
        self._window.append((observation, [t.detach().double() for t in plain.layers]))
        return trace

    def _pipelined_step(self, observation: Any, start: float) -> StepResult:
        """A step of the pipeline: the unprompted and the prompted forward (the last step's bridge) in one
        call, the coverage test on them, then this step's bridge for the next; optimises as a step does."""
        cfg = self.config
        assert self._ahead is not None
        prompt_b, gate = self._ahead
        with torch.no_grad():
            plain, bridged = pair(self.policy, observation, prompt_b)
        trace = self._opened(observation, plain, start)
        if trace.candidates < 2:
            trace.skipped = "fewer than 2 candidates: no statistics, the decision is forced"
            return self._finish(trace, plain.logits, start)
        window = [layers for _, layers in self._window]
        if cfg.gate is None:  # both discrepancies and the target in one reduction
            target, trace.d0, trace.dp = self._discrepancies(window, self._prompted_window(bridged, prompt_b))
            trace.covered = trace.dp < self.tau * trace.d0
        else:
            target, trace.d0, _ = self._discrepancies(window)
            trace.gate = gate
            trace.covered = gate <= cfg.gate
            trace.abstained = not trace.covered
        self._look_ahead(self._bridge(target, trace), target)  # this step's bridge, for the next step
        if trace.covered:
            self._keep(prompt_b)
            return self._finish(trace, bridged.logits, start)
        if not cfg.adapt or self._since_optimised < cfg.window:
            return self._finish(trace, plain.logits if cfg.gate is not None else bridged.logits, start)
        init = self._ahead[0] if self._ahead is not None else self._fresh_prompt()
        return self._optimise_step(observation, init, target, trace, start)

    def _align_step(self, observation: Any, start: float) -> StepResult:
        """One step of alignment mode: a forward with the asset chosen last (it also reads the input rows,
        unmapped); at a decision step the choice is made again and, if it changed, the step re-run."""
        name, asset = self._acting
        with torch.no_grad():
            out = self.policy(observation, asset)
        trace = StepTrace(self._step, 0, int(out.logits.shape[0]), alpha=self.alpha.tolist())
        trace.forward_s = time.perf_counter() - start
        self._step += 1
        if out.inputs is None:
            raise ValueError(
                "alignment mode needs the policy's input rows (PolicyOutput.inputs): give it an embed point"
            )
        self._moments.add(out.inputs)
        self._observed.append(observation)
        plain = asset is None and self.config.accept != "off"
        self._plain_scores.append(step_scores([out.logits], self.config.accept)[0] if plain else None)
        if self.config.accept == "prior":
            assert self.source_actions is not None  # checked when made
            if out.logits.numel() != len(self.source_actions):
                raise ValueError(
                    f"the prior test needs a fixed set of actions: this step has {out.logits.numel()}, the source "
                    f"prior {len(self.source_actions)} (use accept='entropy' for a policy that picks among candidates)"
                )
            self._plain_probs.append(step_probabilities([out.logits])[0] if plain else None)
        self._since_decision += 1
        self._since_shared += 1
        cfg = self.config
        decide = self._since_decision >= cfg.decide_every
        if not decide and cfg.change is not None and cfg.change_every is not None:
            self._since_check += 1
            if self._since_check >= cfg.change_every:  # a change between decisions: restart and decide now
                self._since_check = 0
                decide = self._restart_on_change(cfg.change_every, trace)
        if trace.candidates >= 2 and decide:
            self._decide(trace)
            if self._acting[0] != name:
                with torch.no_grad():
                    out = self.policy(observation, self._acting[1])
        trace.chosen = self._acting[0]
        trace.covered = self._acting[1] is not None
        if cfg.accept_onpolicy:  # the step's own decision, under the candidate that made it
            probabilities = step_probabilities([out.logits])[0] if cfg.accept == "prior" else None
            own = self._own.setdefault(self._acting[0], deque(maxlen=cfg.align_window))
            own.append((step_scores([out.logits], cfg.accept)[0], probabilities))
        return self._finish(trace, out.logits, start)

    def _decide(self, trace: StepTrace) -> None:
        cfg = self.config
        assert self.source_inputs is not None  # alignment mode has them (checked when made)
        self._since_decision = self._since_check = 0
        if not trace.restarted:
            self._restart_on_change(cfg.decide_every, trace)
        target = self._moments.stats()
        candidates: dict[str, torch.Tensor | None] = {IDENTITY: None}
        if "align" in cfg.candidates and target is not None:
            candidates["align"] = torch.as_tensor(
                alignment_map(target, self.source_inputs, cfg.align_shrink, cfg.align_attenuate),
                dtype=torch.float64,
                device=self.device,
            )
        if "refine" in cfg.candidates and cfg.adapt and "align" in candidates:
            refined = self._refine(candidates["align"], trace)
            if refined is not None:
                candidates["refine"] = refined
        for name, method in (("bridge", cfg.bridge_method), ("nearest", "nearest")):
            if name not in cfg.candidates or target is None:
                continue
            # (the trace records the mixed bridge's weights where both are asked for)
            bridge = self._bridge(
                target.astype(np.float32), trace, method, record=name == "bridge" or "bridge" not in cfg.candidates
            )
            if bridge is not None and bridge.prompt is not None and np.abs(bridge.prompt).max() > 0:
                # (a bridge to the identity alone, a library's neutral asset, is the identity: not scored twice)
                candidates[name] = torch.as_tensor(bridge.prompt, dtype=torch.float64, device=self.device)
        tested = True  # the choice is the test's (accept_onpolicy also tries candidates out, untested)
        if cfg.accept_onpolicy:
            scores, choice, tested = self._onpolicy_choice(candidates)
        else:
            scores = {k: float("nan") for k in candidates} if cfg.accept == "off" else self._scores(candidates, trace)
            upper = trace.upper if cfg.accept_z > 0 else None
            weighed = self._pooled(scores, trace) if cfg.accept_memory > 1 and cfg.accept != "off" else scores
            choice = choose(weighed, cfg.accept_margin, cfg.accept, upper, OWN_CANDIDATES if cfg.prefer_own else ())
        self._acting = (choice.chosen, candidates[choice.chosen])
        trace.scores, trace.bar = scores, choice.bar
        if (
            tested
            and choice.chosen in OWN_CANDIDATES
            and cfg.share
            and self._since_shared >= cfg.align_window
            and target is not None
        ):
            self._share(candidates[choice.chosen], target, scores[choice.chosen], trace)

    def _onpolicy_choice(self, candidates: dict[str, torch.Tensor | None]) -> tuple[dict[str, float], Choice, bool]:
        """accept_onpolicy: each candidate's score on its own steps since the last restart (NaN for one with
        fewer than decide_every of them). One not tried enough acts next; else the test's choice, except at
        every ONPOLICY_RECHECK-th decision, where the best of the others acts for one block. Also whether
        the choice is the test's (a try-out is not: it is never shared)."""
        cfg = self.config
        scores: dict[str, float] = {}
        for name in candidates:
            own = self._own.get(name, ())
            if len(own) < cfg.decide_every:
                scores[name] = float("nan")
                continue
            values = np.array([v for v, _ in own], np.float64)
            probabilities = np.array([p for _, p in own]) if cfg.accept == "prior" else None
            scores[name] = window_score(values, cfg.accept, probabilities, self.source_actions)
        untried = [k for k, v in scores.items() if not np.isfinite(v)]
        if untried:  # (the identity acts first, so it is tried at the first decision)
            return scores, Choice(untried[0], dict(scores), float("nan")), False
        choice = choose(scores, cfg.accept_margin, cfg.accept)
        self._decisions += 1
        if self._decisions % ONPOLICY_RECHECK == 0 and len(scores) > 1:
            runner = min((k for k in scores if k != choice.chosen), key=lambda k: scores[k])
            return scores, Choice(runner, choice.scores, choice.bar), False
        return scores, choice, True

    def _pooled(self, scores: dict[str, float], trace: StepTrace) -> dict[str, float]:
        """The scores the test weighs with accept_memory: the identity's, and for each other candidate the
        identity's plus its mean gap to it over its last accept_memory decisions since a restart (this one
        included). The gaps are remembered per candidate name: the alignment of one environment is
        recomputed at each decision, but it is the same kind of map of the same rows."""
        plain = scores[IDENTITY]
        weighed = dict(scores)
        for name, score in scores.items():
            if name != IDENTITY and np.isfinite(score) and np.isfinite(plain):  # (a NaN fails the test as it is)
                gaps = self._gaps.setdefault(name, deque(maxlen=self.config.accept_memory))
                gaps.append(score - plain)
                trace.pooled[name] = float(np.mean(gaps))
                weighed[name] = plain + trace.pooled[name]
        return weighed

    def _restart_on_change(self, block: int, trace: StepTrace) -> bool:
        """Restart the window from its newest `block` steps if they look like another environment than the
        steps before them (AgentConfig.change); whether it restarted."""
        cfg = self.config
        assert self.source_inputs is not None  # alignment mode has them (checked when made)
        if cfg.change is None or not self._moments.changed(block, cfg.change, self.source_inputs):
            return False
        self._moments.keep_last(block)
        while len(self._observed) > block:
            self._observed.popleft()
            self._plain_scores.popleft()
            if self._plain_probs:
                self._plain_probs.popleft()
        trace.restarted = True
        self._refined = None  # a refinement of the last environment's alignment
        self._gaps.clear()  # and the evidence about the last environment's candidates
        self._own.clear()
        return True

    def _refine(self, aligned: torch.Tensor | None, trace: StepTrace) -> torch.Tensor | None:
        """The alignment sharpened on the window's older steps (entropy + KL to the alignment's decisions).
        It is optimised at most every refine_every decisions; in between, the last refinement's offset
        from its alignment is added to the new alignment. _scores keeps it only if it beats the alignment
        on the newest decide_every steps, which no refinement has seen. It is fitted on the refine_fit steps
        before those."""
        cfg = self.config
        if aligned is None or len(self._observed) <= cfg.decide_every or cfg.accept == "off":
            return None
        if self._refined is not None and self._refined[1] < cfg.refine_every:
            offset, age = self._refined
            self._refined = (offset, age + 1)
            return aligned + offset
        start = time.perf_counter()
        refined = optimise_window(
            self.policy,
            list(self._observed)[: -cfg.decide_every][-cfg.refine_fit :],
            aligned,
            self.source,
            self.alpha.to(self.device),
            "entropy-kl",
            cfg.refine_steps,
            cfg.refine_lr,
            0.0,
            cfg.kl_weight,
            anchor=aligned,
        ).prompt
        self._refined = (refined - aligned, 1)
        trace.optimisation_s += time.perf_counter() - start
        trace.optimised = True
        return refined

    def _scores(self, candidates: dict[str, torch.Tensor | None], trace: StepTrace) -> dict[str, float]:
        """Each candidate's score on the window: the identity's from the cached per-observation scores
        (the missing ones in one batched forward), the others one batched forward each. A refinement
        and the alignment are first scored on the newest decide_every steps, which the refinement never saw:
        the one that loses there is dropped (the alignment, then, is not scored on the whole window)."""
        test, prior = self.config.accept, self.source_actions
        observed = list(self._observed)
        missing = [i for i, v in enumerate(self._plain_scores) if v is None]
        if missing:
            fresh = candidate_readings(self.policy, [observed[i] for i in missing], {IDENTITY: None}, test)[IDENTITY]
            for j, i in enumerate(missing):
                self._plain_scores[i] = float(fresh[0][j])
                if fresh[1] is not None:
                    self._plain_probs[i] = fresh[1][j]
        plain = np.array([v for v in self._plain_scores if v is not None], np.float64)
        plain_probs = np.array([p for p in self._plain_probs if p is not None]) if test == "prior" else None
        others = {k: v for k, v in candidates.items() if k != IDENTITY}
        if "refine" in others:  # the refinement against the alignment on the steps it never saw; the loser goes
            pair = {k: others[k] for k in ("align", "refine")}
            held = score_candidates(self.policy, observed[-self.config.decide_every :], pair, test, prior)
            trace.refine_held = (held["align"], held["refine"])
            loser = "refine" if not held["refine"] < held["align"] else "align"
            del others[loser], candidates[loser]
        readings = candidate_readings(self.policy, observed, others, test)
        if self.config.accept_z > 0:  # paired with the identity's scores of the same observations
            trace.upper = {k: paired_upper(v - plain, self.config.accept_z) for k, (v, _) in readings.items()}
        scores = {k: window_score(v, test, p, prior) for k, (v, p) in readings.items()}
        return {IDENTITY: window_score(plain, test, plain_probs, prior), **scores}

    def _share(self, asset: torch.Tensor | None, target: np.ndarray, score: float, trace: StepTrace) -> None:
        assert asset is not None
        uncertainty = score if np.isfinite(score) else 0.0
        self._since_shared = 0
        start = time.perf_counter()
        try:
            trace.submitted = self.library.submit(
                asset.float().cpu().numpy(), target.astype(np.float32), uncertainty, agent_id=self.agent_id
            )
        except AssetBridgeError as exc:  # a RemoteLibrary without spool: act anyway
            trace.submitted = f"failed: {exc.__class__.__name__}"
        trace.uncertainty = uncertainty
        trace.network_s += time.perf_counter() - start

    def _keep(self, prompt: torch.Tensor) -> None:
        if self.config.reuse > 1:
            self._reused = (prompt.detach(), self.config.reuse - 1)

    def _reuse_step(self, observation: Any, start: float) -> StepResult:
        assert self._reused is not None
        prompt, left = self._reused
        self._reused = (prompt, left - 1) if left > 1 else None
        with torch.no_grad():
            out = self.policy(observation, prompt)
        trace = StepTrace(self._step, 0, int(out.logits.shape[0]), covered=True, reused=True, alpha=self.alpha.tolist())
        trace.forward_s = time.perf_counter() - start
        self._step += 1
        self._since_optimised += 1
        return self._finish(trace, out.logits, start)

    def _fresh_prompt(self) -> torch.Tensor:
        if self.config.init == "neutral" and self.neutral_prompt is not None:  # __init__ checked it is given
            return self.neutral_prompt
        shape = (self.library.spec.prompt_len, self.policy.dim)
        init = torch.randn(shape, generator=self.generator, dtype=torch.float64, device="cpu")
        return (init * self.config.init_scale).to(self.device)

    def _optimise(self, observation: Any, init: torch.Tensor) -> Optimised:
        cfg = self.config
        if cfg.window == 1 and cfg.objective == "discrepancy":  # the paper's step, exactly
            return optimise_prompt(
                self.policy,
                observation,
                init,
                self.source,
                self.alpha.to(self.device),
                cfg.steps,
                cfg.lr,
                cfg.weight_decay,
                cfg.keep_decision,
            )
        observations = [o for o, _ in self._window]
        return optimise_window(
            self.policy,
            observations,
            init,
            self.source,
            self.alpha.to(self.device),
            cfg.objective,
            cfg.steps,
            cfg.lr,
            cfg.weight_decay,
            cfg.kl_weight,
        )

    def _prompted_window(self, current: PolicyOutput, prompt: torch.Tensor) -> list[list[torch.Tensor]]:
        """Per-step prompted tokens of the window: the current step's given, earlier ones recomputed."""
        with torch.no_grad():  # one forward for all of them where the policy can (batch_layers)
            earlier = batch_layers(self.policy, [o for o, _ in list(self._window)[:-1]], prompt)
        return [*[[t.double() for t in layers] for layers in earlier], [t.double() for t in current.layers]]

    def _bridge(
        self, target: np.ndarray, trace: StepTrace, method: BridgeMethod | None = None, record: bool = True
    ) -> Bridge | None:
        start = time.perf_counter()
        try:
            bridge = self.library.bridge(target, method or self.config.bridge_method)
        except AssetBridgeError as exc:  # RemoteLibrary with the server down: no bridge this step
            trace.bridge_served_by = f"failed: {exc.__class__.__name__}"
            return None
        finally:
            trace.network_s += time.perf_counter() - start
        if not record:
            return bridge
        trace.bridge_weights, trace.bridge_served_by, trace.library_version = (
            bridge.weights,
            bridge.served_by,
            bridge.version,
        )
        return bridge

    def _discrepancy(self, layers_per_step: list[list[torch.Tensor]]) -> float:
        pooled = [torch.cat(per_step) for per_step in zip(*layers_per_step, strict=True)]
        with torch.no_grad():
            per_layer = layer_discrepancies(pooled, self.source)
        return float(torch.dot(self.alpha, per_layer.cpu()))  # the one sync this needs

    def _discrepancies(
        self, first: list[list[torch.Tensor]], second: list[list[torch.Tensor]] | None = None
    ) -> tuple[np.ndarray, float, float]:
        """One reduction over the window's rows unprompted (first) and, given, prompted (second): the
        bridge's target (the unprompted window's statistics at the last watched layer, as window_stats
        gives them) and the two discrepancies (the second nan when not given)."""
        pooled = [torch.cat(per_step) for per_step in zip(*first, strict=True)]
        if second is not None:
            pooled += [torch.cat(per_step) for per_step in zip(*second, strict=True)]
        m = len(first[0])  # watched layers (one alpha each)
        with torch.no_grad():
            mean, std = layer_moments(pooled)
            source = self.source if second is None else torch.cat([self.source, self.source])
            per_layer = moment_discrepancies(mean, std, source).cpu()
            last = torch.cat([mean[m - 1], std[m - 1]]).float().cpu().numpy()
        values = [torch.dot(self.alpha, per_layer[:m])]
        if second is not None:
            values.append(torch.dot(self.alpha, per_layer[m:]))
        d_first, *rest = torch.stack(values).tolist()  # the one sync this needs
        return last, d_first, rest[0] if rest else float("nan")

    @staticmethod
    def _finish(trace: StepTrace, logits: torch.Tensor, start: float) -> StepResult:
        trace.action = int(torch.argmax(logits.detach()))
        trace.total_s = time.perf_counter() - start
        return StepResult(trace.action, trace)

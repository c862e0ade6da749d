"""How a frozen policy plugs into the step loop.

A policy is called with an observation and an optional prompt (L, C) and
returns the action logits over the N candidates and the fused candidate
tokens of its M watched layers (each N x C). The tokens must be in the
autograd graph *on the path to the logits* (the Fisher weights differentiate
log pi with respect to them), and the prompt rows must not be among them.

HookedPolicy provides this for any torch.nn.Module without editing it: a
forward pre-hook appends the prompt to the input token sequence of one module,
forward hooks read the candidate rows of the watched modules, and a forward
hook on a later module removes the prompt rows again before the heads.

A policy may also answer `batch_logits(observations, prompt)`: the logits of
several observations, as one call each would give them (to rounding). Fitting
a prompt on labelled steps asks for its minibatches that way (client.adapt);
a policy without it is called once per observation. Likewise
`batch_layers(observations, prompt)`: each observation's watched tokens, for the
paper's discrepancy objective over a window (one forward instead of one per step).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

import torch
from torch import nn
from torch.utils.hooks import RemovableHandle


@dataclass
class PolicyOutput:
    """logits: (N,); layers: M tensors (N, C), last = the last fusion layer; inputs: the rows (R, C) of
    the policy's input embeddings, as they came out of the embed module before any asset mapped them
    (None for a policy without an embed point)."""

    logits: torch.Tensor
    layers: list[torch.Tensor]
    inputs: torch.Tensor | None = None


class Policy(Protocol):
    """What the step loop calls. A policy on an accelerator may also say where it computes
    (a `device` attribute; HookedPolicy reads it from its model): the agent then makes every
    tensor of its own there (see policy_device)."""

    num_layers: int  # M
    dim: int  # C

    def __call__(self, observation: Any, prompt: torch.Tensor | None = None) -> PolicyOutput: ...


def batch_logits(policy: Policy, observations: Sequence[Any], prompt: torch.Tensor | None) -> list[torch.Tensor]:
    """Each observation's logits: from the policy's batch_logits when it has one (one forward for
    all), else one call per observation."""
    batched = getattr(policy, "batch_logits", None)
    if batched is not None:
        return list(batched(observations, prompt))
    return [policy(o, prompt).logits for o in observations]


def batch_layers(policy: Policy, observations: Sequence[Any], prompt: torch.Tensor | None) -> list[list[torch.Tensor]]:
    """Each observation's M watched token tensors (R_i, C): from the policy's batch_layers when it has
    one (one forward for all), else one call per observation."""
    batched = getattr(policy, "batch_layers", None)
    if batched is not None:
        return [list(layers) for layers in batched(observations, prompt)]
    return [policy(o, prompt).layers for o in observations]


def pair(policy: Policy, observation: Any, prompt: torch.Tensor) -> tuple[PolicyOutput, PolicyOutput]:
    """(unprompted, prompted) outputs of one observation: from the policy's pair when it has one (one
    batch of two where it can), else two calls."""
    paired = getattr(policy, "pair", None)
    if paired is not None:
        return paired(observation, prompt)
    return policy(observation, None), policy(observation, prompt)


_PreHook = Callable[[torch.nn.Module, tuple[Any, ...], dict[str, Any]], tuple[tuple[Any, ...], dict[str, Any]]]
_Hook = Callable[[torch.nn.Module, Any, Any], Any]


def policy_device(policy: Any) -> torch.device:
    """Where the policy computes: its `device` attribute, else the CPU."""
    device = getattr(policy, "device", None)
    return torch.device(device) if device is not None else torch.device("cpu")


def _first_tensor(value: Any) -> Any:
    return value[0] if isinstance(value, tuple) else value


def _replace_first(value: Any, tensor: torch.Tensor) -> Any:
    return (tensor, *value[1:]) if isinstance(value, tuple) else tensor


def append_rows(x: torch.Tensor, prompt: torch.Tensor, token_dim: int) -> torch.Tensor:
    """x (..., T, C) with the prompt (L, C) appended along token_dim, broadcast over the batch.
    The prompt takes x's dtype (a float64 prompt into a bfloat16 policy) and device."""
    shape = list(x.shape)
    shape[token_dim] = prompt.shape[0]
    view = [1] * x.dim()
    view[token_dim], view[-1] = prompt.shape[0], prompt.shape[1]
    return torch.cat([x, prompt.to(device=x.device, dtype=x.dtype).reshape(view).expand(shape)], dim=token_dim)


ASSET_KINDS = ("prompt", "token_map", "input_map")


def token_map(x: torch.Tensor, asset: torch.Tensor) -> torch.Tensor:
    """x (..., C) -> x * (1 + a) + b + (x . u) w for asset rows [a, b, u, w] (4, C)."""
    a, b, u, w = asset
    return x * (1 + a) + b + (x @ u)[..., None] * w


class HookedPolicy:
    """Wrap any nn.Module as a Policy.

    model: the frozen network. run(model, observation) calls it and returns its
    output; logits(output, observation) reads the (N,) action logits from it.
    inject: name of the module whose input token sequence (..., T, C) gets the
    prompt appended at the end of its token dimension; inject_arg says which
    input that is (a positional index or a keyword name, default the first);
    extend(args, kwargs, L) may grow masks, position or distance tensors to
    match (return the new args, kwargs).
    watch: names of the M modules whose outputs are the fused tokens.
    strip: name of the module after which the prompt rows are removed (its
    output loses the last L rows), so the heads see only the original tokens.
    candidate_rows(observation) -> LongTensor (N,): which token rows are the candidates.
    stat_rows(observation) -> LongTensor: the rows whose fused tokens are returned as
    `layers` (the statistics, the Fisher traces); default the candidate rows. A
    DUET-like policy passes every visual row (panorama views and graph nodes) here.
    exclude_rows(observation) -> LongTensor: rows left out of those (e.g. a constant
    STOP token, which only dilutes the statistics).
    asset: "prompt" (the paper): the asset tensor (L, C) is appended as L tokens.
    "token_map": the asset acts before fusion on the watched rows of the inject
    module's input, x -> x * (1 + a) + b + (x . u) w with rows [a, b, u, w] (L = 4):
    a per-channel affine map plus a rank-1 term, the identity at zero, for shifts
    that added tokens cannot undo (docs/method.md). Its tensors mix like prompts.
    "input_map": the same map, acting on every row of the embed module's output instead:
    where the visual shift enters, before anything conditions the tokens on the
    instruction (docs/method.md, "Alignment"). It needs embed.
    embed: name of the module whose output (..., C) holds the visual input embeddings
    before any instruction conditioning (for DUET, the view embeddings before
    cross-modal fusion; called once or several times per forward). Every call's output
    rows are returned as PolicyOutput.inputs, unmapped: the statistics an aligning agent
    compares with the source's.
    Batch size 1; token_dim is the sequence dimension of the hooked tensors.

    For fits on labelled steps (many observations, logits only) the model may also
    run a padded batch: run_batch(model, observations) calls it on all of them,
    batch_logits(output, observations) reads each one's logits, and, for token_map
    assets, batch_rows(observations) names the rows of the padded batch the asset
    maps (every row that one observation's would map, padding allowed); extend then
    also receives the batch's masks. Without run_batch, batch_logits makes one call
    per observation. batch_stat_rows(observations) -> one LongTensor per observation:
    where its stat rows (exclusions applied, in stat_rows' order) lie in the padded
    batch; with it, batch_layers reads every observation's watched tokens from one
    forward (the paper's objective over a window), else it makes one call each.
    pair(observation, prompt) runs the unprompted and the prompted forward of one
    observation as one batch of two (a covered step's two forwards in one call) where
    the policy can: with batch_stat_rows, and for "prompt" assets mask_prompt(args,
    kwargs, L, prompted) as well, a pre-hook on every watched module that makes the
    last L rows (the prompt's) padding for the batch items where prompted (B,) is
    False; else pair makes the two calls.
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        run: Callable[[nn.Module, Any], Any],
        logits: Callable[[Any, Any], torch.Tensor],
        inject: str,
        watch: Sequence[str],
        strip: str,
        candidate_rows: Callable[[Any], torch.Tensor],
        dim: int,
        extend: Callable[[tuple[Any, ...], dict[str, Any], int], tuple[tuple[Any, ...], dict[str, Any]]] | None = None,
        token_dim: int = 1,
        inject_arg: int | str = 0,
        stat_rows: Callable[[Any], torch.Tensor] | None = None,
        exclude_rows: Callable[[Any], torch.Tensor] | None = None,
        asset: str = "prompt",
        run_batch: Callable[[nn.Module, Sequence[Any]], Any] | None = None,
        batch_logits: Callable[[Any, Sequence[Any]], Sequence[torch.Tensor]] | None = None,
        batch_rows: Callable[[Sequence[Any]], torch.Tensor] | None = None,
        embed: str | None = None,
        batch_stat_rows: Callable[[Sequence[Any]], Sequence[torch.Tensor]] | None = None,
        mask_prompt: Callable[
            [tuple[Any, ...], dict[str, Any], int, torch.Tensor], tuple[tuple[Any, ...], dict[str, Any]]
        ]
        | None = None,
    ) -> None:
        if asset not in ASSET_KINDS:
            raise ValueError(f"asset must be one of {ASSET_KINDS}, got {asset!r}")
        if asset == "input_map" and embed is None:
            raise ValueError("an input_map policy needs embed: the module whose output the asset maps")
        if (run_batch is None) != (batch_logits is None):
            raise ValueError("run_batch and batch_logits come together: one runs a batch, the other reads it")
        if run_batch is not None and asset == "token_map" and batch_rows is None:
            raise ValueError("a token_map policy that runs batches needs batch_rows: the rows the asset maps")
        if batch_stat_rows is not None and run_batch is None:
            raise ValueError("batch_stat_rows needs run_batch: it names rows of the padded batch run_batch makes")
        if batch_stat_rows is not None and token_dim != 1:
            raise ValueError(f"batch_stat_rows reads batches laid out (B, T, C): token_dim must be 1, got {token_dim}")
        self._run_batch, self._batch_logits, self._batch_rows = run_batch, batch_logits, batch_rows
        self._batch_stat_rows = batch_stat_rows
        self._mask_prompt = mask_prompt
        self.asset = asset
        modules = dict(model.named_modules())
        missing = [n for n in (inject, strip, *watch, *([embed] if embed else [])) if n not in modules]
        if missing:
            raise ValueError(f"modules not found in the model: {missing}")
        self.model = model
        self._run, self._logits, self._extend = run, logits, extend
        self._rows = stat_rows or candidate_rows
        self._exclude = exclude_rows
        self._inject, self._strip = modules[inject], modules[strip]
        self._watch = [modules[n] for n in watch]
        self.embed = embed
        self._embed = modules[embed] if embed is not None else None
        self.num_layers = len(self._watch)
        self.dim = dim
        self.token_dim = token_dim
        self.inject_arg = inject_arg

    @property
    def device(self) -> torch.device:
        """The device of the model's first parameter (or buffer); the CPU for a model with neither."""
        first: torch.Tensor | None = next(self.model.parameters(), None)  # not all of them: this runs every forward
        if first is None:
            first = next(self.model.buffers(), None)
        return torch.device("cpu") if first is None else first.device

    def __call__(self, observation: Any, prompt: torch.Tensor | None = None) -> PolicyOutput:
        device = self.device
        rows = torch.as_tensor(self._rows(observation), dtype=torch.long, device=device)
        if self._exclude is not None:
            excluded = torch.as_tensor(self._exclude(observation), dtype=torch.long, device=device)
            rows = rows[~torch.isin(rows, excluded)]
        captured: list[torch.Tensor] = []
        inputs: list[torch.Tensor] = []
        handles = [m.register_forward_hook(self._watcher(rows, captured)) for m in self._watch]
        if self._embed is not None:  # registered before the asset's hooks: it reads the rows unmapped
            handles.append(self._embed.register_forward_hook(self._input_reader(inputs)))
        handles += self._asset_hooks(prompt, rows)
        try:
            output = self._run(self.model, observation)
        finally:
            for h in handles:
                h.remove()
        read = torch.cat(inputs) if inputs else None
        return PolicyOutput(self._logits(output, observation), captured, read)

    def batch_logits(self, observations: Sequence[Any], prompt: torch.Tensor | None = None) -> list[torch.Tensor]:
        """The logits of each observation, from one forward of the padded batch when run_batch was given
        (no statistics are read: a fit needs the decisions only), else one call each."""
        if self._run_batch is None or self._batch_logits is None or len(observations) < 2:
            return [self(o, prompt).logits for o in observations]
        rows = None
        if prompt is not None and self.asset == "token_map":
            assert self._batch_rows is not None  # checked when made
            rows = torch.as_tensor(self._batch_rows(observations), dtype=torch.long, device=self.device)
        handles = self._asset_hooks(prompt, rows)
        try:
            output = self._run_batch(self.model, observations)
        finally:
            for h in handles:
                h.remove()
        return list(self._batch_logits(output, observations))

    def batch_layers(self, observations: Sequence[Any], prompt: torch.Tensor | None = None) -> list[list[torch.Tensor]]:
        """Each observation's watched tokens (M tensors (R_i, C), as its own call returns them, to rounding)
        from one forward of the padded batch when batch_stat_rows was given, else one call each. The
        tokens stay in the graph of the prompt (an objective on them differentiates to it)."""
        if self._run_batch is None or self._batch_stat_rows is None or len(observations) < 2:
            return [self(o, prompt).layers for o in observations]
        device = self.device
        where = [torch.as_tensor(r, dtype=torch.long, device=device) for r in self._batch_stat_rows(observations)]
        if len(where) != len(observations):
            raise ValueError(f"batch_stat_rows gave {len(where)} row sets for {len(observations)} observations")
        outputs: list[torch.Tensor] = []

        def reader(_module: torch.nn.Module, _inputs: Any, output: Any) -> None:
            outputs.append(_first_tensor(output))

        rows = None
        if prompt is not None and self.asset == "token_map":
            assert self._batch_rows is not None  # checked when made
            rows = torch.as_tensor(self._batch_rows(observations), dtype=torch.long, device=device)
        handles = [m.register_forward_hook(reader) for m in self._watch]
        handles += self._asset_hooks(prompt, rows)
        try:
            self._run_batch(self.model, observations)
        finally:
            for h in handles:
                h.remove()
        return [[x.select(0, i).index_select(self.token_dim - 1, r) for x in outputs] for i, r in enumerate(where)]

    @property
    def pairs(self) -> bool:
        """Whether pair() runs its two forwards as one batch."""
        batched = self._run_batch is not None and self._batch_stat_rows is not None
        return batched and (self.asset != "prompt" or self._mask_prompt is not None)

    def pair(self, observation: Any, prompt: torch.Tensor) -> tuple[PolicyOutput, PolicyOutput]:
        """(unprompted, prompted) outputs of one observation, as two calls give them (to rounding): one
        batch of two when the policy pairs (the asset acts on the second item only), else two calls."""
        if not self.pairs:
            return self(observation, None), self(observation, prompt)
        device = self.device
        both = [observation, observation]
        where = torch.as_tensor(self._batch_stat_rows(both)[0], dtype=torch.long, device=device)  # type: ignore[misc]
        outputs: list[torch.Tensor] = []
        inputs: list[torch.Tensor] = []

        def reader(_module: torch.nn.Module, _inputs: Any, output: Any) -> None:
            outputs.append(_first_tensor(output))

        def input_reader(_module: torch.nn.Module, _inputs: Any, output: Any) -> None:
            x = _first_tensor(output)
            inputs.append(x[0].detach().reshape(-1, x.shape[-1]))

        handles = [m.register_forward_hook(reader) for m in self._watch]
        if self._embed is not None:  # before the asset's hooks: the rows unmapped
            handles.append(self._embed.register_forward_hook(input_reader))
        handles += self._paired_hooks(prompt, both)
        try:
            output = self._run_batch(self.model, both)  # type: ignore[misc]
        finally:
            for h in handles:
                h.remove()
        logits = list(self._batch_logits(output, both))  # type: ignore[misc]
        read = torch.cat(inputs) if inputs else None
        layers = [[x[i].index_select(0, where) for x in outputs] for i in (0, 1)]
        return PolicyOutput(logits[0], layers[0], read), PolicyOutput(logits[1], layers[1], read)

    def _paired_hooks(self, prompt: torch.Tensor, both: list[Any]) -> list[RemovableHandle]:
        """The hooks that make the second item of a batch of two act with the asset, the first without."""
        prompted = torch.tensor([False, True], device=self.device)
        if self.asset == "input_map":
            assert self._embed is not None  # checked when made
            mapper = self._input_mapper(prompt)

            def second_input(module: torch.nn.Module, inputs: Any, output: Any) -> Any:
                x = _first_tensor(output)
                mapped = _first_tensor(mapper(module, inputs, x))
                return _replace_first(output, torch.cat([x[:1], mapped[1:]]))

            return [self._embed.register_forward_hook(second_input)]
        if self.asset == "token_map":
            assert self._batch_rows is not None  # pairs needs batch_stat_rows, which needs run_batch
            rows = torch.as_tensor(self._batch_rows(both), dtype=torch.long, device=self.device)
            mapper = self._mapper(prompt, rows)

            def second_rows(module: torch.nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
                where = self.inject_arg
                x = kwargs[where] if isinstance(where, str) else args[where]
                new_args, new_kwargs = mapper(module, args, kwargs)
                mapped = new_kwargs[where] if isinstance(where, str) else new_args[where]
                x = torch.cat([x[:1], mapped[1:]])
                if isinstance(where, str):
                    return new_args, {**new_kwargs, where: x}
                return (*new_args[:where], x, *new_args[where + 1 :]), new_kwargs

            return [self._inject.register_forward_pre_hook(second_rows, with_kwargs=True)]
        assert self._mask_prompt is not None  # pairs checked it
        length, mask = prompt.shape[0], self._mask_prompt

        def masker(_module: torch.nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]) -> Any:
            return mask(args, kwargs, length, prompted)

        handles = self._asset_hooks(prompt, None)  # the prompt appended to both (and stripped after)
        return handles + [m.register_forward_pre_hook(masker, with_kwargs=True) for m in self._watch]

    def _asset_hooks(self, prompt: torch.Tensor | None, rows: torch.Tensor | None) -> list[RemovableHandle]:
        """The hooks that make the model act with an asset: a token map on rows of the inject module's
        input, or a prompt appended there and stripped after the strip module; none without one."""
        if prompt is None:
            return []
        if self.asset == "input_map":
            assert self._embed is not None  # checked when made
            return [self._embed.register_forward_hook(self._input_mapper(prompt))]
        if self.asset == "token_map":
            assert rows is not None
            return [self._inject.register_forward_pre_hook(self._mapper(prompt, rows), with_kwargs=True)]
        return [
            self._inject.register_forward_pre_hook(self._injector(prompt), with_kwargs=True),
            self._strip.register_forward_hook(self._stripper(prompt.shape[0])),
        ]

    def _injector(self, prompt: torch.Tensor) -> _PreHook:
        def hook(
            _module: torch.nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]
        ) -> tuple[tuple[Any, ...], dict[str, Any]]:
            where = self.inject_arg
            if isinstance(where, str):
                kwargs = {**kwargs, where: append_rows(kwargs[where], prompt, self.token_dim)}
            else:
                args = (*args[:where], append_rows(args[where], prompt, self.token_dim), *args[where + 1 :])
            if self._extend is not None:
                args, kwargs = self._extend(args, kwargs, prompt.shape[0])
            return args, kwargs

        return hook

    def _mapper(self, asset: torch.Tensor, rows: torch.Tensor) -> _PreHook:
        if asset.shape[0] != 4:
            raise ValueError(f"a token_map asset has 4 rows [a, b, u, w], got {asset.shape[0]}")

        def hook(
            _module: torch.nn.Module, args: tuple[Any, ...], kwargs: dict[str, Any]
        ) -> tuple[tuple[Any, ...], dict[str, Any]]:
            where = self.inject_arg
            x = kwargs[where] if isinstance(where, str) else args[where]
            mapped = token_map(x.index_select(self.token_dim, rows), asset.to(x.dtype))
            x = x.index_copy(self.token_dim, rows, mapped)
            if isinstance(where, str):
                return args, {**kwargs, where: x}
            return (*args[:where], x, *args[where + 1 :]), kwargs

        return hook

    @staticmethod
    def _input_reader(inputs: list[torch.Tensor]) -> _Hook:
        def hook(_module: torch.nn.Module, _inputs: Any, output: Any) -> None:
            x = _first_tensor(output)
            inputs.append(x.detach().reshape(-1, x.shape[-1]))

        return hook

    @staticmethod
    def _input_mapper(asset: torch.Tensor) -> _Hook:
        if asset.shape[0] != 4:
            raise ValueError(f"an input_map asset has 4 rows [a, b, u, w], got {asset.shape[0]}")

        def hook(_module: torch.nn.Module, _inputs: Any, output: Any) -> Any:
            x = _first_tensor(output)
            return _replace_first(output, token_map(x, asset.to(device=x.device, dtype=x.dtype)))

        return hook

    def _watcher(self, rows: torch.Tensor, captured: list[torch.Tensor]) -> _Hook:
        def hook(_module: torch.nn.Module, _inputs: Any, output: Any) -> Any:
            x = _first_tensor(output)
            # Route the candidate rows through a tensor of their own, so that the
            # logits depend on exactly the tokens handed to the step loop.
            picked = x.index_select(self.token_dim, rows)
            tokens = picked.reshape(len(rows), x.shape[-1])
            if not torch.is_grad_enabled():  # nothing differentiates: the rows are read, the output left as it is
                captured.append(tokens)
                return None
            if not tokens.requires_grad:
                # A frozen model on plain inputs builds no graph; make the first watched
                # tokens a leaf so later layers (and the logits) are differentiable in them.
                tokens = tokens.detach().requires_grad_(True)
            captured.append(tokens)
            return _replace_first(output, x.index_copy(self.token_dim, rows, tokens.reshape(picked.shape)))

        return hook

    def _stripper(self, length: int) -> _Hook:
        def hook(_module: torch.nn.Module, _inputs: Any, output: Any) -> Any:
            x = _first_tensor(output)
            return _replace_first(output, x.narrow(self.token_dim, 0, x.shape[self.token_dim] - length))

        return hook

"""HTTP clients for the assetbridge server: AssetBridgeClient (sync) and AsyncAssetBridgeClient.

Both share one request-building and response-parsing core (``_Routes`` builds
a ``Call`` per route, ``_parse`` reads the answer); they differ only in how
they send. Tensors travel as base64 float32 by default; numpy arrays and torch
tensors are both accepted. Asset submissions carry an Idempotency-Key and are
retried with exponential backoff on connection errors and 5xx answers, so a
retry never adds an asset twice.
"""

from __future__ import annotations

import asyncio
import random
import ssl
import time
import uuid
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from datetime import datetime
from typing import TYPE_CHECKING, Any, Generic, Optional, TypeVar

import httpx
import numpy as np
from pydantic import BaseModel, TypeAdapter

from assetbridge.core import Bridge, BridgeMethod, WeightsShown, check_action_prior, split_stats, stack_stats
from assetbridge.schemas import (
    AssetOut,
    AssetPage,
    BridgeBatchResponse,
    BridgeResponse,
    Contributions,
    ContributionsRemoved,
    Encoding,
    EventPage,
    KeyCreated,
    KeyOut,
    LibraryOut,
    LibraryPage,
    Matrix,
    MergeResult,
    SnapshotOut,
    SubmitResponse,
    Tensor,
    Vector,
    __version__,
)

from .errors import APIError, RateLimited, ServerError, ServerUnreachable, error_for

DEFAULT_TIMEOUT = httpx.Timeout(10.0, connect=2.0)
# A Retry-After hint longer than this is not waited out within one call: the caller decides.
MAX_RETRY_AFTER = 30.0


T = TypeVar("T")
Progress = Callable[[int, Optional[int]], None]  # noqa: UP045 - evaluated at import (Python 3.9)
M = TypeVar("M", bound=BaseModel)


def _json(response: httpx.Response) -> Any:
    return response.json()


@dataclass
class Call(Generic[T]):
    """One request and how to read its answer (parse) into the route's type T."""

    method: str
    path: str
    params: dict[str, Any] | None = None
    json: Any = None
    content: bytes | None = None
    headers: dict[str, str] = field(default_factory=dict)
    parse: Callable[[httpx.Response], T] = _json
    retry: bool = False
    timeout: float | httpx.Timeout | None = None
    progress: Progress | None = None  # transfers: called with (bytes done, bytes in all or None)


def tensor(value: Any, encoding: Encoding, rank: int) -> Any:
    cls = Matrix if rank == 2 else Vector
    return cls(value).encode(encoding)


def decode_tensor(value: Any) -> np.ndarray:
    return Tensor.decode(value).array


def _model(cls: type[M]) -> Callable[[httpx.Response], M]:
    """The answer validated as the server's response model (the same schemas the server sends)."""
    return lambda response: cls.model_validate_json(response.content)


def _models(cls: type[M]) -> Callable[[httpx.Response], list[M]]:
    adapter = TypeAdapter(list[cls])  # type: ignore[valid-type]
    return lambda response: adapter.validate_json(response.content)


def parse_bridge(response: httpx.Response) -> Bridge:
    """The answer, validated by the wire schema, as core.Bridge (served_by "remote")."""
    return BridgeResponse.model_validate_json(response.content).to_bridge()


def _parse_bridges(response: httpx.Response) -> list[Bridge]:
    return [answer.to_bridge() for answer in BridgeBatchResponse.model_validate_json(response.content).answers]


def _no_content(_response: httpx.Response) -> None:
    return None


class _Routes:
    """Every route of the server as a method; ``_execute`` sends (sync) or returns a coroutine (async)."""

    encoding: Encoding

    def _execute(self, call: Call[T]) -> T:  # pragma: no cover - provided by the clients
        raise NotImplementedError

    # ---- libraries ---------------------------------------------------------------

    def create_library(
        self,
        name: str,
        feature_space: str,
        dim: int,
        prompt_len: int,
        k_max: int = 32,
        lam: float = 0.4,
        tau: float = 0.7,
        merge_rule: str = "paper",
        admission: dict[str, Any] | None = None,
    ) -> LibraryOut:
        """admission: the library's checks on submitted assets (schemas.Admission fields), all off by default."""
        body = {
            "name": name,
            "feature_space": feature_space,
            "dim": dim,
            "prompt_len": prompt_len,
            "k_max": k_max,
            "lam": lam,
            "tau": tau,
            "merge_rule": merge_rule,
            "admission": admission or {},
        }
        return self._execute(Call("POST", "/v1/libraries", json=body, parse=_model(LibraryOut)))

    def get_library(self, name: str) -> LibraryOut:
        return self._execute(Call("GET", f"/v1/libraries/{name}", retry=True, parse=_model(LibraryOut)))

    def list_libraries(self, cursor: str | None = None, limit: int = 100) -> LibraryPage:
        call = Call("GET", "/v1/libraries", params=_page(cursor, limit), retry=True, parse=_model(LibraryPage))
        return self._execute(call)

    def update_library(self, name: str, **changes: Any) -> LibraryOut:
        return self._execute(Call("PATCH", f"/v1/libraries/{name}", json=changes, parse=_model(LibraryOut)))

    def delete_library(self, name: str) -> None:
        return self._execute(Call("DELETE", f"/v1/libraries/{name}", parse=_no_content))

    def put_source_stats(self, name: str, layers: Any, actions: Any = None) -> dict[str, int]:
        """layers: (M, 2C) rows [mean; std], or a sequence of (mean, std) pairs. actions: the source's action
        prior (A,) for agents with the prior test (adapt.source_actions); None leaves the library's as it is
        and sends nothing a server up to 0.2.0 would refuse."""
        body: dict[str, Any] = {"layers": self._layers(layers)}
        if actions is not None:
            body["actions"] = tensor(actions, self.encoding, 1)
        return self._execute(Call("PUT", f"/v1/libraries/{name}/source-stats", json=body, retry=True))

    def get_source_stats(self, name: str) -> np.ndarray:
        """(M, 2C) float32 rows [mean; std]."""
        return self._execute(_source_call(name, lambda r: _source_of(r)[0]))

    def get_source_actions(self, name: str) -> np.ndarray | None:
        """The library's source action prior (A,) float64 summing to 1, or None where it has none (a
        server up to 0.2.0 never has one); NotFound where the library has no source statistics at all."""
        return self._execute(_source_call(name, lambda r: _source_of(r)[1]))

    def get_source(self, name: str) -> tuple[np.ndarray, np.ndarray | None]:
        """Both in one request: the source statistics (M, 2C) and the action prior (A,) or None."""
        return self._execute(_source_call(name, _source_of))

    # ---- assets ------------------------------------------------------------------

    def submit_asset(
        self,
        name: str,
        prompt: Any,
        mean: Any,
        std: Any,
        uncertainty: float,
        agent_id: str | None = None,
        idempotency_key: str | None = None,
    ) -> SubmitResponse:
        """Add or merge an asset (P*, [mean; std], u*). Retried safely: the key makes replays no-ops."""
        body: dict[str, Any] = {
            "prompt": tensor(prompt, self.encoding, 2),
            "mean": tensor(mean, self.encoding, 1),
            "std": tensor(std, self.encoding, 1),
            "uncertainty": float(uncertainty),
        }
        if agent_id is not None:
            body["agent_id"] = agent_id
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        call = Call(
            "POST", f"/v1/libraries/{name}/assets", json=body, headers=headers, retry=True, parse=_model(SubmitResponse)
        )
        return self._execute(call)

    def list_assets(
        self, name: str, cursor: str | None = None, limit: int = 100, include_tensors: bool = False
    ) -> AssetPage:
        """A page of assets; with include_tensors each carries prompt, mean and std (their .array: numpy)."""
        params = _page(cursor, limit)
        if include_tensors:
            params.update(include="tensors", encoding="b64")
        call = Call("GET", f"/v1/libraries/{name}/assets", params=params, parse=_model(AssetPage), retry=True)
        return self._execute(call)

    def get_asset(self, name: str, asset_id: str, include_tensors: bool = False) -> AssetOut:
        params = {"include": "tensors", "encoding": "b64"} if include_tensors else None
        path = f"/v1/libraries/{name}/assets/{asset_id}"
        return self._execute(Call("GET", path, params=params, parse=_model(AssetOut), retry=True))

    def delete_asset(self, name: str, asset_id: str) -> None:
        return self._execute(Call("DELETE", f"/v1/libraries/{name}/assets/{asset_id}", parse=_no_content))

    # ---- bridge and sharing ----------------------------------------------------------

    def bridge(
        self,
        name: str,
        mean: Any,
        std: Any,
        method: BridgeMethod = "exact",
        timeout: float | None = None,
        weights: WeightsShown = "all",
    ) -> Bridge:
        """The bridge for target statistics; never retried (the caller decides what a miss costs).
        weights: "all" (every asset's) or "support" (the assets it mixes: a far smaller answer at large K)."""
        body: dict[str, Any] = {
            "mean": tensor(mean, self.encoding, 1),
            "std": tensor(std, self.encoding, 1),
            "method": method,
        }
        if weights != "all":  # left out by default: a server from before the field still answers
            body["weights"] = weights
        return self._execute(
            Call("POST", f"/v1/libraries/{name}/bridge", json=body, parse=parse_bridge, timeout=timeout)
        )

    def bridges(
        self,
        name: str,
        targets: Any,
        method: BridgeMethod = "exact",
        timeout: float | None = None,
        weights: WeightsShown = "all",
    ) -> list[Bridge]:
        """Bridges for several targets on one library version, in one request (up to 64):
        targets are rows [mean; std] of an (n, 2C) array, or (mean, std) pairs. Never retried."""
        body: dict[str, Any] = {"targets": self._layers(targets), "method": method}
        if weights != "all":  # as in bridge
            body["weights"] = weights
        call = Call("POST", f"/v1/libraries/{name}/bridges", json=body, parse=_parse_bridges, timeout=timeout)
        return self._execute(call)

    def export_library(self, name: str, progress: Progress | None = None) -> bytes:
        """The library as safetensors bytes. progress(done, total) is called as bytes arrive (sync client)."""
        call = Call("GET", f"/v1/libraries/{name}/export", parse=lambda r: r.content, retry=True, progress=progress)
        return self._execute(call)

    def import_library(
        self,
        name: str,
        data: bytes,
        force: bool = False,
        idempotency_key: str | None = None,
        progress: Progress | None = None,
    ) -> MergeResult:
        """Import an exported file exactly once: retried safely under one Idempotency-Key; a file (or
        another export of the same source version) this library already imported is refused (409)
        unless force. progress(done, total) is called as bytes leave (sync client)."""
        headers = {"Content-Type": "application/octet-stream", "Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        params = {"force": "true"} if force else None
        path = f"/v1/libraries/{name}/import"
        call = Call(
            "POST",
            path,
            params=params,
            content=data,
            headers=headers,
            retry=True,
            parse=_model(MergeResult),
            progress=progress,
        )
        return self._execute(call)

    def merge_libraries(self, name: str, sources: Sequence[str], idempotency_key: str | None = None) -> MergeResult:
        """Merge the sources into this library once: retried safely under one Idempotency-Key."""
        headers = {"Idempotency-Key": idempotency_key or uuid.uuid4().hex}
        body = {"sources": list(sources)}
        call = Call(
            "POST", f"/v1/libraries/{name}/merge", json=body, headers=headers, retry=True, parse=_model(MergeResult)
        )
        return self._execute(call)

    def contributions(self, name: str, key_id: str) -> Contributions:
        """What one key contributed to this library (its own assets, mixed ones, merges, imports)."""
        path, params = f"/v1/libraries/{name}/contributions", {"key_id": key_id}
        return self._execute(Call("GET", path, params=params, retry=True, parse=_model(Contributions)))

    def remove_contributions(self, name: str, key_id: str) -> ContributionsRemoved:
        """Delete the assets the key added that hold nothing else; returns what is left and `removed`."""
        path, params = f"/v1/libraries/{name}/contributions", {"key_id": key_id}
        return self._execute(Call("DELETE", path, params=params, parse=_model(ContributionsRemoved)))

    def create_snapshot(self, name: str) -> SnapshotOut:
        """Keep a point-in-time copy of the library on the server."""
        return self._execute(Call("POST", f"/v1/libraries/{name}/snapshots", parse=_model(SnapshotOut)))

    def list_snapshots(self, name: str) -> list[SnapshotOut]:
        """The library's snapshots, newest first."""
        return self._execute(Call("GET", f"/v1/libraries/{name}/snapshots", retry=True, parse=_models(SnapshotOut)))

    def get_snapshot(self, name: str, snapshot_id: str) -> SnapshotOut:
        path = f"/v1/libraries/{name}/snapshots/{snapshot_id}"
        return self._execute(Call("GET", path, retry=True, parse=_model(SnapshotOut)))

    def restore_snapshot(self, name: str, snapshot_id: str) -> LibraryOut:
        """Put the library back as the snapshot holds it (atomic; the version moves forward)."""
        path = f"/v1/libraries/{name}/snapshots/{snapshot_id}/restore"
        return self._execute(Call("POST", path, parse=_model(LibraryOut)))

    def delete_snapshot(self, name: str, snapshot_id: str) -> None:
        return self._execute(Call("DELETE", f"/v1/libraries/{name}/snapshots/{snapshot_id}", parse=_no_content))

    def events(
        self,
        name: str,
        cursor: str | None = None,
        limit: int = 100,
        kinds: Sequence[str] | None = None,
        actor: str | None = None,
        since: datetime | None = None,
        after: int | None = None,
        newest_first: bool = False,
    ) -> EventPage:
        """A page of the audit trail, oldest first (or newest first); kinds, actor, since (time) and
        after (an event id) filter it."""
        path, params = f"/v1/libraries/{name}/events", _page(cursor, limit)
        if newest_first:
            params["order"] = "newest"
        if kinds:
            params["kind"] = list(kinds)
        if actor is not None:
            params["actor"] = actor
        if since is not None:
            params["since"] = since.isoformat()
        if after is not None:
            params["after"] = after
        return self._execute(Call("GET", path, params=params, retry=True, parse=_model(EventPage)))

    # ---- keys and health -----------------------------------------------------------

    def create_key(self, role: str, libraries: Sequence[str] | None = None) -> KeyCreated:
        body = {"role": role, "libraries": list(libraries) if libraries is not None else None}
        return self._execute(Call("POST", "/v1/keys", json=body, parse=_model(KeyCreated)))

    def list_keys(self) -> list[KeyOut]:
        return self._execute(Call("GET", "/v1/keys", retry=True, parse=_models(KeyOut)))

    def delete_key(self, key_id: str) -> None:
        return self._execute(Call("DELETE", f"/v1/keys/{key_id}", parse=_no_content))

    def healthz(self) -> dict[str, str]:
        return self._execute(Call("GET", "/healthz"))

    def server_version(self) -> str | None:
        """The server's version, from /healthz; None from a server older than 0.2.0, which did not say."""
        return self._execute(Call("GET", "/healthz", retry=True, parse=lambda r: r.json().get("version")))

    def _layers(self, layers: Any) -> list[dict[str, Any]]:
        if isinstance(layers, np.ndarray) or hasattr(layers, "detach"):
            pairs = [split_stats(row) for row in Matrix(layers).array]
        else:
            pairs = list(layers)
        return [{"mean": tensor(m, self.encoding, 1), "std": tensor(s, self.encoding, 1)} for m, s in pairs]


def _source_call(name: str, parse: Callable[[httpx.Response], T]) -> Call[T]:
    return Call("GET", f"/v1/libraries/{name}/source-stats", params={"encoding": "b64"}, parse=parse, retry=True)


def _source_of(r: httpx.Response) -> tuple[np.ndarray, np.ndarray | None]:
    """(source statistics (M, 2C), the action prior (A,) or None) from a source-stats answer."""
    body = r.json()
    layers = np.stack([stack_stats(decode_tensor(x["mean"]), decode_tensor(x["std"])) for x in body["layers"]])
    actions = body.get("actions")
    return layers, None if actions is None else check_action_prior(decode_tensor(actions))


def _page(cursor: str | None, limit: int) -> dict[str, Any]:
    return {"limit": limit, **({"cursor": cursor} if cursor else {})}


def _parse(call: Call[T], response: httpx.Response) -> T:
    if response.status_code >= 400:
        try:
            detail = response.json().get("detail", response.text)
        except ValueError:
            detail = response.text
        raise error_for(response.status_code, detail, call.method, call.path, response.headers.get("retry-after"))
    return call.parse(response)


def _counted(data: bytes, report: Progress, chunk: int = 1 << 16) -> Iterator[bytes]:
    report(0, len(data))
    for start in range(0, len(data), chunk):
        yield data[start : start + chunk]
        report(min(start + chunk, len(data)), len(data))


class _Base:
    def __init__(
        self,
        base_url: str,
        api_key: str | None,
        timeout: float | httpx.Timeout,
        retries: int,
        backoff: float,
        encoding: Encoding,
    ) -> None:
        self.base_url = base_url.rstrip("/")
        self.encoding = encoding
        self.retries = retries
        self.backoff = backoff
        # every request says which client it is (a server may refuse one too old for it: docs/compatibility.md)
        self._headers = {"Assetbridge-Client": __version__, "User-Agent": f"assetbridge-python/{__version__}"}
        if api_key:
            self._headers["Authorization"] = f"Bearer {api_key}"
        self._timeout = timeout if isinstance(timeout, httpx.Timeout) else httpx.Timeout(timeout)

    def _attempts(self, call: Call[Any]) -> int:
        return 1 + (self.retries if call.retry else 0)

    def _retry_delay(self, call: Call[Any], attempt: int, error: Exception) -> float:
        """The wait before the next attempt; on the last one, the error to raise (a network
        error becomes ServerUnreachable). Shared by the sync and the async client."""
        if attempt < self._attempts(call) - 1:
            return self._delay(attempt, error)
        if isinstance(error, httpx.TransportError):
            raise ServerUnreachable(f"{call.method} {call.path}: {error.__class__.__name__}: {error}") from error
        raise error

    def _delay(self, attempt: int, error: BaseException | None = None) -> float:
        """Jittered exponential backoff; at least the server's Retry-After hint, capped at MAX_RETRY_AFTER."""
        delay = self.backoff * (2**attempt) * (0.5 + random.random())
        hint = getattr(error, "retry_after", None)
        return max(delay, min(hint, MAX_RETRY_AFTER)) if hint else delay

    def _request_args(self, call: Call[Any]) -> dict[str, Any]:
        args: dict[str, Any] = {"params": call.params, "headers": call.headers or None}
        if call.json is not None:
            args["json"] = call.json
        if call.content is not None:
            args["content"] = call.content
        if call.timeout is not None:
            args["timeout"] = call.timeout
        return args


class AssetBridgeClient(_Routes, _Base):
    """Synchronous client. ``timeout`` in seconds (or an httpx.Timeout); 5xx and network errors
    are retried ``retries`` times for idempotent calls (GETs, PUT, submissions, imports and merges
    with their key). ``verify``: an ssl.SSLContext that trusts the server's certificate (e.g.
    ``ssl.create_default_context(cafile="cert.pem")``), or True for the system's store."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        retries: int = 3,
        backoff: float = 0.2,
        encoding: Encoding = "b64",
        verify: ssl.SSLContext | bool = True,
    ) -> None:
        _Base.__init__(self, base_url, api_key, timeout, retries, backoff, encoding)
        self._http = httpx.Client(base_url=self.base_url, headers=self._headers, timeout=self._timeout, verify=verify)

    def _execute(self, call: Call[T]) -> T:
        for attempt in range(self._attempts(call)):
            try:
                return _parse(call, self._send(call))
            except (httpx.TransportError, ServerError, RateLimited) as exc:
                delay = self._retry_delay(call, attempt, exc)
            time.sleep(delay)
        raise AssertionError("unreachable")

    def _send(self, call: Call[Any]) -> httpx.Response:
        args = self._request_args(call)
        if call.progress is None:
            return self._http.request(call.method, call.path, **args)
        report = call.progress
        if call.content is not None:  # an upload: the body in chunks, counted as they are sent
            data = call.content
            args["content"] = _counted(data, report)
            args["headers"] = {**(args["headers"] or {}), "Content-Length": str(len(data))}
            return self._http.request(call.method, call.path, **args)
        with self._http.stream(call.method, call.path, **args) as response:  # a download
            total = int(response.headers["content-length"]) if "content-length" in response.headers else None
            chunks, done = [], 0
            for chunk in response.iter_bytes():
                chunks.append(chunk)
                done += len(chunk)
                report(done, total)
            headers = [(k, v) for k, v in response.headers.items() if k.lower() != "content-encoding"]  # decoded
            return httpx.Response(
                response.status_code, headers=headers, content=b"".join(chunks), request=response.request
            )

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> AssetBridgeClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


if TYPE_CHECKING:

    class _AsyncRoutes:
        """The routes as a mypy user of the async client awaits them: _Routes' signatures, each a
        coroutine. Written out from _Routes; tests/client/test_async_types.py keeps the two in step."""

        async def create_library(
            self,
            name: str,
            feature_space: str,
            dim: int,
            prompt_len: int,
            k_max: int = 32,
            lam: float = 0.4,
            tau: float = 0.7,
            merge_rule: str = "paper",
            admission: dict[str, Any] | None = None,
        ) -> LibraryOut: ...
        async def get_library(self, name: str) -> LibraryOut: ...
        async def list_libraries(self, cursor: str | None = None, limit: int = 100) -> LibraryPage: ...
        async def update_library(self, name: str, **changes: Any) -> LibraryOut: ...
        async def delete_library(self, name: str) -> None: ...
        async def put_source_stats(self, name: str, layers: Any, actions: Any = None) -> dict[str, int]: ...
        async def get_source_stats(self, name: str) -> np.ndarray: ...
        async def get_source_actions(self, name: str) -> np.ndarray | None: ...
        async def get_source(self, name: str) -> tuple[np.ndarray, np.ndarray | None]: ...
        async def submit_asset(
            self,
            name: str,
            prompt: Any,
            mean: Any,
            std: Any,
            uncertainty: float,
            agent_id: str | None = None,
            idempotency_key: str | None = None,
        ) -> SubmitResponse: ...
        async def list_assets(
            self, name: str, cursor: str | None = None, limit: int = 100, include_tensors: bool = False
        ) -> AssetPage: ...
        async def get_asset(self, name: str, asset_id: str, include_tensors: bool = False) -> AssetOut: ...
        async def delete_asset(self, name: str, asset_id: str) -> None: ...
        async def bridge(
            self,
            name: str,
            mean: Any,
            std: Any,
            method: BridgeMethod = "exact",
            timeout: float | None = None,
            weights: WeightsShown = "all",
        ) -> Bridge: ...
        async def bridges(
            self,
            name: str,
            targets: Any,
            method: BridgeMethod = "exact",
            timeout: float | None = None,
            weights: WeightsShown = "all",
        ) -> list[Bridge]: ...
        async def export_library(self, name: str, progress: Progress | None = None) -> bytes: ...
        async def import_library(
            self,
            name: str,
            data: bytes,
            force: bool = False,
            idempotency_key: str | None = None,
            progress: Progress | None = None,
        ) -> MergeResult: ...
        async def merge_libraries(
            self, name: str, sources: Sequence[str], idempotency_key: str | None = None
        ) -> MergeResult: ...
        async def contributions(self, name: str, key_id: str) -> Contributions: ...
        async def remove_contributions(self, name: str, key_id: str) -> ContributionsRemoved: ...
        async def create_snapshot(self, name: str) -> SnapshotOut: ...
        async def list_snapshots(self, name: str) -> list[SnapshotOut]: ...
        async def get_snapshot(self, name: str, snapshot_id: str) -> SnapshotOut: ...
        async def restore_snapshot(self, name: str, snapshot_id: str) -> LibraryOut: ...
        async def delete_snapshot(self, name: str, snapshot_id: str) -> None: ...
        async def events(
            self,
            name: str,
            cursor: str | None = None,
            limit: int = 100,
            kinds: Sequence[str] | None = None,
            actor: str | None = None,
            since: datetime | None = None,
            after: int | None = None,
            newest_first: bool = False,
        ) -> EventPage: ...
        async def create_key(self, role: str, libraries: Sequence[str] | None = None) -> KeyCreated: ...
        async def list_keys(self) -> list[KeyOut]: ...
        async def delete_key(self, key_id: str) -> None: ...
        async def healthz(self) -> dict[str, str]: ...
        async def server_version(self) -> str | None: ...

    _AsyncRoutesBase = _AsyncRoutes
else:
    _AsyncRoutesBase = _Routes


class AsyncAssetBridgeClient(_AsyncRoutesBase, _Base):
    """The same routes as AssetBridgeClient; every method returns a coroutine of the type the
    sync client returns, and is typed so (await them)."""

    def __init__(
        self,
        base_url: str,
        api_key: str | None = None,
        timeout: float | httpx.Timeout = DEFAULT_TIMEOUT,
        retries: int = 3,
        backoff: float = 0.2,
        encoding: Encoding = "b64",
        verify: ssl.SSLContext | bool = True,
    ) -> None:
        _Base.__init__(self, base_url, api_key, timeout, retries, backoff, encoding)
        self._http = httpx.AsyncClient(
            base_url=self.base_url, headers=self._headers, timeout=self._timeout, verify=verify
        )

    async def _execute(self, call: Call[T]) -> T:
        for attempt in range(self._attempts(call)):
            try:
                return _parse(call, await self._http.request(call.method, call.path, **self._request_args(call)))
            except (httpx.TransportError, ServerError, RateLimited) as exc:
                delay = self._retry_delay(call, attempt, exc)
            await asyncio.sleep(delay)
        raise AssertionError("unreachable")

    async def aclose(self) -> None:
        await self._http.aclose()

    async def __aenter__(self) -> AsyncAssetBridgeClient:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.aclose()


__all__ = ["APIError", "AssetBridgeClient", "AsyncAssetBridgeClient"]

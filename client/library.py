"""The library an agent talks to, behind one interface: local, remote, or remote with an offline copy.

The step loop only calls ``spec``, ``bridge``, ``submit`` and ``source_stats``;
it cannot tell the implementations apart.

- LocalLibrary: core.Library in this process; saves to and loads from the same
  safetensors file the server exports.
- RemoteLibrary: every call goes to the server.
- CachedRemoteLibrary: bridges go to the server but never wait longer than
  ``bridge_timeout`` (default 50 ms); on a timeout or an unreachable server they
  are computed from the last synced copy. Submissions are written to a spool
  directory first and delivered by a background thread, each with its own
  Idempotency-Key, so every one arrives exactly once when the server is back.
"""

from __future__ import annotations

import json
import logging
import os
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor
from concurrent.futures import TimeoutError as FutureTimeout
from dataclasses import replace
from pathlib import Path
from typing import Any, Protocol

import numpy as np
from numpy.typing import ArrayLike

from assetbridge.core import (
    MERGE_RULES,
    Asset,
    Bridge,
    BridgeMethod,
    Library,
    LibrarySpec,
    ServedBy,
    WeightsShown,
    split_stats,
)
from assetbridge.schemas import Matrix, Vector, __version__
from assetbridge.schemas.library_file import LibraryFile

from .errors import APIError, AssetBridgeError, NotFound, ServerError, ServerUnreachable
from .http import AssetBridgeClient

log = logging.getLogger("assetbridge.client")

_warming: threading.Thread | None = None
_warming_lock = threading.Lock()


def warm_up_solver() -> threading.Thread:
    """Load the compiled bridge solver (about a second from numba's cache, ~10 s the first time on
    a machine) in a background thread, once per process, so that a robot's first local bridge does
    not stall its step loop; a bridge that comes sooner simply waits for the load. Returns the thread."""
    global _warming
    with _warming_lock:
        if _warming is None:
            from assetbridge.core.bridge import warm_up

            _warming = threading.Thread(target=warm_up, name="assetbridge-solver-warm-up", daemon=True)
            _warming.start()
        return _warming


class AssetLibrary(Protocol):
    @property
    def spec(self) -> LibrarySpec: ...

    def bridge(self, stats: np.ndarray, method: BridgeMethod = "exact", weights: WeightsShown = "support") -> Bridge:
        """The bridge for target statistics [mean; std]; its weights list the assets it mixes (weight > 0)
        unless weights="all" asks for every asset's (a large library's answer is then mostly zeros)."""
        ...

    def submit(self, prompt: np.ndarray, stats: np.ndarray, uncertainty: float, agent_id: str | None = None) -> str: ...

    def source_stats(self) -> np.ndarray | None: ...


def source_actions_of(library: AssetLibrary) -> np.ndarray | None:
    """The library's source action prior (A,), for the prior test, or None: a library class written before
    the prior (with no source_actions method) has none."""
    read = getattr(library, "source_actions", None)
    return None if read is None else read()


def _bridged(
    library: Library, stats: np.ndarray, method: BridgeMethod, weights: WeightsShown, served_by: ServedBy
) -> Bridge:
    answer = library.bridge(stats, method, weights)
    return answer if answer.empty else replace(answer, served_by=served_by)


class LocalLibrary:
    """core.Library in this process (one robot alone, or an offline benchmark)."""

    def __init__(self, spec_or_library: LibrarySpec | Library) -> None:
        self.library = spec_or_library if isinstance(spec_or_library, Library) else Library(spec_or_library)
        self._lock = threading.Lock()
        warm_up_solver()

    @property
    def spec(self) -> LibrarySpec:
        return self.library.spec

    def bridge(self, stats: np.ndarray, method: BridgeMethod = "exact", weights: WeightsShown = "support") -> Bridge:
        with self._lock:
            return _bridged(self.library, stats, method, weights, "local")

    def submit(self, prompt: ArrayLike, stats: ArrayLike, uncertainty: float, agent_id: str | None = None) -> str:
        with self._lock:
            return self.library.submit(prompt, stats, uncertainty, agent_id=agent_id).action

    def source_stats(self) -> np.ndarray | None:
        return self.library.source_stats

    def source_actions(self) -> np.ndarray | None:
        return self.library.source_actions

    def set_source_stats(self, layers: np.ndarray, actions: np.ndarray | None = None) -> None:
        """layers (M, 2C); actions, if given, the source's action prior (A,), else the library's stays."""
        with self._lock:
            self.library.set_source_stats(layers, actions)

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the library as the same safetensors file the server exports."""
        with self._lock:
            data = LibraryFile.from_library(self.library, {"saved_by": "LocalLibrary"}).encode()
        _atomic_write(Path(path), data)

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> LocalLibrary:
        """Read a library file (from save() or a server export); validated, never unpickled."""
        return cls(LibraryFile.decode(Path(path).read_bytes()).to_library())


class RemoteLibrary:
    """Every call goes to the server. bridge_timeout bounds the wait for a bridge."""

    def __init__(self, client: AssetBridgeClient, name: str, bridge_timeout: float = 0.05) -> None:
        self.client = client
        self.name = name
        self.bridge_timeout = bridge_timeout
        info = client.get_library(name)
        self.spec = _spec_of(info)

    def bridge(self, stats: np.ndarray, method: BridgeMethod = "exact", weights: WeightsShown = "support") -> Bridge:
        start = time.perf_counter()
        answer = self.client.bridge(self.name, *split_stats(stats), method, self.bridge_timeout, weights)
        return replace(answer, network_s=time.perf_counter() - start)

    def submit(self, prompt: ArrayLike, stats: ArrayLike, uncertainty: float, agent_id: str | None = None) -> str:
        return self.client.submit_asset(self.name, prompt, *split_stats(stats), uncertainty, agent_id).action

    def source_stats(self) -> np.ndarray | None:
        try:
            return self.client.get_source_stats(self.name)
        except NotFound:
            return None

    def source_actions(self) -> np.ndarray | None:
        try:
            return self.client.get_source_actions(self.name)
        except NotFound:
            return None


class CachedRemoteLibrary:
    """A remote library that keeps the robot going when the server is slow or down.

    spool_dir holds submissions not yet acknowledged (one JSON file each, with
    its Idempotency-Key); rejected/ beneath it keeps those the server refused
    for good (4xx), with the reason. After an unreachable server, the remote
    is not asked again for ``retry_after`` seconds.

    copy_path: a library file that keeps the offline copy across restarts. If it exists it is the
    copy at start (its settings and source statistics included), so a robot that boots while the
    server is unreachable still bridges from the library it last saw; every sync that changes the
    copy rewrites it. A file of `assetbridge library export` seeds a robot that never reached the server.
    """

    def __init__(
        self,
        client: AssetBridgeClient,
        name: str,
        spool_dir: str | os.PathLike[str],
        bridge_timeout: float = 0.05,
        retry_after: float = 1.0,
        sync_interval: float = 5.0,
        spec: LibrarySpec | None = None,
        copy_path: str | os.PathLike[str] | None = None,
    ) -> None:
        self.client = client
        self.name = name
        self.bridge_timeout = bridge_timeout
        self.retry_after = retry_after
        self.sync_interval = sync_interval
        self.spool = Path(spool_dir)
        self.rejected = self.spool / "rejected"
        self.rejected.mkdir(parents=True, exist_ok=True)
        self._copy: Library | None = None
        self._synced_version: int | None = None
        self._dirty = False  # local submissions applied to the copy since the last sync
        self._source: np.ndarray | None = None
        self._actions: np.ndarray | None = None
        self._copy_lock = threading.Lock()
        self._down_until = 0.0
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._executor = ThreadPoolExecutor(max_workers=2, thread_name_prefix="assetbridge-bridge")
        self.delivered = 0
        warm_up_solver()  # its fallback bridges are solved here
        self.copy_path = None if copy_path is None else Path(copy_path)
        if self.copy_path is not None and self.copy_path.exists():
            saved = LibraryFile.decode(self.copy_path.read_bytes()).to_library()
            self._copy, self._source, self._actions = saved, saved.source_stats, saved.source_actions
            spec = spec or saved.spec
        self.spec = spec or self._fetch_spec()
        self.sync()
        self._thread = threading.Thread(target=self._deliver_forever, name="assetbridge-delivery", daemon=True)
        self._thread.start()

    # ---- the interface -------------------------------------------------------------

    def bridge(self, stats: np.ndarray, method: BridgeMethod = "exact", weights: WeightsShown = "support") -> Bridge:
        if time.monotonic() >= self._down_until:
            start = time.perf_counter()
            future = self._executor.submit(
                self.client.bridge, self.name, *split_stats(stats), method, self.bridge_timeout, weights
            )
            try:
                return replace(future.result(timeout=self.bridge_timeout), network_s=time.perf_counter() - start)
            except (FutureTimeout, ServerUnreachable, ServerError) as exc:
                self._mark_down(exc)
        with self._copy_lock:
            if self._copy is None:
                return Bridge.nothing(0)
            return _bridged(self._copy, stats, method, weights, "cache")

    def submit(self, prompt: ArrayLike, stats: ArrayLike, uncertainty: float, agent_id: str | None = None) -> str:
        """Spool the submission (durable at once) and return "queued"; delivery is in the background."""
        prompt, stats = np.asarray(prompt, dtype=np.float32), np.asarray(stats, dtype=np.float32)
        if prompt.shape != (self.spec.prompt_len, self.spec.dim) or stats.shape != (self.spec.stats_dim,):
            raise ValueError(
                f"asset shapes prompt {prompt.shape}, stats {stats.shape} do not fit library {self.name!r} "
                f"(prompt ({self.spec.prompt_len}, {self.spec.dim}), stats ({self.spec.stats_dim},))"
            )
        record = {
            "key": uuid.uuid4().hex,
            "created": time.time(),
            "prompt": Matrix(prompt).encode("b64"),
            "mean": Vector(split_stats(stats)[0]).encode("b64"),
            "std": Vector(split_stats(stats)[1]).encode("b64"),
            "uncertainty": float(uncertainty),
            "agent_id": agent_id,
        }
        _atomic_write(self.spool / f"{time.time_ns():020d}-{record['key']}.json", json.dumps(record).encode())
        with self._copy_lock:  # offline bridges see it too, until the next sync replaces the copy
            if self._copy is not None:
                self._copy.submit(prompt, stats, uncertainty, agent_id=agent_id)
                self._dirty = True
        self._wake.set()
        return "queued"

    def source_stats(self) -> np.ndarray | None:
        return self._source

    def source_actions(self) -> np.ndarray | None:
        return self._actions

    # ---- sync and delivery ----------------------------------------------------------

    def pending(self) -> int:
        return len(list(self.spool.glob("*.json")))

    def flush(self, timeout: float = 30.0) -> bool:
        """Wait until every spooled submission is acknowledged; False on timeout."""
        deadline = time.monotonic() + timeout
        while self.pending():
            if time.monotonic() > deadline:
                return False
            self._wake.set()
            time.sleep(0.02)
        return True

    def sync(self) -> bool:
        """Replace the local copy with the server's library; False if the server is unreachable."""
        try:
            info = self.client.get_library(self.name)
            with self._copy_lock:
                # The copy's own version moves with local submissions, so compare the server's version at
                # the last sync, and re-download whenever local submissions were applied since.
                if self._copy is not None and self._synced_version == info.version and not self._dirty:
                    return True
            assets: list[Asset] = []
            cursor: str | None = None
            while True:
                page = self.client.list_assets(self.name, cursor=cursor, limit=500, include_tensors=True)
                assets += [a.to_asset() for a in page.items]
                cursor = page.next_cursor
                if not cursor:
                    break
            try:
                source: np.ndarray | None
                actions: np.ndarray | None
                source, actions = self.client.get_source(self.name)  # one request for both
            except NotFound:
                source = actions = None
        except (ServerUnreachable, ServerError) as exc:
            self._mark_down(exc)
            return False
        copy = Library(
            spec=_spec_of(info),
            assets=assets,
            source_stats=source,
            source_actions=actions,
            version=info.version,
            submissions=info.submissions,
        )
        with self._copy_lock:
            self._copy, self._source, self._actions, self.spec = copy, source, actions, copy.spec
            self._synced_version, self._dirty = info.version, False
        if self.copy_path is not None:
            provenance = {"library": self.name, "version": info.version, "synced_at": time.time()}
            _atomic_write(self.copy_path, LibraryFile.from_library(copy, provenance).encode())
        return True

    def close(self, flush_timeout: float = 0.0) -> None:
        if flush_timeout:
            self.flush(flush_timeout)
        self._stop.set()
        self._wake.set()
        self._thread.join(timeout=5)
        self._executor.shutdown(wait=False, cancel_futures=True)

    def _fetch_spec(self) -> LibrarySpec:
        return _spec_of(self.client.get_library(self.name))

    def _mark_down(self, exc: BaseException) -> None:
        if time.monotonic() >= self._down_until:
            log.warning("assetbridge server unreachable (%s); bridging from the local copy", exc.__class__.__name__)
        self._down_until = time.monotonic() + self.retry_after

    def _deliver_forever(self) -> None:
        last_sync = time.monotonic()
        while not self._stop.is_set():
            delivered_any, failed = self._deliver_pending()
            now = time.monotonic()
            if (delivered_any or now - last_sync > self.sync_interval) and not failed:
                self.sync()
                last_sync = now
            self._wake.wait(timeout=self.retry_after if failed else self.sync_interval)
            self._wake.clear()

    def _deliver_pending(self) -> tuple[bool, bool]:
        """Deliver spooled submissions in order; stop at the first that cannot reach the server."""
        delivered_any = False
        for path in sorted(self.spool.glob("*.json")):
            if self._stop.is_set():
                break
            record = json.loads(path.read_text())
            try:
                self.client.submit_asset(
                    self.name,
                    Matrix.decode(record["prompt"]).array,
                    Vector.decode(record["mean"]).array,
                    Vector.decode(record["std"]).array,
                    record["uncertainty"],
                    record.get("agent_id"),
                    idempotency_key=record["key"],
                )
            except (ServerUnreachable, ServerError) as exc:
                self._mark_down(exc)
                return delivered_any, True
            except APIError as exc:  # refused for good: keep it, with the reason, out of the queue
                log.error("submission %s refused by the server: %s", record["key"], exc)
                record["refused"] = {"status": exc.status, "detail": exc.detail}
                _atomic_write(self.rejected / path.name, json.dumps(record).encode())
                path.unlink(missing_ok=True)
                continue
            except AssetBridgeError as exc:  # pragma: no cover - any other client error: retry later
                log.error("submission %s failed: %s", record["key"], exc)
                return delivered_any, True
            path.unlink(missing_ok=True)
            delivered_any = True
            self.delivered += 1
        return delivered_any, False


def _spec_of(info: Any) -> LibrarySpec:
    """The library's spec from the server's answer. A newer server may name a merge rule this client
    does not know: the answer parses, but a local copy could not merge by it, so this says why."""
    merge_rule = getattr(info, "merge_rule", None)
    if merge_rule is not None and merge_rule not in MERGE_RULES:
        raise AssetBridgeError(
            f"library {getattr(info, 'name', '?')!r} merges by {merge_rule!r}, which this client ({__version__}) "
            "does not know; upgrade the client to keep a local copy of it"
        )
    return LibrarySpec.from_mapping(info)


def _atomic_write(path: Path, data: bytes) -> None:
    """Write-then-rename, fsynced: a crash leaves the old file or the new one, never half of one."""
    tmp = path.with_name(f".{path.name}.{uuid.uuid4().hex}.tmp")
    with open(tmp, "wb") as f:
        f.write(data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)

"""The ASGI layers around the routes, outermost first in a request's path: the version header
and the oldest client served, metrics, the body limit, the bridge's fast path (routes/bridge.py),
the request deadline, the docs' and console's security headers, and the submission gate."""

from __future__ import annotations

import asyncio
import json
import logging
import time

from starlette.types import ASGIApp, Message, Receive, Scope, Send

from assetbridge.schemas import __version__

from .asgi import route_path
from .errors import over_limit
from .metrics import Metrics
from .routes import library_path

log = logging.getLogger("assetbridge.server")

IMPORT_SUFFIX = "/import"

# The console's policy: its own scripts and styles only, calls only to this server, no frames, no
# plugins, no inline script or style (the page builds its DOM from text, never from HTML).
CONSOLE_POLICY = (
    b"default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self' data:; "
    b"frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)


class SubmissionGate:
    """429 for a submission from a key this process already refused, before its body is read:
    a flooding agent costs a header lookup, not a JSON parse and a transaction."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        refusal = self._refusal(scope)
        if refusal is None:
            return await self.app(scope, receive, send)
        detail, wait = refusal
        state = scope["app"].state
        state.metrics.refusals.labels(reason="rate_limited").inc()
        scope["route"] = state.submit_route  # counted under its route, as the service's own 429s are
        await _send_error(send, 429, detail, retry_after=wait)

    @staticmethod
    def _refusal(scope: Scope) -> tuple[str, int] | None:
        if scope["type"] != "http" or scope["method"] != "POST":
            return None
        match = _SUBMIT_PATH.match(route_path(scope))
        if match is None:
            return None
        state = scope["app"].state
        principal = state.authenticator.cached(dict(scope["headers"]).get(b"authorization", b"").decode("latin-1"))
        if principal is None or principal.role != "agent":
            return None
        found = state.service.limited_for(match.group(1), principal.key_id)
        if found is None:
            return None
        return over_limit(principal.key_id, match.group(1), *found), found[0]


_SUBMIT_PATH = library_path("assets")


class DeadlineMiddleware:
    """503 with Retry-After for an API request not answered within the deadline.

    A database that accepts connections and never answers holds a request's thread; the
    request is answered 503 at the deadline while its work goes on in the background (its
    late answer is dropped), so /healthz and requests that need no database keep answering.
    Its outcome is unknown to the caller: writes that may be retried carry an Idempotency-Key.
    """

    def __init__(self, app: ASGIApp, seconds: float, retry_after: int) -> None:
        self.app = app
        self.seconds = seconds
        self.retry_after = retry_after

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = route_path(scope) if scope["type"] == "http" else ""
        if not (path.startswith("/v1/") or path == "/readyz") or path.endswith(IMPORT_SUFFIX):
            return await self.app(scope, receive, send)  # imports stream large bodies: their own limits
        state = {"started": False, "late": False}

        async def tracked_send(message: Message) -> None:
            if state["late"]:
                return
            state["started"] = True
            await send(message)

        task = asyncio.ensure_future(self.app(scope, receive, tracked_send))
        done, _ = await asyncio.wait({task}, timeout=self.seconds)
        if task in done:
            return task.result()
        if state["started"]:  # the answer is on its way: let it finish
            return await task
        state["late"] = True
        task.add_done_callback(_drop_result)
        log.warning("%s %s: no answer within %.0f s; answered 503", scope["method"], scope["path"], self.seconds)
        await _send_error(
            send,
            503,
            f"no answer within {self.seconds:g} s (the database may be hung, or the worker is overloaded); retry later",
            self.retry_after,
        )


def _drop_result(task: asyncio.Future[None]) -> None:
    if not task.cancelled() and task.exception() is not None:
        log.info("a request answered 503 at its deadline later failed: %r", task.exception())


class BodyLimitMiddleware:
    """413 for bodies over the limit, by Content-Length or while streaming.

    Imports have their own, larger limit (enforced by that route).
    """

    def __init__(self, app: ASGIApp, limit: int) -> None:
        self.app = app
        self.limit = limit

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http" or route_path(scope).endswith(IMPORT_SUFFIX):
            return await self.app(scope, receive, send)
        declared = dict(scope["headers"]).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > self.limit:
            return await _too_large(send, self.limit)
        seen = 0
        refused = False

        async def limited_receive() -> Message:
            nonlocal seen, refused
            if refused:
                return {"type": "http.disconnect"}
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > self.limit:
                    # Answer 413 now; the app sees a disconnected client and its reply is dropped.
                    refused = True
                    await _too_large(send, self.limit)
                    return {"type": "http.disconnect"}
            return message

        async def guarded_send(message: Message) -> None:
            if not refused:
                await send(message)

        await self.app(scope, limited_receive, guarded_send)


async def _too_large(send: Send, limit: int) -> None:
    await _send_error(send, 413, f"request body exceeds the limit of {limit} bytes")


async def _send_error(send: Send, status: int, detail: str, retry_after: int | None = None) -> None:
    """A {"detail": ...} answer sent straight from a middleware (the app never sees the request)."""
    body = json.dumps({"detail": detail}).encode()
    headers = [(b"content-type", b"application/json"), (b"content-length", str(len(body)).encode())]
    if retry_after is not None:
        headers.append((b"retry-after", str(retry_after).encode()))
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


# The docs pages load only what this server serves (fastapi-offline); swagger-ui starts from an
# inline script and redoc runs its search in a blob: worker, so those two are allowed, nothing else.
DOCS_POLICY = (
    b"default-src 'self'; script-src 'self' 'unsafe-inline'; style-src 'self' 'unsafe-inline'; "
    b"img-src 'self' data:; worker-src 'self' blob:; connect-src 'self'; frame-ancestors 'none'; base-uri 'self'"
)


class DocsPolicyMiddleware:
    """Content-Security-Policy headers: the console's strict one on /console, the docs' on /docs
    and /redoc (and their static files); nosniff on both."""

    def __init__(self, app: ASGIApp) -> None:
        self.app = app

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        path = route_path(scope) if scope["type"] == "http" else ""
        if path.startswith("/console"):
            policy = CONSOLE_POLICY
        elif path.startswith("/docs") or path.startswith("/redoc") or path.startswith("/static-offline-docs"):
            policy = DOCS_POLICY
        else:
            return await self.app(scope, receive, send)

        async def with_policy(message: Message) -> None:
            if message["type"] == "http.response.start":
                extra = [(b"content-security-policy", policy), (b"x-content-type-options", b"nosniff")]
                message = {**message, "headers": [*message.get("headers", []), *extra]}
            await send(message)

        await self.app(scope, receive, with_policy)


SERVER_HEADER = b"assetbridge-server"
CLIENT_HEADER = b"assetbridge-client"


def parse_version(text: str | None) -> tuple[int, ...] | None:
    """(major, minor, patch) of "X.Y.Z" (anything after a "+" or "-" ignored), None if it is not one."""
    if not text:
        return None
    core = text.strip().split("+", 1)[0].split("-", 1)[0].split(".")
    if len(core) != 3 or not all(part.isdigit() for part in core):
        return None
    return tuple(int(part) for part in core)


def client_version(scope: Scope) -> str | None:
    return next((v.decode("latin-1") for k, v in scope.get("headers", ()) if k == CLIENT_HEADER), None)


def newer_client_hint(scope: Scope) -> str:
    """ " (the client says it is X, newer than this server): ...", or "" when it does not say it is newer."""
    said = client_version(scope)
    theirs, ours = parse_version(said), parse_version(__version__)
    if theirs is None or ours is None or theirs <= ours:
        return ""
    return f" (this server is {__version__}, older than the client's {said}: it may use what this server does not have)"


class VersionMiddleware:
    """Every answer says the server's version (Assetbridge-Server); a request from a client that says
    it is older than `oldest_client` gets 426 naming both (docs/compatibility.md)."""

    def __init__(self, app: ASGIApp, oldest_client: str | None) -> None:
        self.app = app
        self.oldest = parse_version(oldest_client)
        self.oldest_text = oldest_client
        self.header = (SERVER_HEADER, __version__.encode())

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)

        async def versioned(message: Message) -> None:
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), self.header]}
            await send(message)

        if self.oldest is not None:
            said = client_version(scope)
            theirs = parse_version(said)
            if theirs is not None and theirs < self.oldest and route_path(scope).startswith("/v1/"):
                detail = (
                    f"this server ({__version__}) serves clients from {self.oldest_text} on; this client is {said}: "
                    "upgrade it (pip install -U 'assetbridge[cli]')"
                )
                return await _send_error(versioned, 426, detail)
        await self.app(scope, receive, versioned)


class MetricsMiddleware:
    """Counts requests by route template and status, and times them."""

    def __init__(self, app: ASGIApp, metrics: Metrics) -> None:
        self.app = app
        self.metrics = metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start = time.perf_counter()
        status = 500

        async def recording_send(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, recording_send)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.requests.labels(method=scope["method"], route=route, status=str(status)).inc()
            self.metrics.latency.labels(route=route).observe(time.perf_counter() - start)

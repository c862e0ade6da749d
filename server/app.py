"""The FastAPI application: routes, error mapping, body limit, metrics.

A request enters a route (routes/), is validated by a schema (assetbridge.schemas),
and is answered by the service layer (service.py) over storage and core.
"""

from __future__ import annotations

import asyncio
import inspect
import json
import logging
import sys
import time
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exception_handlers import http_exception_handler
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.utils import get_openapi
from fastapi.responses import JSONResponse, RedirectResponse, Response
from fastapi.staticfiles import StaticFiles
from fastapi_offline import FastAPIOffline
from pydantic.json_schema import models_json_schema
from sqlalchemy.exc import DBAPIError, OperationalError
from sqlalchemy.exc import TimeoutError as PoolTimeout
from starlette.exceptions import HTTPException as StarletteHTTPException
from starlette.types import ASGIApp, Message, Receive, Scope, Send

from assetbridge.core.bridge import warm_up
from assetbridge.schemas import SpecMismatch, __version__

from .asgi import route_path
from .auth import Authenticator
from .db import open_database
from .errors import RateLimited, ServiceError, Unprocessable, over_limit
from .metrics import Metrics
from .retention import Retention, Sweeper
from .routes import assets, bridge, health, insight, keys, libraries, library_path, sharing, snapshots
from .schema_version import ensure_schema
from .service import LibraryService
from .settings import Settings, settings_from_env

log = logging.getLogger("assetbridge.server")

IMPORT_SUFFIX = "/import"


SWITCH_INTERVAL_S = 0.0005


def _telemetry(settings: Settings) -> dict[str, Any]:
    """FastAPI's native OpenTelemetry off unless asked for: on, FastAPI asks for the global tracer
    and meter providers on every request (environment lookups, 3% of a submission's CPU when none
    is configured). FastAPI releases before the option have no such per-request work."""
    if settings.opentelemetry or "telemetry" not in inspect.signature(FastAPI.__init__).parameters:
        return {}
    return {"telemetry": {"tracing": False, "metrics": False, "logs": False}}


def create_app(settings: Settings | None = None) -> FastAPI:
    """Build the app; migrates an empty database, refuses one at another schema revision."""
    settings = settings or settings_from_env()
    # Bridges and database calls run in worker threads; at the interpreter's default 5 ms switch
    # interval a thread waiting for the GIL (the event loop, or a finished solve) waits up to 5 ms
    # per hand-off. 0.5 ms keeps the hand-offs short (BENCHMARKS.md, "Reading the server table").
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    db = open_database(settings)
    ensure_schema(db.write_engine, settings.database_url)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        service = app.state.service
        service.start()
        retention = Retention.of_days(
            settings.event_retention_days,
            settings.bridge_count_retention_days,
            settings.bridge_count_hourly_after_days,
            settings.bridge_count_daily_after_days,
        )
        sweeper = Sweeper(db, retention, settings.retention_sweep_seconds)
        sweeper.start()
        warm_up()  # the compiled bridge loops, loaded before the first request rather than in it
        yield
        sweeper.stop()
        service.stop()
        db.dispose()

    app = FastAPIOffline(  # FastAPI whose /docs and /redoc load their scripts from this server
        lifespan=lifespan,
        title="assetbridge",
        version=__version__,
        summary="Shared test-time-adaptation assets: libraries, bridges, budget merges.",
        # operationId = the route function's name (unique across routes: tests/server/test_openapi.py),
        # so generated clients get short method names (submit_asset, not submit_asset_v1_libraries_..._post).
        generate_unique_id_function=lambda route: route.name,
        **_telemetry(settings),
    )
    app.state.settings = settings
    app.state.authenticator = authenticator = Authenticator(
        db, settings.admin_key.get_secret_value() if settings.admin_key else None, settings.auth_cache_seconds
    )
    app.state.service = LibraryService(
        db,
        idempotency_ttl=settings.idempotency_ttl_seconds,
        submit_rate_per_minute=settings.submit_rate_per_minute,
        snapshot_retention=settings.snapshot_retention,
        snapshot_budget=settings.snapshot_budget_bytes,
        bridge_freshness=settings.bridge_freshness_seconds,
        keys_revoked=authenticator.forget,
    )
    app.state.metrics = Metrics()
    for module in (libraries, assets, bridge, sharing, snapshots, insight, keys, health):
        app.include_router(module.router)
    app.state.submit_route = next(  # the submission gate labels its 429s with it (MetricsMiddleware)
        r
        for r in assets.router.routes
        if getattr(r, "path", "") == "/v1/libraries/{name}/assets" and "POST" in getattr(r, "methods", ())
    )
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]
    _mount_console(app)
    _install_error_handlers(app, settings)
    # From the inside out (the last added is outermost): a request meets the metrics, then the
    # body limit, then the bridge's fast path (which needs no database), then the deadline.
    app.add_middleware(SubmissionGate)
    app.add_middleware(DocsPolicyMiddleware)
    app.add_middleware(
        DeadlineMiddleware, seconds=settings.request_deadline_seconds, retry_after=settings.retry_after_seconds
    )
    app.add_middleware(bridge.BridgeFastPath)
    app.add_middleware(BodyLimitMiddleware, limit=settings.max_body_bytes)
    app.add_middleware(MetricsMiddleware, metrics=app.state.metrics)
    app.add_middleware(VersionMiddleware, oldest_client=settings.oldest_client)
    return app


CONSOLE = Path(__file__).with_name("console")
# The console's policy: its own scripts and styles only, calls only to this server, no frames, no
# plugins, no inline script or style (the page builds its DOM from text, never from HTML).
CONSOLE_POLICY = (
    b"default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self' data:; "
    b"frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)


def _mount_console(app: FastAPI) -> None:
    """The operators' console at /console/: static ES modules, no build step, relative URLs."""

    @app.get("/console", include_in_schema=False)
    async def _console_root() -> RedirectResponse:
        return RedirectResponse("console/", status_code=307)  # relative: works behind a path prefix

    app.mount("/console", StaticFiles(directory=CONSOLE, html=True), name="console")


def _openapi(app: FastAPI) -> dict[str, Any]:
    """FastAPI's document plus the request bodies the bridge routes parse themselves, as named
    components (every reused schema is a component: tests/server/test_openapi.py)."""
    if app.openapi_schema is None:
        document = get_openapi(
            title=app.title,
            version=app.version,
            summary=app.summary,
            routes=app.routes,
            separate_input_output_schemas=True,
        )
        _, definitions = models_json_schema(
            [(model, "validation") for model in bridge.BODY_MODELS], ref_template="#/components/schemas/{model}"
        )
        components = document.setdefault("components", {})
        for name, schema in definitions.get("$defs", {}).items():
            components.setdefault("schemas", {}).setdefault(name, schema)
        components["securitySchemes"] = {
            "apiKey": {"type": "http", "scheme": "bearer", "description": "an API key: Authorization: Bearer <key>"}
        }
        document["security"] = [{"apiKey": []}]
        for path in document["paths"].values():
            for operation in path.values():
                if "health" in operation.get("tags", ()):  # /healthz, /readyz, /metrics answer anyone
                    operation["security"] = []
        app.openapi_schema = document
    return app.openapi_schema


def _install_error_handlers(app: FastAPI, settings: Settings) -> None:
    @app.exception_handler(ServiceError)
    def _service_error(_request: Request, exc: ServiceError) -> JSONResponse:
        if isinstance(exc, Unprocessable):
            return JSONResponse(
                {"detail": [{"loc": list(exc.loc), "msg": exc.detail, "type": exc.kind}]}, status_code=422
            )
        headers = {"WWW-Authenticate": "Bearer"} if exc.status == 401 else None
        if isinstance(exc, RateLimited):
            headers = {"Retry-After": str(exc.retry_after)}
        return JSONResponse({"detail": exc.detail}, status_code=exc.status, headers=headers)

    @app.exception_handler(SpecMismatch)
    def _spec_mismatch(_request: Request, exc: SpecMismatch) -> JSONResponse:
        return JSONResponse({"detail": [exc.as_item()]}, status_code=422)

    @app.exception_handler(RequestValidationError)
    def _invalid(request: Request, exc: RequestValidationError) -> JSONResponse:
        # Keep loc/msg/type; drop the echoed input, which can be a whole tensor. A field this server
        # does not know, from a client that says it is newer, says so.
        hint = newer_client_hint(request.scope)
        items = [
            {
                "loc": list(e.get("loc", ())),
                "msg": str(e.get("msg", "")) + (hint if e.get("type") == "extra_forbidden" else ""),
                "type": str(e.get("type", "")),
            }
            for e in exc.errors()
        ]
        return JSONResponse({"detail": items}, status_code=422)

    @app.exception_handler(StarletteHTTPException)
    async def _http(request: Request, exc: StarletteHTTPException) -> Response:
        # a route or a method this server does not have, asked for by a newer client, says so
        hint = newer_client_hint(request.scope) if exc.status_code in (404, 405) else ""
        if hint and isinstance(exc.detail, str):
            exc = StarletteHTTPException(exc.status_code, exc.detail + hint, headers=exc.headers)
        return await http_exception_handler(request, exc)

    unlogged = {"since": 0.0, "count": 0}

    def _unavailable(_request: Request, exc: Exception) -> JSONResponse:
        # One line per 10 s of outage, not one per request: an outage under load would flood the log.
        unlogged["count"] += 1
        now = time.monotonic()
        if now - unlogged["since"] >= 10.0:
            log.warning(
                "database unavailable (%s): %d answers 503 since the last such line",
                exc.__class__.__name__,
                unlogged["count"],
            )
            unlogged["since"], unlogged["count"] = now, 0
        return JSONResponse(
            {"detail": "the database is unavailable; retry later"},
            status_code=503,
            headers={"Retry-After": str(settings.retry_after_seconds)},
        )

    @app.exception_handler(OperationalError)
    def _operational(request: Request, exc: OperationalError) -> JSONResponse:
        return _unavailable(request, exc)

    @app.exception_handler(PoolTimeout)
    def _pool_timeout(request: Request, exc: PoolTimeout) -> JSONResponse:
        return _unavailable(request, exc)

    @app.exception_handler(DBAPIError)
    def _dbapi(request: Request, exc: DBAPIError) -> JSONResponse:
        if exc.connection_invalidated:
            return _unavailable(request, exc)
        raise exc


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
            send, 503, f"no answer within {self.seconds:g} s (the database may be hung); retry later", self.retry_after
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

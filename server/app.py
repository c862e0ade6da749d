"""The FastAPI application: routes, error mapping, body limit, metrics.

A request enters a route (routes/), is validated by a schema (assetbridge.schemas),
and is answered by the service layer (service/) over storage and core; the ASGI layers
around the routes are in middleware.py.
"""

from __future__ import annotations

import inspect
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

from assetbridge.core.bridge import warm_up
from assetbridge.schemas import SpecMismatch, __version__

from .auth import Authenticator
from .db import open_database
from .errors import RateLimited, ServiceError, Unprocessable
from .metrics import Metrics
from .middleware import (
    BodyLimitMiddleware,
    DeadlineMiddleware,
    DocsPolicyMiddleware,
    MetricsMiddleware,
    SubmissionGate,
    VersionMiddleware,
    newer_client_hint,
)
from .retention import Retention, Sweeper
from .routes import assets, bridge, health, insight, keys, libraries, sharing, snapshots
from .schema_version import ensure_schema
from .service import LibraryService
from .settings import Settings, settings_from_env

log = logging.getLogger("assetbridge.server")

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
    app.openapi = lambda: _openapi(app)  # type: ignore[method-assign]  # FastAPI's documented way to extend its document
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

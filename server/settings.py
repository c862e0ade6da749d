"""Server settings: one pydantic-settings class, read from ASSETBRIDGE_* variables."""

from __future__ import annotations

from functools import lru_cache

from pydantic import Field, SecretStr
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="ASSETBRIDGE_", extra="ignore")

    database_url: str = Field(
        "sqlite:///./assetbridge.db", description="SQLAlchemy URL; sqlite:///file or postgresql+psycopg://..."
    )
    admin_key: SecretStr | None = Field(
        None, description="bootstrap admin key (never stored, compared in constant time)"
    )
    max_body_bytes: int = Field(4 << 20, ge=1024, description="request body limit; larger bodies get 413")
    max_import_bytes: int = Field(256 << 20, ge=1024, description="body limit of POST .../import")
    sqlite_busy_timeout_ms: int = Field(30_000, ge=0)
    db_pool_size: int = Field(10, ge=1)
    db_connect_timeout_seconds: int = Field(
        5, ge=1, description="PostgreSQL connect timeout; a database that does not answer gives 503 after this long"
    )
    auth_cache_seconds: float = Field(
        2.0, ge=0, description="per-process cache of key lookups; a revoked key may work this long on other processes"
    )
    request_deadline_seconds: float = Field(
        15.0,
        gt=0,
        description="an API request not answered within this long gets 503 with Retry-After (a hung database); imports excepted",
    )
    db_statement_timeout_ms: int = Field(
        30_000, ge=0, description="PostgreSQL statement_timeout and lock_timeout of every connection (0: none)"
    )
    retry_after_seconds: int = Field(2, ge=1, description="Retry-After sent with 503 when the database is unreachable")
    idempotency_ttl_seconds: float = Field(
        86_400.0,
        gt=0,
        description="how long an Idempotency-Key's answer is kept for replays; older ones are swept on the library's next write",
    )
    submit_rate_per_minute: int = Field(
        600,
        ge=1,
        description="default submissions per agent key per library per minute (a library's admission setting overrides it); more get 429",
    )
    bridge_freshness_seconds: float = Field(
        0.25,
        ge=0,
        le=60,
        description="a bridge is answered from this process's cached library without asking the database for its "
        "version when that was checked this recently (this process's own writes always invalidate it; another "
        "worker's show within this long); 0: check on every bridge",
    )
    opentelemetry: bool = Field(
        False,
        description="FastAPI's native OpenTelemetry spans and metrics (needs a provider configured in the process); "
        "off, the server asks no tracer or meter provider per request (the Prometheus /metrics are always on)",
    )
    event_retention_days: float = Field(
        0,
        ge=0,
        description="events (the audit trail, a row per submission) older than this many days are deleted (see "
        "retention_sweep_seconds); an asset's provenance and a key's contributions then show only the events kept. "
        "0: kept for ever",
    )
    bridge_count_retention_days: float = Field(
        90,
        ge=0,
        description="the console's bridge counts (a row per library and minute) older than this many days are "
        "deleted (see retention_sweep_seconds); 0: kept for ever",
    )
    retention_sweep_seconds: float = Field(
        3600.0, ge=1, description="how often each worker deletes the events and bridge counts past their retention"
    )
    snapshot_retention: int = Field(
        10,
        ge=0,
        description="automatic snapshots (before merge, import, lowering k_max, restore) kept per library; 0: none are taken",
    )


@lru_cache(maxsize=1)
def settings_from_env() -> Settings:
    return Settings()

"""Server settings: one pydantic-settings class, read from ASSETBRIDGE_* variables.

Every setting NAME is the variable ASSETBRIDGE_NAME, or ASSETBRIDGE_NAME_FILE naming a file that
holds it (Docker and Kubernetes secrets: the admin key and the database URL need not sit in the
environment). `assetbridge serve`'s flags override both. docs/deployment.md has the table.
"""

from __future__ import annotations

import os
from functools import lru_cache
from pathlib import Path
from typing import Any, Literal

from pydantic import Field, SecretStr
from pydantic.fields import FieldInfo
from pydantic_settings import BaseSettings, PydanticBaseSettingsSource, SettingsConfigDict

PREFIX = "ASSETBRIDGE_"


class SettingsFileError(ValueError):
    """An ASSETBRIDGE_*_FILE variable that cannot be used: its file is missing, or the plain variable is set too."""


class FileVariables(PydanticBaseSettingsSource):
    """ASSETBRIDGE_NAME_FILE: the setting is the file's text, without the line feed an editor
    leaves at its end. Giving both ASSETBRIDGE_NAME and ASSETBRIDGE_NAME_FILE is refused, since
    which one wins would be a guess."""

    def get_field_value(self, field: FieldInfo, field_name: str) -> tuple[Any, str, bool]:
        variable = f"{PREFIX}{field_name.upper()}_FILE"
        path = os.environ.get(variable)
        if not path:
            return None, field_name, False
        if os.environ.get(f"{PREFIX}{field_name.upper()}"):
            raise SettingsFileError(f"set {PREFIX}{field_name.upper()} or {variable}, not both")
        try:
            text = Path(path).read_text(encoding="utf-8")
        except OSError as exc:
            raise SettingsFileError(f"{variable}={path}: {exc.strerror or exc}") from None
        return text.rstrip("\r\n"), field_name, False

    def __call__(self) -> dict[str, Any]:
        values: dict[str, Any] = {}
        for name, info in self.settings_cls.model_fields.items():
            value, key, _ = self.get_field_value(info, name)
            if value is not None:
                values[key] = value
        return values


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix=PREFIX, extra="ignore")

    @classmethod
    def settings_customise_sources(
        cls,
        settings_cls: type[BaseSettings],
        init_settings: PydanticBaseSettingsSource,
        env_settings: PydanticBaseSettingsSource,
        dotenv_settings: PydanticBaseSettingsSource,
        file_secret_settings: PydanticBaseSettingsSource,
    ) -> tuple[PydanticBaseSettingsSource, ...]:
        return init_settings, env_settings, FileVariables(settings_cls)

    # ---- serving (`assetbridge serve`; its flags override these) ----
    host: str = Field("127.0.0.1", description="address to listen on (0.0.0.0: every interface, as in the image)")
    port: int = Field(8000, ge=0, le=65535, description="TCP port to listen on")
    workers: int = Field(
        1,
        ge=1,
        le=256,
        description="worker processes; each opens two connection pools (see db_pool_size), and /metrics sums them",
    )
    log_level: Literal["critical", "error", "warning", "info", "debug", "trace"] = Field(
        "info", description="critical, error, warning, info, debug or trace"
    )
    access_log: bool = Field(False, description="log every request (method, path, status); off by default for speed")
    ssl_certfile: str | None = Field(None, description="serve HTTPS with this PEM certificate (chain)")
    ssl_keyfile: str | None = Field(None, description="the certificate's PEM private key")
    proxy_headers: bool = Field(
        True, description="trust X-Forwarded-For / -Proto from the addresses in forwarded_allow_ips"
    )
    forwarded_allow_ips: str = Field(
        "127.0.0.1", description="comma-separated addresses (or *) whose X-Forwarded-* headers are trusted"
    )
    root_path: str = Field(
        "",
        pattern=r"^(/[^/\s]+)*$",
        description="the path prefix a reverse proxy serves this server under (e.g. /assetbridge), "
        "with the proxy stripping it; the console and /docs then link under it",
    )
    oldest_client: str | None = Field(
        None,
        pattern=r"^\d+\.\d+\.\d+$",
        description="refuse requests from clients that say (Assetbridge-Client header) they are older than this "
        "version, with 426 naming both versions; clients that say nothing are served (docs/compatibility.md)",
    )
    metrics_dir: str | None = Field(
        None,
        description="with several workers, where they keep their shared metric files "
        "(default: a fresh temporary folder, removed at exit)",
    )

    database_url: str = Field(
        "sqlite:///./assetbridge.db", description="SQLAlchemy URL; sqlite:///file or postgresql+psycopg://..."
    )
    admin_key: SecretStr | None = Field(
        None, description="bootstrap admin key (never stored, compared in constant time)"
    )
    max_body_bytes: int = Field(4 << 20, ge=1024, description="request body limit; larger bodies get 413")
    max_import_bytes: int = Field(256 << 20, ge=1024, description="body limit of POST .../import")
    sqlite_busy_timeout_ms: int = Field(
        30_000, ge=0, description="how long a SQLite writer waits for the database lock"
    )
    db_pool_size: int = Field(
        10,
        ge=1,
        description="connections each of a worker's two pools (reads, writes) keeps open; a server can open "
        "workers x 2 x (db_pool_size + db_max_overflow) in all, which serve compares with PostgreSQL's max_connections",
    )
    db_max_overflow: int = Field(10, ge=0, description="connections a pool may open beyond db_pool_size under load")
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
    bridge_count_hourly_after_days: float = Field(
        2,
        ge=0,
        description="the console's bridge counts older than this many days are kept per hour, not per minute "
        "(summed: every total stays right; 0: never)",
    )
    bridge_count_daily_after_days: float = Field(
        30, ge=0, description="and older than this many days, per day (0: never)"
    )
    retention_sweep_seconds: float = Field(
        3600.0, ge=1, description="how often each worker deletes the events and bridge counts past their retention"
    )
    snapshot_budget_bytes: int = Field(
        256 << 20,
        ge=0,
        description="bytes of snapshots kept per library: the oldest automatic ones are deleted to make room, and "
        "a manual snapshot that would not fit is refused (409); an automatic one that would not fit is not taken "
        "(logged); 0: no budget",
    )
    snapshot_retention: int = Field(
        10,
        ge=0,
        description="automatic snapshots (before merge, import, lowering k_max, restore) kept per library; 0: none are taken",
    )


@lru_cache(maxsize=1)
def settings_from_env() -> Settings:
    return Settings()

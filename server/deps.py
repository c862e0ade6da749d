"""FastAPI dependencies as Annotated aliases: the service and the calling key."""

from __future__ import annotations

from typing import Annotated

from fastapi import Depends, Header, Query, Request

from assetbridge.schemas import Encoding

from .auth import Principal, authenticate
from .metrics import Metrics
from .service import LibraryService
from .settings import Settings


def get_service(request: Request) -> LibraryService:
    return request.app.state.service


def get_settings(request: Request) -> Settings:
    return request.app.state.settings


def get_metrics(request: Request) -> Metrics:
    return request.app.state.metrics


def current_key(
    request: Request,
    authorization: Annotated[str | None, Header(description="Bearer <API key>")] = None,
) -> Principal:
    settings: Settings = request.app.state.settings
    env_key = settings.admin_key.get_secret_value() if settings.admin_key else None
    with request.app.state.service.db.read() as session:
        return authenticate(session, authorization, env_key)


ServiceDep = Annotated[LibraryService, Depends(get_service)]
SettingsDep = Annotated[Settings, Depends(get_settings)]
MetricsDep = Annotated[Metrics, Depends(get_metrics)]
CurrentKey = Annotated[Principal, Depends(current_key)]
Cursor = Annotated[str | None, Query(max_length=512, description="next_cursor of the previous page")]
Limit = Annotated[int, Query(ge=1, le=500, description="page size")]
EncodingQuery = Annotated[Encoding, Query(description="tensor encoding of the answer")]

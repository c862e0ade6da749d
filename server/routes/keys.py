"""/v1/keys: admins create, list and revoke API keys. The secret is shown once.

A key only ever manages keys within its own role and scope (auth.Principal.covers):
a scoped admin creates agent or admin keys for its own libraries, lists only those,
and cannot see or revoke an unscoped key.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Request, Response, status
from sqlalchemy import select

from assetbridge.schemas import ID_PATTERN, KeyCreate, KeyCreated, KeyOut

from ..auth import create_key
from ..deps import CurrentKey, ServiceDep
from ..errors import ERRORS, NotFound
from ..models import ApiKeyRow

router = APIRouter(prefix="/v1/keys", tags=["keys"], responses=ERRORS)
KeyId = Annotated[str, Path(pattern=ID_PATTERN, min_length=1, max_length=64)]


def key_out(row: ApiKeyRow) -> KeyOut:
    return KeyOut(id=row.id, role=row.role, libraries=row.libraries, created_at=row.created_at)  # type: ignore[arg-type]


@router.post("", status_code=status.HTTP_201_CREATED, response_model=KeyCreated)
def create(body: KeyCreate, service: ServiceDep, key: CurrentKey) -> KeyCreated:
    key.authorize("admin")
    key.require_covers(body.role, body.libraries)  # the clearer refusal: what a key may manage
    key.authorize("admin", body=body)
    with service.db.write() as session:
        row, secret = create_key(session, body.role, body.libraries)
        return KeyCreated(**key_out(row).model_dump(), key=secret)


@router.get("", response_model=list[KeyOut])
def list_keys(service: ServiceDep, key: CurrentKey) -> list[KeyOut]:
    key.authorize("admin")
    with service.db.read() as session:
        rows = session.scalars(select(ApiKeyRow).order_by(ApiKeyRow.created_at))
        return [key_out(r) for r in rows if key.covers(r.role, r.libraries)]  # type: ignore[arg-type]


@router.delete("/{key_id}", status_code=status.HTTP_204_NO_CONTENT)
def revoke(key_id: KeyId, request: Request, service: ServiceDep, key: CurrentKey) -> Response:
    key.authorize("admin")
    with service.db.write() as session:
        row = session.get(ApiKeyRow, key_id)
        if row is None or not key.covers(row.role, row.libraries):  # type: ignore[arg-type]
            raise NotFound(f"key {key_id!r} not found")  # a key outside the caller's scope is not revealed
        session.delete(row)
    request.app.state.authenticator.forget()
    return Response(status_code=status.HTTP_204_NO_CONTENT)

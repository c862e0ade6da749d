"""/v1/keys: admins create, list and revoke API keys. The secret is shown once.

A key only ever manages keys within its own role and scope (auth.Principal.covers):
a scoped admin creates agent or admin keys for its own libraries, lists only those,
and cannot see or revoke an unscoped key.
"""

from __future__ import annotations

from typing import Annotated

from fastapi import APIRouter, Path, Response, status

from assetbridge.schemas import ID_PATTERN, KeyCreate, KeyCreated, KeyOut, KeySelf

from ..deps import AdminKey, CurrentKey, ServiceDep
from ..errors import ERRORS

router = APIRouter(prefix="/v1/keys", tags=["keys"], responses=ERRORS)
KeyId = Annotated[str, Path(pattern=ID_PATTERN, min_length=1, max_length=64)]


@router.post("", status_code=status.HTTP_201_CREATED, response_model=KeyCreated)
def create_key(body: KeyCreate, service: ServiceDep, key: AdminKey) -> KeyCreated:
    key.authorize("admin")
    key.require_covers(body.role, body.libraries)  # the clearer refusal: what a key may manage
    key.authorize("admin", body=body)
    return service.create_key(body)


@router.get("/me", response_model=KeySelf)
async def who_am_i(key: CurrentKey) -> KeySelf:
    """The calling key: its id, role and scope (the console shows who is signed in)."""
    return KeySelf(id=key.key_id, role=key.role, libraries=sorted(key.libraries) if key.libraries is not None else None)


@router.get("", response_model=list[KeyOut])
def list_keys(service: ServiceDep, key: CurrentKey) -> list[KeyOut]:
    key.authorize("admin")
    return service.list_keys(key)


@router.delete("/{key_id}", status_code=status.HTTP_204_NO_CONTENT)
def revoke_key(key_id: KeyId, service: ServiceDep, key: CurrentKey) -> Response:
    """The key stops at once on this server process, on the others within AUTH_CACHE_SECONDS."""
    key.authorize("admin")
    service.revoke_key(key_id, key)
    return Response(status_code=status.HTTP_204_NO_CONTENT)

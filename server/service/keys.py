"""API keys: a key only ever manages keys within its own role and scope (auth.Principal.covers).
Revoking a key also clears this process's cache of authenticated keys, so it stops at once here
(other processes within AUTH_CACHE_SECONDS)."""

from __future__ import annotations

from collections.abc import Callable

from sqlalchemy import select

from assetbridge.schemas import KeyCreate, KeyCreated, KeyOut

from ..auth import Principal, create_key
from ..errors import NotFound
from ..models import ApiKeyRow
from .base import Context
from .views import key_out


class Keys:
    def __init__(self, ctx: Context, revoked: Callable[[], None] = lambda: None) -> None:
        self.ctx = ctx
        self._revoked = revoked  # what else must forget keys when one is revoked (the authenticator's cache)

    def create(self, body: KeyCreate) -> KeyCreated:
        with self.ctx.db.write() as session:
            row, secret = create_key(session, body.role, body.libraries)
            return KeyCreated(**key_out(row).model_dump(), key=secret)

    def list(self, actor: Principal) -> list[KeyOut]:
        """The keys this caller may manage, oldest first."""
        with self.ctx.db.read() as session:
            rows = session.scalars(select(ApiKeyRow).order_by(ApiKeyRow.created_at))
            return [key_out(r) for r in rows if actor.covers(r.role, r.libraries)]

    def revoke(self, key_id: str, actor: Principal) -> None:
        with self.ctx.db.write() as session:
            row = session.get(ApiKeyRow, key_id)
            if row is None or not actor.covers(row.role, row.libraries):
                raise NotFound(f"key {key_id!r} not found")  # a key outside the caller's scope is not revealed
            session.delete(row)
        self._revoked()

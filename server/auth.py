"""API keys: random secrets stored only as SHA-256 hashes, roles and library scopes.

Keys are 32 random bytes, so a fast unsalted hash is enough to make a leaked
table useless; lookups go by hash and the final comparison is constant-time.

Authorisation has one rule, `Principal.authorize`: the key's role must allow the
action, and its scope must hold every library the request names: the one in the
path and every body field typed `LibraryRef` (found from the schema, so a new field
of that type is checked without a new line in a route). Managing keys adds one more
rule, `require_covers`: no key creates, lists or revokes a key with rights it lacks.
"""

from __future__ import annotations

import hashlib
import hmac
import secrets
import threading
import time
from collections.abc import Collection, Iterable
from dataclasses import dataclass
from functools import cache
from typing import Literal, cast

from pydantic import BaseModel
from sqlalchemy import select
from sqlalchemy.orm import Session

from assetbridge.schemas import NAMES_LIBRARY, Role

from .db import Database
from .errors import Forbidden, Unauthorized
from .models import ApiKeyRow

Action = Literal["read", "bridge", "submit", "admin"]
AGENT_ACTIONS: frozenset[str] = frozenset({"read", "bridge", "submit"})
KEY_PREFIX = "ab_"
ENV_ADMIN_ID = "env-admin"


@dataclass(frozen=True)
class Principal:
    key_id: str
    role: Role
    libraries: frozenset[str] | None  # None: every library

    def allows(self, action: Action, library: str | None = None) -> bool:
        if self.role != "admin" and action not in AGENT_ACTIONS:
            return False
        return library is None or self.libraries is None or library in self.libraries

    def require(self, action: Action, library: str | None = None) -> None:
        if not self.allows(action, library):
            where = f" on library {library!r}" if library else ""
            raise Forbidden(f"key {self.key_id!r} (role {self.role}) may not {action}{where}")

    def require_each(self, action: Action, libraries: Iterable[str]) -> None:
        """require() on every library a request names (a path and body fields alike)."""
        for library in libraries:
            self.require(action, library)

    def authorize(
        self, action: Action, library: str | None = None, body: BaseModel | None = None, copies_from: str | None = None
    ) -> None:
        """The one authorisation rule: the action on the path's library, on every library the body
        names, and on the library of this deployment whose assets the request copies (an import of
        its export is a merge by another route: the same rights)."""
        self.require(action, library)
        if body is not None:
            self.require_each(action, libraries_named(body))
        if copies_from is not None:
            self.require(action, copies_from)

    def covers(self, role: str, libraries: Collection[str] | None) -> bool:
        """A key with this role and scope has no right this principal lacks: an agent never
        covers an admin, and a scoped principal covers only keys scoped within its own
        libraries (never an unscoped one)."""
        if role == "admin" and self.role != "admin":
            return False
        if self.libraries is None:
            return True
        return libraries is not None and set(libraries) <= self.libraries

    def require_covers(self, role: Role, libraries: Collection[str] | None) -> None:
        if not self.covers(role, libraries):
            scope = "every library" if libraries is None else f"libraries {sorted(libraries)}"
            raise Forbidden(
                f"key {self.key_id!r} (role {self.role}, libraries "
                f"{'all' if self.libraries is None else sorted(self.libraries)}) may not manage a {role} key for "
                f"{scope}: a key can only create, list or revoke keys within its own role and scope"
            )


def hash_key(key: str) -> str:
    return hashlib.sha256(key.encode("utf-8")).hexdigest()


def new_key() -> tuple[str, str]:
    """(key id, secret)."""
    return secrets.token_hex(8), KEY_PREFIX + secrets.token_urlsafe(32)


def create_key(session: Session, role: Role, libraries: list[str] | None) -> tuple[ApiKeyRow, str]:
    key_id, secret = new_key()
    row = ApiKeyRow(
        id=key_id,
        key_hash=hash_key(secret),
        role=role,
        libraries=sorted(set(libraries)) if libraries is not None else None,
    )
    session.add(row)
    session.flush()
    return row, secret


class Authenticator:
    """Turns an Authorization header into a Principal.

    Lookups are cached per process for `ttl` seconds (keyed by the key's hash),
    so the hot bridge path costs no query; revoking a key clears this
    process's cache at once, other processes within `ttl`.
    """

    def __init__(self, db: Database, env_admin_key: str | None, ttl: float = 2.0) -> None:
        self.db = db
        self._env_digest = hash_key(env_admin_key) if env_admin_key else None
        self.ttl = ttl
        self._cache: dict[str, tuple[Principal, float]] = {}
        self._lock = threading.Lock()

    def cached(self, authorization: str | None) -> Principal | None:
        """The principal without touching the database, or None if a lookup is needed."""
        if not authorization or self._env_digest is None and not self._cache:
            return None
        secret = authorization.partition(" ")[2].strip()
        if not authorization[:7].lower() == "bearer " or not secret:
            return None
        digest = hash_key(secret)
        if self._env_digest is not None and hmac.compare_digest(digest, self._env_digest):
            return Principal(ENV_ADMIN_ID, "admin", None)
        cached = self._cache.get(digest)
        if cached is not None and cached[1] > time.monotonic():
            return cached[0]
        return None

    def authenticate(self, authorization: str | None) -> Principal:
        if not authorization:
            raise Unauthorized("missing Authorization: Bearer <key> header")
        scheme, _, secret = authorization.partition(" ")
        secret = secret.strip()
        if scheme.lower() != "bearer" or not secret:
            raise Unauthorized("the Authorization header must be 'Bearer <key>'")
        digest = hash_key(secret)
        if self._env_digest is not None and hmac.compare_digest(digest, self._env_digest):
            return Principal(ENV_ADMIN_ID, "admin", None)
        now = time.monotonic()
        cached = self._cache.get(digest)
        if cached is not None and cached[1] > now:
            return cached[0]
        with self.db.read() as session:
            row = session.scalars(select(ApiKeyRow).where(ApiKeyRow.key_hash == digest)).first()
        if row is None or not hmac.compare_digest(row.key_hash, digest):
            raise Unauthorized("unknown or revoked API key")
        principal = Principal(row.id, cast(Role, row.role), None if row.libraries is None else frozenset(row.libraries))
        if self.ttl > 0:
            with self._lock:
                if len(self._cache) > 10_000:
                    self._cache.clear()
                self._cache[digest] = (principal, now + self.ttl)
        return principal

    def forget(self) -> None:
        with self._lock:
            self._cache.clear()


def _marked(schema: object) -> bool:
    if isinstance(schema, dict):
        return bool(schema.get(NAMES_LIBRARY)) or any(_marked(v) for k, v in schema.items() if k != "$defs")
    if isinstance(schema, list):
        return any(_marked(v) for v in schema)
    return False


@cache
def library_fields(model: type[BaseModel]) -> tuple[str, ...]:
    """The fields of a request model that name libraries (typed LibraryRef, alone, in a list or optional)."""
    properties = model.model_json_schema().get("properties", {})
    return tuple(name for name, schema in properties.items() if _marked(schema))


def libraries_named(body: BaseModel) -> list[str]:
    """Every library a request body names, in field order."""
    names: list[str] = []
    for field in library_fields(type(body)):
        value = getattr(body, field)
        if isinstance(value, str):
            names.append(value)
        elif value is not None:
            names.extend(value)
    return names

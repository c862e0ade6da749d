"""Idempotency-Keys: a keyed write's first answer is stored with the hash of its request, and a
retry with the same key and the same body gets that answer back; the same key with another body
is a 422. Answers expire after the deployment's IDEMPOTENCY_TTL_SECONDS."""

from __future__ import annotations

import hashlib
from datetime import timedelta
from typing import Any

from sqlalchemy import delete
from sqlalchemy.orm import Session

from assetbridge.schemas import AssetSubmission

from .. import storage
from ..errors import Unprocessable
from ..models import IdempotencyRow, LibraryRow, utcnow


def request_hash(kind: str, payload: bytes) -> str:
    """The request hash an Idempotency-Key is bound to: the operation and its body."""
    return hashlib.sha256(kind.encode() + b"\0" + payload).hexdigest()


def submission_hash(body: AssetSubmission) -> str:
    digest = hashlib.sha256()
    for array in (body.prompt.array, body.mean.array, body.std.array):
        digest.update(str(array.shape).encode())
        digest.update(array.tobytes())
    digest.update(repr((float(body.uncertainty), body.agent_id)).encode())
    return digest.hexdigest()


def _conflict() -> Unprocessable:
    return Unprocessable(
        "this Idempotency-Key was used with a different body", ("header", "Idempotency-Key"), "idempotency_conflict"
    )


class Answers:
    """The stored answers of one library's keyed writes, within one write transaction (the caller
    holds the library's lock). `lookup` reads each key once; answers given in this transaction
    are replayed from memory, so a batch that carries one key twice answers the second from the first."""

    def __init__(self, session: Session, row: LibraryRow, ttl: timedelta, keys: list[str]) -> None:
        self.session, self.row = session, row
        self._known: dict[str, tuple[str, dict[str, Any]]] = {}
        if keys:
            session.execute(  # every keyed write first sweeps the library's expired answers
                delete(IdempotencyRow).where(
                    IdempotencyRow.library_id == row.id, IdempotencyRow.created_at < utcnow() - ttl
                )
            )
            for answer in storage.idempotency_answers(session, row.id, keys):
                self._known[answer.key] = (answer.request_hash, answer.response)

    @classmethod
    def of(cls, session: Session, row: LibraryRow, ttl: timedelta, key: str | None) -> Answers:
        """The answers a write with one Idempotency-Key (or none) may replay."""
        return cls(session, row, ttl, [key] if key else [])

    def replay(self, key: str | None, hashed: str) -> dict[str, Any] | None:
        """The answer already given for this key, None if it is new; 422 if it came with another body."""
        if not key or key not in self._known:
            return None
        stored_hash, response = self._known[key]
        if stored_hash != hashed:
            raise _conflict()
        return response

    def remember(self, key: str | None, hashed: str, response: dict[str, Any]) -> None:
        """Store this answer in the write's transaction. Nothing here can fail once the row is built."""
        if key:
            row = IdempotencyRow(
                library_id=self.row.id, key=key, request_hash=hashed, response=response, created_at=utcnow()
            )
            self._known[key] = (hashed, response)
            self.session.add(row)

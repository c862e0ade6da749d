"""Errors the service raises; app.py maps each to its status and a {"detail": ...} body."""

from __future__ import annotations

from typing import Any


class ServiceError(Exception):
    status = 400

    def __init__(self, detail: str) -> None:
        super().__init__(detail)
        self.detail = detail


class NotFound(ServiceError):
    status = 404


class Conflict(ServiceError):
    status = 409


class Unauthorized(ServiceError):
    status = 401


class Forbidden(ServiceError):
    status = 403


class BadRequest(ServiceError):
    status = 400


class PayloadTooLarge(ServiceError):
    status = 413


def over_limit(key_id: str, library: str, wait: int, limit: int) -> str:
    """The 429 of a key over a library's submission limit, from the request gate or the service: one text."""
    return (
        f"key {key_id} is over the submission limit of library {library!r} ({limit} per key per minute); "
        f"retry after {wait} s"
    )


class RateLimited(ServiceError):
    """A 429: this key sent more than the library allows; Retry-After says when to try again."""

    status = 429

    def __init__(self, detail: str, retry_after: int) -> None:
        super().__init__(detail)
        self.retry_after = retry_after


class Unprocessable(ServiceError):
    """A 422 for a request that parsed but cannot be applied (file does not fit, key reused)."""

    status = 422

    def __init__(self, detail: str, loc: tuple[str | int, ...] = ("body",), kind: str = "value_error") -> None:
        super().__init__(detail)
        self.loc = loc
        self.kind = kind


def documented(*statuses: int) -> dict[int | str, dict[str, Any]]:
    """OpenAPI `responses` entries for error statuses, all with the {"detail": ...} body."""
    from assetbridge.schemas import ErrorBody

    meaning = {
        400: "bad request (e.g. a cursor this server did not hand out)",
        401: "missing or unknown API key",
        403: "the key's role or scope does not allow this",
        404: "no such library, asset or key",
        409: "the name is taken, this file was already imported (?force=true imports it again), or a snapshot would not fit the budget",
        413: "request body over the limit",
        422: "a field is malformed, does not fit the library, or fails one of its admission checks (the location names it)",
        429: "this key made more submissions than the library allows per minute; retry after Retry-After seconds",
        503: "the database is unreachable; retry after Retry-After seconds",
    }
    return {s: {"model": ErrorBody, "description": meaning[s]} for s in statuses}


ERRORS = documented(400, 401, 403, 404, 409, 413, 422, 429, 503)

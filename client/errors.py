"""Typed errors of the client: the server's status and message, or the network's failure."""

from __future__ import annotations

from typing import Any


class AssetBridgeError(Exception):
    """Base of every error this client raises."""


class ServerUnreachable(AssetBridgeError):
    """No answer: connection refused, reset, or a timeout."""


class APIError(AssetBridgeError):
    """The server answered with an error status.

    status: the HTTP status; detail: the server's ``detail`` (a message, or a
    list of {loc, msg, type} items for validation errors).
    """

    status: int = 0

    def __init__(self, status: int, detail: Any, method: str = "", path: str = "") -> None:
        self.status = status
        self.detail = detail
        self.method = method
        self.path = path
        super().__init__(f"{method} {path} -> {status}: {self.message}")

    @property
    def message(self) -> str:
        if isinstance(self.detail, list):
            return "; ".join(
                f"{'.'.join(map(str, item.get('loc', [])))}: {item.get('msg', '')}" for item in self.detail
            )
        return str(self.detail)


class BadRequest(APIError):
    status = 400


class Unauthorized(APIError):
    status = 401


class Forbidden(APIError):
    status = 403


class NotFound(APIError):
    status = 404


class Conflict(APIError):
    status = 409


class PayloadTooLarge(APIError):
    status = 413


class ClientTooOld(APIError):
    """426: the server serves only clients from a version on (its ASSETBRIDGE_OLDEST_CLIENT); the
    message names both versions."""

    status = 426


class InvalidRequest(APIError):
    """422: a field is malformed or does not fit the library."""

    status = 422


class RateLimited(APIError):
    """429: this key sent more submissions than the library allows; retried after Retry-After
    for idempotent calls (a submission carries its Idempotency-Key), then raised.

    retry_after: seconds until the server accepts this key's next submission, or None."""

    status = 429
    retry_after: float | None = None


class ServerError(APIError):
    """5xx: retried for idempotent calls before it is raised.

    retry_after: the server's Retry-After hint in seconds (503 while its database is down), or None.
    """

    status = 500
    retry_after: float | None = None


_BY_STATUS: dict[int, type[APIError]] = {
    400: BadRequest,
    401: Unauthorized,
    403: Forbidden,
    404: NotFound,
    409: Conflict,
    413: PayloadTooLarge,
    422: InvalidRequest,
    426: ClientTooOld,
    429: RateLimited,
}


def error_for(status: int, detail: Any, method: str, path: str, retry_after: str | None = None) -> APIError:
    cls = _BY_STATUS.get(status) or (ServerError if status >= 500 else APIError)
    error = cls(status, detail, method, path)
    if isinstance(error, (ServerError, RateLimited)) and retry_after is not None and retry_after.strip().isdigit():
        error.retry_after = float(retry_after)
    return error

"""Errors the service raises; app.py maps each to its status and a {"detail": ...} body."""

from __future__ import annotations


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


class Unprocessable(ServiceError):
    """A 422 for a request that parsed but cannot be applied (file does not fit, key reused)."""

    status = 422

    def __init__(self, detail: str, loc: tuple[str | int, ...] = ("body",), kind: str = "value_error") -> None:
        super().__init__(detail)
        self.loc = loc
        self.kind = kind

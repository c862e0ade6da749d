"""Error bodies and the one exception schemas raise for spec mismatches."""

from __future__ import annotations

from typing import Any

from pydantic import BaseModel


class ErrorItem(BaseModel):
    loc: list[str | int]
    msg: str
    type: str


class ErrorBody(BaseModel):
    """Every error answer: ``{"detail": "..."}`` or, for validation, a list of items naming fields."""

    detail: str | list[ErrorItem]


class SpecMismatch(ValueError):
    """A well-formed payload that does not fit the library it is sent to.

    loc names the field as FastAPI would (``("body", "prompt")``), so the server
    answers it as a 422 in the same shape as pydantic's own errors.
    """

    def __init__(self, loc: tuple[str | int, ...], msg: str, kind: str = "spec_mismatch") -> None:
        super().__init__(f"{'.'.join(map(str, loc))}: {msg}")
        self.loc = loc
        self.msg = msg
        self.kind = kind

    def as_item(self) -> dict[str, Any]:
        return {"loc": list(self.loc), "msg": self.msg, "type": self.kind}

"""API keys on the wire. The secret is shown once, in KeyCreated."""

from __future__ import annotations

from datetime import datetime
from typing import Annotated, Literal

from pydantic import BaseModel, Field

from . import examples
from .library import LibraryRef, Open, Strict, strict_with_example

Role = Literal["admin", "agent"]


class KeyCreate(Strict):
    model_config = strict_with_example(examples.KEY_CREATE)

    role: Role
    libraries: Annotated[list[LibraryRef], Field(max_length=256)] | None = Field(
        default=None, description="scope: the libraries this key may touch; null means all"
    )


class KeyOut(BaseModel):
    id: str
    role: Open[Role] = Field(description="admin or agent; a newer server may add roles")
    libraries: list[str] | None
    created_at: datetime


class KeyCreated(KeyOut):
    key: str = Field(description="the secret; shown only in this answer")


class KeySelf(BaseModel):
    """The key a request came with (GET /v1/keys/me)."""

    id: str
    role: Open[Role] = Field(description="admin or agent; a newer server may add roles")
    libraries: list[str] | None = Field(description="its scope; null: every library")

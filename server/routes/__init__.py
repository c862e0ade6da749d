"""The REST routes, one module per resource."""

from __future__ import annotations

import re

from assetbridge.schemas.library import LIBRARY_NAME_PATTERN


def library_path(tail: str) -> re.Pattern[str]:
    """/v1/libraries/{name}/{tail} as a compiled pattern whose group 1 is the name, by the schemas'
    one rule for library names (for the ASGI layers that match a path before FastAPI routes it)."""
    return re.compile(r"^/v1/libraries/(" + LIBRARY_NAME_PATTERN.strip("^$") + r")/" + re.escape(tail) + "$")

"""How hard the reliability tests push: reduced counts in the default suite, full counts on request.

`ASSETBRIDGE_RELIABILITY=full ./dev test -m slow` (or `./dev bench reliability`, which also
writes RELIABILITY.md's figures) runs the counts the issue asks for: 32 agents for 60 s,
500 fuzz examples per route, and so on. The default suite runs the same tests, smaller.
"""

from __future__ import annotations

import os

FULL = os.environ.get("ASSETBRIDGE_RELIABILITY", "").lower() == "full"


def scaled(reduced: int | float, full: int | float, env: str | None = None) -> int | float:
    """`full` under ASSETBRIDGE_RELIABILITY=full, else `reduced`; the variable `env` overrides both."""
    if env and os.environ.get(env):
        return type(full)(os.environ[env])
    return full if FULL else reduced

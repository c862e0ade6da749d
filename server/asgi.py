"""Helpers for the server's ASGI middlewares."""

from __future__ import annotations

from starlette.types import Scope


def route_path(scope: Scope) -> str:
    """The request's path as the routes see it: without the prefix a reverse proxy serves the server
    under (uvicorn's --root-path puts the prefix in front of scope["path"], as ASGI says)."""
    path: str = scope.get("path", "")
    root: str = scope.get("root_path", "")
    if root and path.startswith(root):
        return path[len(root) :] or "/"
    return path

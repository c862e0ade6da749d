"""The async client is typed as it behaves: each route a coroutine of what the sync client returns.

Its signatures are written out (client/http.py, _AsyncRoutes) from the sync routes; the first test
keeps the two in step, the second runs mypy, strict, on code a user would write."""

from __future__ import annotations

import ast
import textwrap
from pathlib import Path

from tests.support.typecheck import mypy

ROOT = Path(__file__).resolve().parents[2]


def _classes() -> dict[str, ast.ClassDef]:
    found: dict[str, ast.ClassDef] = {}
    for node in ast.walk(ast.parse((ROOT / "client" / "http.py").read_text())):
        if isinstance(node, ast.ClassDef):
            found[node.name] = node
    return found


def test_the_async_signatures_are_the_sync_ones():
    classes = _classes()
    sync = {f.name: f for f in classes["_Routes"].body if isinstance(f, ast.FunctionDef) and not f.name.startswith("_")}
    typed = {f.name: f for f in classes["_AsyncRoutes"].body if isinstance(f, ast.AsyncFunctionDef)}
    assert sorted(typed) == sorted(sync), "a route of _Routes lacks its async signature in _AsyncRoutes, or the reverse"
    for name, route in sync.items():
        assert ast.dump(typed[name].args) == ast.dump(route.args), f"{name}: the parameters differ"
        assert ast.dump(typed[name].returns) == ast.dump(route.returns), f"{name}: the return type differs"


def test_mypy_sees_coroutines_where_the_async_client_returns_them(tmp_path):
    user = textwrap.dedent(
        """
            from assetbridge.client import AssetBridgeClient, AsyncAssetBridgeClient
            from assetbridge.schemas import LibraryOut


            async def fine(client: AsyncAssetBridgeClient) -> LibraryOut:
                return await client.get_library("fleet")


            def also_fine(client: AssetBridgeClient) -> LibraryOut:
                return client.get_library("fleet")


            async def forgot_to_await(client: AsyncAssetBridgeClient) -> LibraryOut:
                return client.get_library("fleet")
            """
    )
    (tmp_path / "user.py").write_text(user)
    line = user.splitlines().index("async def forgot_to_await(client: AsyncAssetBridgeClient) -> LibraryOut:") + 2
    out = mypy(tmp_path, ("core", "schemas", "client"), "user.py")
    errors = [line for line in out.stdout.splitlines() if ": error:" in line]
    assert len(errors) == 1 and f"user.py:{line}:" in errors[0] and "Coroutine" in errors[0], out.stdout + out.stderr

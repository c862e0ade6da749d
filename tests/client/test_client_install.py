"""The client installs and runs without the server's libraries."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

BLOCK_SERVER = """
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split('.')[0] in ('fastapi', 'sqlalchemy', 'alembic', 'uvicorn', 'starlette', 'psycopg', 'prometheus_client'):
            raise ImportError(f'{name} is a server dependency')
        return None
sys.meta_path.insert(0, Block())
"""

USE_CLIENT = """
import numpy as np
from assetbridge.client import AssetBridgeClient, IdeaAgent, LocalLibrary, HookedPolicy, CachedRemoteLibrary
from assetbridge.core import LibrarySpec
lib = LocalLibrary(LibrarySpec(dim=4, prompt_len=1))
lib.submit(np.zeros((1, 4)), np.r_[np.zeros(4), np.ones(4)], 0.1)
print(lib.bridge(np.r_[np.zeros(4), np.ones(4)]).served_by)
"""


def test_client_imports_and_works_with_server_libraries_blocked():
    out = subprocess.run([sys.executable, "-c", BLOCK_SERVER + USE_CLIENT], capture_output=True, text=True, cwd="/")
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "local"


def test_client_extra_names_no_server_dependency():
    extras = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["optional-dependencies"]
    names = " ".join(extras["client"]).lower()
    assert "assetbridge[cli]" in names and "torch" in names
    cli = " ".join(extras["cli"]).lower()  # the HTTP client and the fleet CLI: no torch, no server
    assert "httpx" in cli and "torch" not in cli
    names += " " + cli
    assert not any(s in names for s in ("fastapi", "sqlalchemy", "alembic", "uvicorn", "psycopg"))

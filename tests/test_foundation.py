"""The package's shape: namespaced layers, one-way dependencies, reachable databases."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest


def run_python(code: str) -> str:
    # From / so the repository root is not on sys.path: only installed modules count.
    out = subprocess.run([sys.executable, "-c", code], cwd="/", capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_layers_install_under_the_assetbridge_namespace_only():
    found = run_python(
        "import importlib.util as u; print([m for m in ('core', 'schemas', 'server', 'client', 'migrations') if u.find_spec(m)])"
    )
    assert found == "[]"
    assert run_python("import assetbridge.core, assetbridge.schemas; print('ok')") == "ok"


def test_core_and_schemas_import_without_server_or_torch_libraries():
    loaded = run_python(
        "import sys, assetbridge.core, assetbridge.schemas; "
        "print(sorted(m for m in ('fastapi', 'sqlalchemy', 'torch', 'httpx') if m in sys.modules))"
    )
    assert loaded == "[]"


def test_core_does_no_io():
    loaded = run_python(
        "import sys, assetbridge.core; print(sorted(m for m in ('pydantic', 'socket', 'sqlite3', 'json') if m in sys.modules))"
    )
    assert "pydantic" not in loaded and "sqlite3" not in loaded


def test_database_stores_float32_tensors_as_raw_bytes(database_url):
    """Both databases under test are reachable and keep float32 bytes bit for bit."""
    import sqlalchemy as sa

    engine = sa.create_engine(database_url)
    table = sa.Table(
        "probe", sa.MetaData(), sa.Column("id", sa.Integer, primary_key=True), sa.Column("data", sa.LargeBinary)
    )
    table.metadata.create_all(engine)
    values = np.random.default_rng(0).normal(size=(4, 768)).astype(np.float32)
    with engine.begin() as conn:
        conn.execute(table.insert(), {"id": 1, "data": values.tobytes()})
    with engine.connect() as conn:
        raw = conn.execute(sa.select(table.c.data)).scalar_one()
    engine.dispose()
    np.testing.assert_array_equal(np.frombuffer(raw, dtype=np.float32).reshape(4, 768), values)


@pytest.mark.parametrize("argv", [["--help"], ["demo", "--help"]])
def test_cli_answers_help(argv):
    out = subprocess.run(
        [sys.executable, "-m", "assetbridge.server.cli", *argv], capture_output=True, text=True, cwd="/"
    )
    assert out.returncode == 0, out.stderr
    assert "usage" in out.stdout.lower()

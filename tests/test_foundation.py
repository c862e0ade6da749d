"""The package's shape: namespaced layers, one-way dependencies, reachable databases."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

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


# ---- the import graph of the product ------------------------------------------------

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = {"core", "schemas", "server", "client", "migrations", "digitnav", "babyai"}


def _module_of(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(["assetbridge", *parts])


def _import_graph() -> dict[str, set[str]]:
    """Module -> the product modules it imports, at the top or inside functions alike."""
    files = {_module_of(p): p for d in PACKAGES for p in (ROOT / d).rglob("*.py")}
    packages = {_module_of(p) for p in files.values() if p.name == "__init__.py"}
    graph: dict[str, set[str]] = {}
    for module, path in files.items():
        base = module if module in packages else module.rsplit(".", 1)[0]
        edges = graph.setdefault(module, set())
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                targets = [a.name for a in node.names]
            elif isinstance(node, ast.ImportFrom):
                origin = node.module or ""
                if node.level:
                    origin = ".".join(
                        base.split(".")[: len(base.split(".")) - node.level + 1] + ([origin] if origin else [])
                    )
                targets = [f"{origin}.{a.name}" if f"{origin}.{a.name}" in files else origin for a in node.names]
            else:
                continue
            edges.update(t for t in targets if t in files and t != module)
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return [*stack[stack.index(nxt) :], nxt]
            if nxt not in state and (found := visit(nxt)):
                return found
        stack.pop()
        state[node] = 2
        return None

    return next((c for n in sorted(graph) if n not in state and (c := visit(n))), None)


def test_no_product_module_imports_itself_back():
    """No import loop, not even through an import inside a function (bench <-> report was one)."""
    graph = _import_graph()
    assert len(graph) > 40 and "assetbridge.digitnav.report" in graph["assetbridge.digitnav.bench"]
    assert _cycle(graph) is None, " -> ".join(_cycle(graph) or [])


def test_the_loop_finder_finds_a_loop():
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]


def test_layers_depend_one_way():
    """core needs nothing of ours; schemas only core; the client never the server; the
    demo and the benchmarks are not imported by the server or the client."""
    graph = _import_graph()
    allowed = {
        "core": {"core"},
        "schemas": {"core", "schemas"},
        "client": {"core", "schemas", "client"},
        "server": {"core", "schemas", "server", "migrations"},
    }
    # The `assetbridge` command fronts both sides: it serves, and its operator commands talk
    # to a server through the client; `assetbridge demo` imports the demo inside that command.
    exceptions = {
        ("assetbridge.server.cli", "assetbridge.client"),
        ("assetbridge.server.cli", "assetbridge.client.cli"),  # the fleet commands
        ("assetbridge.server.cli", "assetbridge.client.remotes"),
        ("assetbridge.server.cli", "assetbridge.digitnav.fleet"),
    }
    for module, targets in graph.items():
        layer = module.split(".")[1]
        for target in targets:
            if layer in allowed and (module, target) not in exceptions:
                assert target.split(".")[1] in allowed[layer], f"{module} imports {target}"


def test_the_http_client_and_libraries_import_without_torch():
    loaded = run_python(
        "import sys; from assetbridge.client import AssetBridgeClient, LocalLibrary, RemoteLibrary; "
        "print('torch' in sys.modules)"
    )
    assert loaded == "False"
    assert (
        run_python("from assetbridge.client import IdeaAgent; print(IdeaAgent.__module__)")
        == "assetbridge.client.agent"
    )


# The service package's modules, foundation first (server/service/__init__.py says what each holds).
SERVICE_LAYERS = (
    "base",
    "views",
    "events",
    "idempotency",
    "rate",
    "budget",
    "bridges",
    "snapshots",
    "libraries",
    "assets",
    "submissions",
    "sharing",
    "console",
    "keys",
)


def test_the_service_package_imports_one_way():
    """Inside server/service/, a module imports only those before it in SERVICE_LAYERS (its facade,
    the package itself, imports them all), and every module of the package is in the list."""
    graph = _import_graph()
    prefix = "assetbridge.server.service."
    modules = {m.removeprefix(prefix) for m in graph if m.startswith(prefix)}
    assert modules == set(SERVICE_LAYERS), modules ^ set(SERVICE_LAYERS)
    for rank, name in enumerate(SERVICE_LAYERS):
        inside = {t.removeprefix(prefix) for t in graph[prefix + name] if t.startswith(prefix)}
        later = inside - set(SERVICE_LAYERS[:rank])
        assert not later, f"service.{name} imports {sorted(later)}, which come after it"
        assert "assetbridge.server.service" not in graph[prefix + name], f"service.{name} imports the facade"


def test_the_layer_check_sees_a_backward_import():
    graph = _import_graph()
    assert "assetbridge.server.service.base" in graph["assetbridge.server.service.submissions"]
    assert "assetbridge.server.service.submissions" not in graph["assetbridge.server.service.base"]


def test_routes_go_through_the_service():
    """Routes parse, authorize and answer; every query is the service's (no ORM in a route)."""
    graph = _import_graph()
    routes = [m for m in graph if m.startswith("assetbridge.server.routes.")]
    assert len(routes) >= 6
    for module in routes:
        reached = graph[module] & {"assetbridge.server.models", "assetbridge.server.storage", "assetbridge.server.db"}
        assert not reached, f"{module} imports {sorted(reached)}"
        source = (ROOT / "server" / "routes" / f"{module.rsplit('.', 1)[1]}.py").read_text()
        assert "sqlalchemy" not in source and "session" not in source, module

"""The package's layers point one way: cli -> app -> api / rpc / web -> ops -> serving, jobs -> store, db -> vpr.

Read from the import graph of ``service/`` (:mod:`scripts.import_graph`, lazy imports included), so a
lower module importing a higher one fails here, however deep in a function the import sits.
"""
from __future__ import annotations

import ast
import importlib.util

from tests.support import REPO

_spec = importlib.util.spec_from_file_location("import_graph", REPO / "scripts" / "import_graph.py")
import_graph = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(import_graph)

#: Rank of each top-level part of the package: a module may import only parts of a lower rank (or its own).
RANK = {
    "vpr": 0,
    "heap": 0.25,  # the garbage collector kept off the serving path: imports only gc (issue 22)
    "decoding": 0.5,  # decoder processes: the algorithm library's decoder, stoppable (issue 22)
    "db": 1, "store": 1, "recordings": 1, "metrics": 1, "progress": 1, "logs": 1, "plots": 1, "tls": 1,
    "config": 2, "auth": 2, "startup": 3,
    "jobs": 3, "serving": 3,
    "ops": 3.25,  # the use cases, once each, under every front door (issue 23)
    "errors": 3.5,  # the one error table: above the store and serving (their exceptions), below the front doors
    "rpc": 4, "api": 4, "web": 4,
    "client": 5, "http_client": 5, "app": 5,
    "demo": 6,
    "cli": 7,
}


def _part(module: str) -> str:
    return module.split(".")[1]


def test_every_part_of_the_package_has_a_rank():
    parts = {_part(m) for m in import_graph.graph()}
    assert parts <= set(RANK), f"add {sorted(parts - set(RANK))} to RANK"


def test_the_algorithm_library_imports_nothing_from_the_service():
    edges = import_graph.graph(type_checking=True)
    bad = [(m, t) for m, targets in edges.items() if _part(m) == "vpr" for t in targets if _part(t) != "vpr"]
    assert bad == []


def test_imports_point_down_the_layers():
    edges = import_graph.graph()
    upward = sorted((m, t) for m, targets in edges.items() for t in targets
                    if _part(t) != _part(m) and RANK[_part(t)] >= RANK[_part(m)])
    assert upward == [], "a module imports one of its own rank or higher: " + ", ".join(
        f"{m} -> {t}" for m, t in upward)


def test_no_import_circle_anywhere():
    assert import_graph.circles(import_graph.graph()) == []


def test_the_import_graph_has_no_circle_counting_type_checking_imports():
    assert import_graph.circles(import_graph.graph(type_checking=True)) == []


def test_routers_import_no_router():
    routers = "service.api.routers."
    edges = import_graph.graph(type_checking=True)
    bad = sorted((m, t) for m, targets in edges.items() if m.startswith(routers)
                 for t in targets if t.startswith(routers))
    assert bad == [], "a router imports another (share through service.ops or service.api): " + ", ".join(
        f"{m} -> {t}" for m, t in bad)


def _calls(path, name: str) -> list[int]:
    """Lines of ``path`` that call a function or method called ``name``."""
    tree = ast.parse(path.read_text(), str(path))
    return [node.lineno for node in ast.walk(tree) if isinstance(node, ast.Call)
            and (getattr(node.func, "attr", None) == name or getattr(node.func, "id", None) == name)]


def _package_files():
    return sorted((REPO / "service").rglob("*.py"))


def test_only_the_operations_layer_calls_the_store_s_database_copy():
    callers = {}
    for path in _package_files():
        rel = path.relative_to(REPO).as_posix()
        lines = _calls(path, "sync_version")
        if lines and not rel.startswith("service/ops/"):
            callers[rel] = lines
    assert callers == {}, f"call service.ops.versions.sync instead: {callers}"


def test_no_module_imports_a_private_name_of_another_part():
    """``from ..jobs.worker import _Reporter`` in the command line: a part of the package uses another's
    public names only (inside one part, its modules may share private ones)."""
    found = []
    for path in _package_files():
        rel = path.relative_to(REPO)
        if rel.parts[:3] == ("service", "rpc", "gen"):
            continue
        package = rel.parts[:-1] if rel.name == "__init__.py" else rel.with_suffix("").parts[:-1]
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not isinstance(node, ast.ImportFrom):
                continue
            base = (package[: len(package) - node.level + 1] if node.level else ()) + tuple(
                (node.module or "").split(".") if node.module else ())
            private = [a.name for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
            if private and base[:2] != rel.parts[:2] and base[:1] == ("service",):
                found.append(f"{rel.as_posix()}:{node.lineno} {'.'.join(base)}.{private[0]}")
    assert found == [], f"private names imported across parts of the package: {found}"


def test_routers_run_no_queries():
    queries = {}
    for path in sorted((REPO / "service" / "api" / "routers").glob("*.py")):
        lines = [ln for name in ("select", "execute", "scalars", "scalar") for ln in _calls(path, name)]
        if lines:
            queries[path.name] = sorted(lines)
    assert queries == {}, f"a router queries the database itself (move it to service.ops): {queries}"

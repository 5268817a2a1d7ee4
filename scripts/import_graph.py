"""The import graph of the ``service`` package, read with :mod:`ast` (lazy imports inside functions
included), and the import circles in it.

    python scripts/import_graph.py            # every circle, then each layer's imports
    python scripts/import_graph.py --edges    # also every module -> module edge

A circle is a strongly connected component of more than one module. ``tests/test_layering.py`` uses
:func:`graph` and :func:`circles` to keep the layers pointing one way.
"""
from __future__ import annotations

import argparse
import ast
import sys
from collections import defaultdict
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "service"


def module_name(path: Path, root: Path = ROOT) -> str:
    parts = list(path.relative_to(root).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _resolve(module: str, is_package: bool, node: ast.ImportFrom) -> str:
    if node.level == 0:
        return node.module or ""
    base = module.split(".")
    if not is_package:
        base = base[:-1]
    base = base[: len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _nodes(tree: ast.AST, type_checking: bool):
    """Every node of ``tree``; without ``type_checking``, not those under ``if TYPE_CHECKING:``
    (imports for annotations only, never run)."""
    todo = [tree]
    while todo:
        node = todo.pop()
        yield node
        for child in ast.iter_child_nodes(node):
            if not type_checking and isinstance(child, ast.If) and "TYPE_CHECKING" in ast.unparse(child.test):
                todo.extend(child.orelse)
                continue
            todo.append(child)


def graph(root: Path = ROOT, package: str = PACKAGE, type_checking: bool = False) -> dict[str, set[str]]:
    """module -> the set of ``package`` modules it imports at run time (anywhere in its body; with
    ``type_checking``, also under ``if TYPE_CHECKING:``). The package root (an empty ``__init__``)
    is not a node."""
    files = {module_name(p, root): p for p in (root / package).rglob("*.py")}
    edges: dict[str, set[str]] = defaultdict(set)
    for module, path in files.items():
        if module == package:
            continue
        is_package = path.name == "__init__.py"
        for node in _nodes(ast.parse(path.read_text(), str(path)), type_checking):
            targets: list[str] = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                base = _resolve(module, is_package, node)
                # "from pkg import mod" names a module when pkg.mod is one
                targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in files else base for a in node.names]
            for target in targets:
                while target and target not in files:
                    target = target.rpartition(".")[0]
                if target and target not in (module, package) and target.split(".")[0] == package:
                    edges[module].add(target)
        edges.setdefault(module, set())
    return dict(edges)


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    out: list[list[str]] = []
    counter = [0]

    def visit(v: str) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                out.append(sorted(component))

    sys.setrecursionlimit(10_000)
    for v in sorted(edges):
        if v not in index:
            visit(v)
    return sorted(out)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--edges", action="store_true", help="print every edge")
    args = ap.parse_args()
    edges = graph()
    found = circles(edges)
    print(f"{len(edges)} modules, {sum(len(v) for v in edges.values())} imports, {len(found)} circle(s)")
    for component in found:
        print("circle: " + " <-> ".join(component))
    layers: dict[str, set[str]] = defaultdict(set)
    for module, targets in edges.items():
        src = ".".join(module.split(".")[:2])
        for t in targets:
            dst = ".".join(t.split(".")[:2])
            if dst != src:
                layers[src].add(dst)
    print("\nwho imports whom (top-level parts of the package):")
    for src in sorted(layers):
        print(f"  {src:20s} -> {', '.join(sorted(layers[src]))}")
    if args.edges:
        for module in sorted(edges):
            for t in sorted(edges[module]):
                print(f"{module} -> {t}")
    return 0


if __name__ == "__main__":
    sys.exit(main())

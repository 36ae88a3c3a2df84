"""The import graph of goinav's packages (docs/architecture.md, "The one-way imports"): the package
order goinav_sim <- goinav_data <- geomamba <- eval holds, and no two modules import each other, even
through a function-level import (such a circle makes module loading order matter)."""

import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
ORDER = ("goinav_sim", "goinav_data", "geomamba", "eval")
# Known circles still to remove, each with its reason. geomamba.config.validate asks the world-model
# registry (which imports torch, so lazily) whether cfg.model is registered, and the registry needs
# the config's types: the registry's torch-free name list would break it.
KNOWN_CIRCLES = {frozenset({"geomamba.config", "geomamba.world_model"})}


def import_graph() -> dict[str, set[str]]:
    """Module -> the goinav modules it imports anywhere in its body (package ``__init__``s left out:
    they only resolve names lazily)."""
    files = {}
    for pkg in ORDER:
        for f in (ROOT / pkg).rglob("*.py"):
            parts = f.relative_to(ROOT).with_suffix("").parts
            if parts[-1] != "__init__":
                files[".".join(parts)] = f
    graph: dict[str, set[str]] = {m: set() for m in files}
    for mod, f in files.items():
        for node in ast.walk(ast.parse(f.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                names = [f"{node.module}.{a.name}" for a in node.names] + [node.module]
            elif isinstance(node, ast.Import):
                names = [a.name for a in node.names]
            else:
                continue
            hit = next((n for n in names if n in files), None)
            if hit is not None and hit != mod:
                graph[mod].add(hit)
    return graph


def test_package_order_is_one_way():
    bad = [
        f"{m} imports {t}"
        for m, targets in import_graph().items()
        for t in targets
        if ORDER.index(t.split(".")[0]) > ORDER.index(m.split(".")[0])
    ]
    assert not bad, "\n".join(sorted(bad))


def test_no_import_circles():
    graph = import_graph()
    assert len(graph) > 50 and sum(map(len, graph.values())) > 100  # the walk found the code
    circles = []
    for start in graph:  # a depth-first search from every module back to itself
        stack, seen = [(start, (start,))], set()
        while stack:
            node, path = stack.pop()
            for nxt in graph[node]:
                if nxt == start and frozenset(path) not in KNOWN_CIRCLES:
                    circles.append(" -> ".join((*path, start)))
                elif nxt not in seen:
                    seen.add(nxt)
                    stack.append((nxt, (*path, nxt)))
    assert not circles, "\n".join(sorted(circles))

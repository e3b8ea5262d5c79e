"""The package's import graph (README, "Layout"): no cycle, and what uses an avatar reads a run through
runfolder.py without training's code. Imports inside functions count: they hide a dependency, not remove it."""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "avatarmav"


def module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    """Module -> the package's modules it imports anywhere in its code."""
    paths = {module_name(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in paths.items():
        package = name if path.name == "__init__.py" else name.rpartition(".")[0]
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                base = package.split(".")[: len(package.split(".")) - node.level + 1] if node.level else []
                module = ".".join(base + ([node.module] if node.module else []))
                targets |= {module, *(f"{module}.{alias.name}" for alias in node.names)}
            elif isinstance(node, ast.Import):
                targets |= {alias.name for alias in node.names}
        graph[name] = {t for t in targets if t in paths and t != name}
    return graph


def reachable(graph: dict[str, set[str]], start: str) -> set[str]:
    seen, todo = set(), [start]
    while todo:
        for target in graph[todo.pop()] - seen:
            seen.add(target)
            todo.append(target)
    return seen


def test_no_module_imports_itself_through_others():
    graph = import_graph()
    cyclic = sorted(name for name in graph if name in reachable(graph, name))
    assert not cyclic, f"import cycles through {cyclic}"


def test_using_an_avatar_does_not_need_training_or_the_app():
    graph = import_graph()
    users = ("avatarmav.evaluate", "avatarmav.reenact", "avatarmav.report")
    for user in users:
        reached = reachable(graph, user)
        assert "avatarmav.runfolder" in reached
        forbidden = {"avatarmav.train", "avatarmav.pipeline", "avatarmav.cli", *users} - {user}
        assert not reached & forbidden, f"{user} imports {sorted(reached & forbidden)}"


def test_the_graph_sees_imports_inside_functions():
    graph = import_graph()
    assert "avatarmav.report" in graph["avatarmav.pipeline"]  # pipeline imports report inside a function

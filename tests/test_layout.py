"""The package's import graph (README, "Layout"): stage packages whose imports flow one way (core, capture,
avatar, use, app), no cycle, what uses an avatar reads a run through runfolder.py without training's code, and
the command line's parsing in the app alone. Imports inside functions count: they hide a dependency, not
remove it."""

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


STAGES = ("core", "capture", "avatar", "use", "app")  # each may import its own and the earlier ones


def stage(module: str) -> int | None:
    parts = module.split(".")
    return STAGES.index(parts[1]) if len(parts) > 1 and parts[1] in STAGES else None


def test_every_module_lives_in_a_stage_and_imports_flow_one_way():
    graph = import_graph()
    loose = sorted(name for name in graph if stage(name) is None and name not in ("avatarmav", "avatarmav.__main__"))
    assert not loose, f"modules outside the stage packages: {loose}"
    backwards = sorted(f"{name} -> {target}" for name, targets in graph.items() for target in targets
                       if stage(name) is not None and stage(target) is not None and stage(target) > stage(name))
    assert not backwards, f"imports against the stages' order: {backwards}"


def test_only_the_command_line_parses_arguments():
    users = sorted(module_name(p) for p in PACKAGE.rglob("*.py")
                   if any(isinstance(node, (ast.Import, ast.ImportFrom)) and "argparse" in
                          ([a.name for a in node.names] if isinstance(node, ast.Import) else [node.module])
                          for node in ast.walk(ast.parse(p.read_text()))))
    assert users == ["avatarmav.app.cli", "avatarmav.app.options"]


def test_no_module_imports_itself_through_others():
    graph = import_graph()
    cyclic = sorted(name for name in graph if name in reachable(graph, name))
    assert not cyclic, f"import cycles through {cyclic}"


def test_using_an_avatar_does_not_need_training_or_the_app():
    graph = import_graph()
    users = ("avatarmav.use.evaluate", "avatarmav.use.reenact", "avatarmav.app.report")
    for user in users:
        reached = reachable(graph, user)
        assert "avatarmav.avatar.runfolder" in reached
        forbidden = {"avatarmav.avatar.train", "avatarmav.app.pipeline", "avatarmav.app.cli", *users} - {user}
        assert not reached & forbidden, f"{user} imports {sorted(reached & forbidden)}"


def test_the_graph_sees_imports_inside_functions():
    graph = import_graph()
    assert "avatarmav.app.report" in graph["avatarmav.app.pipeline"]  # pipeline imports report inside a function

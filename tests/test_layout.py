"""The package's layout: rooms by role, arrows only downwards, torch's internals behind one door."""

import ast
import re
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "torchadp"

#: each room's layer: a module imports only from its own room and from lower layers
LAYERS = {"utils": 0, "compile": 1, "bases": 2, "model": 3, "optim": 3, "monitor": 3,
          "improvement": 4, "runtime": 5}


def _module(path: Path) -> str:
    parts = list(path.relative_to(PACKAGE.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _imports() -> dict:
    """Each module of torchadp -> the modules of torchadp it imports (anywhere in its code)."""
    modules = {_module(p): p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for name, path in modules.items():
        package = name if path.name == "__init__.py" else name.rsplit(".", 1)[0]
        found = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom):
                if node.level:
                    base = package.split(".")[:len(package.split(".")) - node.level + 1]
                    base = ".".join(base + ([node.module] if node.module else []))
                else:
                    base = node.module or ""
                for alias in node.names:
                    target = f"{base}.{alias.name}"
                    found.add(target if target in modules else base)
            elif isinstance(node, ast.Import):
                found.update(a.name for a in node.names)
        graph[name] = {m for m in found if m in modules and m != name}
    return graph


def _room(module: str):
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else None


def test_the_top_level_holds_only_the_face_and_rooms():
    assert sorted(p.name for p in PACKAGE.glob("*.py")) == ["__init__.py"]
    assert sorted(p.name for p in PACKAGE.iterdir() if p.is_dir() and p.name != "__pycache__") \
        == sorted(LAYERS)


def test_imports_run_only_down_the_layers():
    wrong = []
    for module, targets in _imports().items():
        room = _room(module)
        if room is None:  # the face imports every room
            continue
        for target in targets:
            there = _room(target)
            if there is None or (there != room and LAYERS[there] >= LAYERS[room]):
                wrong.append(f"{module} -> {target}")
    assert not wrong


def test_the_import_graph_has_no_circle_between_files():
    graph = _imports()
    state, cycle = {}, []

    def visit(node, path):
        state[node] = "open"
        for target in sorted(graph[node]):
            if state.get(target) == "open":
                cycle.append(path[path.index(target):] + [target])
            elif target not in state:
                visit(target, path + [target])
        state[node] = "done"

    for node in sorted(graph):
        if node not in state and node != "torchadp":  # the face's submodule imports
            visit(node, [node])
    assert not cycle


def test_private_torch_names_appear_only_in_the_compile_package():
    private = re.compile(r"torch\._")
    found = [f"{p.relative_to(PACKAGE)}:{i}" for p in PACKAGE.rglob("*.py")
             if p.parent.name != "compile"
             for i, line in enumerate(p.read_text().splitlines(), 1) if private.search(line)]
    assert not found

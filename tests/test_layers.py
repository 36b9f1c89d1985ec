"""The package's import graph: dependencies point one way, robot -> data -> render -> model -> train ->
eval -> tasks -> experiments -> viewer / cli, with no cycles and no softnerf imports hidden in functions.

The checker reads the source with `ast` (nothing is imported); it is also run on a small package with a
deliberate upward edge, cycle and function-level import, which it must report."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "softnerf"

# lowest first; a module may import its own layer and those before it
LAYERS = ["utils", "config", "robot", "data", "render", "model", "train", "eval", "tasks", "experiments",
          "viewer", "cli"]  # fmt: skip
TOP = LAYERS.index("cli")  # the package itself (softnerf/__init__.py, __main__.py) sits with the CLI


def module_files(package: Path) -> dict[str, Path]:
    """Dotted module name -> file, for every .py file of the package."""
    out = {}
    for path in sorted(package.rglob("*.py")):
        parts = list(path.relative_to(package.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


def layer_of(module: str, root: str) -> int:
    parts = module.split(".")
    if len(parts) == 1 or parts[1] == "__main__":
        return TOP
    if parts[1] not in LAYERS:
        raise ValueError(f"{module}: not in any layer; add its folder to LAYERS in tests/test_layers.py")
    return LAYERS.index(parts[1])


def _resolve(
    node: ast.ImportFrom | ast.Import, module: str, is_package: bool, modules: set[str]
) -> list[str]:
    """The package's modules an import statement loads."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names if a.name in modules or a.name.split(".")[0] in modules]
    base = node.module or ""
    if node.level:
        anchor = module.split(".") if is_package else module.split(".")[:-1]
        anchor = anchor[: len(anchor) - (node.level - 1)]
        base = ".".join(anchor + ([base] if base else []))
    if base not in modules:
        return []
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]


def import_graph(package: Path) -> tuple[dict[str, set[str]], list[str]]:
    """(edges of module-level imports, 'module:line imports X inside a function' findings)."""
    files = module_files(package)
    modules = set(files)
    edges: dict[str, set[str]] = {m: set() for m in modules}
    hidden = []
    for module, path in files.items():
        tree = ast.parse(path.read_text(), filename=str(path))
        is_package = path.name == "__init__.py"
        for node in ast.walk(tree):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef):
                for inner in ast.walk(node):
                    if isinstance(inner, ast.Import | ast.ImportFrom) and _resolve(
                        inner, module, is_package, modules
                    ):
                        hidden.append(
                            f"{module}:{inner.lineno} imports {ast.unparse(inner)!r} inside a function"
                        )
        for node in tree.body:
            if isinstance(node, ast.Import | ast.ImportFrom):
                edges[module].update(t for t in _resolve(node, module, is_package, modules) if t != module)
    return edges, hidden


def upward_edges(edges: dict[str, set[str]], root: str) -> list[str]:
    return sorted(
        f"{a} ({LAYERS[layer_of(a, root)]}) imports {b} ({LAYERS[layer_of(b, root)]})"
        for a, targets in edges.items()
        for b in targets
        if layer_of(b, root) > layer_of(a, root)
    )


def cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """One cycle through each strongly connected group of modules (Tarjan)."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            group = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                group.append(w)
                if w == v:
                    break
            if len(group) > 1:
                found.append(sorted(group))

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return found


def check(package: Path) -> list[str]:
    edges, hidden = import_graph(package)
    root = package.name
    problems = [f"upward: {e}" for e in upward_edges(edges, root)]
    problems += [f"cycle: {' <-> '.join(c)}" for c in cycles(edges)]
    problems += [f"hidden: {h}" for h in hidden]
    return problems


def test_softnerf_imports_point_one_way():
    problems = check(PACKAGE)
    assert not problems, "\n".join(problems)


def test_checker_reports_an_upward_edge_a_cycle_and_a_hidden_import(tmp_path):
    pkg = tmp_path / "softnerf"
    for folder in ("robot", "model", "data"):
        (pkg / folder).mkdir(parents=True)
        (pkg / folder / "__init__.py").write_text("")
    (pkg / "__init__.py").write_text("")
    (pkg / "robot" / "spec.py").write_text("from softnerf.model.net import Net\n")  # robot -> model: upward
    (pkg / "model" / "net.py").write_text("from softnerf.model import other\n")
    (pkg / "model" / "other.py").write_text("from softnerf.model.net import Net\n")  # a cycle
    (pkg / "data" / "io.py").write_text("def f():\n    from softnerf.robot import spec\n")  # hidden
    problems = check(pkg)
    assert any(
        p.startswith("upward: softnerf.robot.spec (robot) imports softnerf.model.net") for p in problems
    )
    assert "cycle: softnerf.model.net <-> softnerf.model.other" in problems
    assert any(p.startswith("hidden: softnerf.data.io:2") for p in problems)
    assert len(problems) == 3
    (pkg / "robot" / "spec.py").write_text("import numpy\n")
    (pkg / "model" / "other.py").write_text("")
    (pkg / "data" / "io.py").write_text("from softnerf.robot import spec\n")
    assert check(pkg) == []


def test_a_folder_outside_the_layers_is_an_error(tmp_path):
    pkg = tmp_path / "softnerf"
    (pkg / "gadgets").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "gadgets" / "__init__.py").write_text("")
    (pkg / "gadgets" / "a.py").write_text("from softnerf.gadgets import b\n")
    (pkg / "gadgets" / "b.py").write_text("")
    with pytest.raises(ValueError, match="not in any layer"):
        check(pkg)

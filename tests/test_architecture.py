"""The module structure the project promises (docs/design.md): the cache format imports neither side,
pipeline and latentwam never import each other, wamcore is a leaf, the module-level import graph has no
circles, and no library module imports a project module inside a function (the way a circle is usually
hidden). The CLI modules may import lazily: `--help` must not load torch and zarr."""

from __future__ import annotations

import ast
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("cache", "wamcore", "pipeline", "latentwam", "navsim_agent")
LAZY_IMPORTS_ALLOWED = {"pipeline.cli", "latentwam.cli"}
# What each package may import of the others (itself always). The NAVSIM agent is the adapter above both
# sides (the build's preprocessing and log reader, the trained model); nothing imports it.
ALLOWED = {"wamcore": set(), "cache": {"wamcore"}, "pipeline": {"cache", "wamcore"},
           "latentwam": {"cache", "wamcore"}, "navsim_agent": {"cache", "wamcore", "pipeline", "latentwam"}}


def _modules() -> dict[str, ast.Module]:
    mods = {}
    for pkg in PACKAGES:
        for f in sorted((REPO / pkg).rglob("*.py")):
            name = ".".join(f.relative_to(REPO).with_suffix("").parts).removesuffix(".__init__")
            mods[name] = ast.parse(f.read_text(), filename=str(f))
    return mods


def _targets(node: ast.Import | ast.ImportFrom, module: str, is_package: bool, known: set[str]) -> list[str]:
    """Absolute modules a statement depends on: ``from m import x`` depends on ``m.x`` where that is a
    submodule, else on ``m`` (a package's __init__ runs first either way, but only a name taken from it makes
    the package itself a dependency)."""
    if isinstance(node, ast.Import):
        return [a.name for a in node.names]
    base = node.module or ""
    if node.level:
        parts = module.split(".") if is_package else module.split(".")[:-1]
        parts = parts[: len(parts) - node.level + 1]
        base = ".".join(parts + ([base] if base else []))
    return [f"{base}.{a.name}" if f"{base}.{a.name}" in known else base for a in node.names]


def _graph() -> tuple[dict[str, set[str]], list[tuple[str, int, str]]]:
    """(module -> project modules it imports at module level, function-local project imports)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    local: list[tuple[str, int, str]] = []
    for name, tree in mods.items():
        is_package = (REPO / Path(*name.split(".")) / "__init__.py").exists()
        top = [t for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))
               for t in _targets(node, name, is_package, set(mods))]
        graph[name] = {t for t in top if t in mods and t != name}
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)) or name in LAZY_IMPORTS_ALLOWED:
                continue
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    hits = [t for t in _targets(node, name, is_package, set(mods)) if t.split(".")[0] in PACKAGES]
                    if hits:
                        local.append((name, node.lineno, hits[0]))
    return graph, local


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    state: dict[str, int] = {}
    found: list[list[str]] = []

    def visit(node: str, path: list[str]) -> None:
        state[node] = 1  # on the current path
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                found.append(path[path.index(nxt):] + [nxt])
            elif nxt not in state:
                visit(nxt, path + [nxt])
        state[node] = 2

    for node in sorted(graph):
        if node not in state:
            visit(node, [node])
    return found


def test_packages_import_only_what_the_layering_allows():
    graph, _ = _graph()
    wrong = [(m, t) for m, ts in graph.items() for t in ts
             if t.split(".")[0] != m.split(".")[0] and t.split(".")[0] not in ALLOWED[m.split(".")[0]]]
    assert not wrong, f"imports across the layering: {wrong}"
    assert len(graph) > 40  # the walk saw the project (a wrong root would find nothing and pass)


def test_module_level_imports_have_no_circles():
    graph, _ = _graph()
    assert _cycles(graph) == []
    # The check itself finds a circle where there is one.
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]


def test_no_library_module_imports_a_project_module_inside_a_function():
    _, local = _graph()
    assert not local, f"function-local project imports (module, line, target): {local}"

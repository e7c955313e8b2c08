"""The module structure the project promises (docs/design.md): the cache format imports neither side,
pipeline and latentwam never import each other, wamcore is a leaf, the NAVSIM input format (navsim_io) sits
on the cache's sample contract, the synthetic world (demoworld) is imported by no library module, the
module-level import graph has no circles, and no library module imports a project module inside a function
(the way a circle is usually hidden). The CLI modules may import lazily (`--help` must not load torch and
zarr), within the layering; only the cache CLI's demo-data command reaches the synthetic world."""

from __future__ import annotations

import ast
import functools
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("cache", "wamcore", "navsim_io", "pipeline", "latentwam", "navsim_agent", "demoworld")
LAZY_IMPORTS_ALLOWED = {"pipeline.cli", "latentwam.cli"}
# What each package may import of the others (itself always). navsim_io reads NAVSIM/OpenScene logs and images
# into the cache's sample contract; the build reads its input through it. The NAVSIM agent is the adapter
# above the cache's preprocessing, the log reader and the trained model, never the build; nothing imports
# it. The synthetic world writes the format navsim_io reads (its camera channels) with the cache's
# preprocessing; no library module imports it.
ALLOWED = {"wamcore": set(), "cache": {"wamcore"}, "navsim_io": {"cache", "wamcore"},
           "pipeline": {"cache", "wamcore", "navsim_io"}, "latentwam": {"cache", "wamcore"},
           "navsim_agent": {"cache", "wamcore", "navsim_io", "latentwam"},
           "demoworld": {"cache", "wamcore", "navsim_io"}}
# What a CLI module may import lazily (inside its commands) beyond its package's ALLOWED: `wam-cache demo-data`
# writes the synthetic world.
LAZY_EXTRA = {"pipeline.cli": {"demoworld"}, "latentwam.cli": set()}


@functools.cache  # parsed once per run: the tests below only read it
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


@functools.cache
def _graph() -> tuple[dict[str, set[str]], list[tuple[str, int, str]], list[tuple[str, int, str]]]:
    """(module -> project modules it imports at module level, function-local project imports of library
    modules, function-local project imports of the CLI modules), the last two as (module, line, target)."""
    mods = _modules()
    graph: dict[str, set[str]] = {}
    local: list[tuple[str, int, str]] = []
    lazy: list[tuple[str, int, str]] = []
    for name, tree in mods.items():
        is_package = (REPO / Path(*name.split(".")) / "__init__.py").exists()
        top = [t for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))
               for t in _targets(node, name, is_package, set(mods))]
        graph[name] = {t for t in top if t in mods and t != name}
        for fn in ast.walk(tree):
            if not isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            for node in ast.walk(fn):
                if isinstance(node, (ast.Import, ast.ImportFrom)):
                    hits = [t for t in _targets(node, name, is_package, set(mods)) if t.split(".")[0] in PACKAGES]
                    if name in LAZY_IMPORTS_ALLOWED:
                        lazy.extend((name, node.lineno, t) for t in hits)
                    elif hits:
                        local.append((name, node.lineno, hits[0]))
    return graph, local, lazy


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
    graph, _, _ = _graph()
    wrong = [(m, t) for m, ts in graph.items() for t in ts
             if t.split(".")[0] != m.split(".")[0] and t.split(".")[0] not in ALLOWED[m.split(".")[0]]]
    assert not wrong, f"imports across the layering: {wrong}"
    assert len(graph) > 40  # the walk saw the project (a wrong root would find nothing and pass)


def test_module_level_imports_have_no_circles():
    graph, _, _ = _graph()
    assert _cycles(graph) == []
    # The check itself finds a circle where there is one.
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == [["a", "b", "c", "a"]]


def test_no_library_module_imports_a_project_module_inside_a_function():
    _, local, _ = _graph()
    assert not local, f"function-local project imports (module, line, target): {local}"


def test_cli_modules_import_lazily_only_what_the_layering_allows():
    _, _, lazy = _graph()
    wrong = [(m, line, t) for m, line, t in lazy
             if t.split(".")[0] != m.split(".")[0] and t.split(".")[0] not in ALLOWED[m.split(".")[0]] | LAZY_EXTRA[m]]
    assert not wrong, f"lazy imports across the layering (module, line, target): {wrong}"
    assert any(t.startswith("demoworld.") for m, _, t in lazy if m == "pipeline.cli")  # the walk saw demo-data


def test_no_library_module_imports_the_synthetic_world():
    graph, local, lazy = _graph()
    users = sorted({m for m, ts in graph.items() for t in ts if t.split(".")[0] == "demoworld"
                    and m.split(".")[0] != "demoworld"}
                   | {m for m, _, t in local + lazy if t.split(".")[0] == "demoworld"})
    assert users == ["pipeline.cli"], users


def _tree_modules(text: str) -> set[str]:
    """The modules docs/design.md's layout tree names: ``pkg/  [label:] a, b (note), sub/ (x, y); ...``, where a
    parenthesis right after ``sub/`` lists that sub-package's modules and any other parenthesis is a note."""
    block = text.split("<!-- layout-tree -->", 1)[1].split("```", 2)[1]
    entries: dict[str, str] = {}
    for line in block.splitlines():
        if line[:1].strip():  # a new top-level package
            name, rest = line.split("/", 1)
            entries[name] = rest
        elif line.strip():
            entries[list(entries)[-1]] += " " + line.strip()
    found = set()
    for pkg, rest in entries.items():
        items, depth, current, sub = [], 0, "", None
        for ch in rest:  # split on , and ; at depth 0; keep a sub-package's own list
            if ch == "(":
                depth += 1
                if depth == 1 and current.rstrip().endswith("/"):
                    sub = current.strip().rstrip("/").split()[-1]
                    current = ""
                    continue
            if ch == ")":
                depth -= 1
                if depth == 0 and sub is not None:
                    items += [f"{sub}.{m.strip()}" for m in current.replace(";", ",").split(",")]
                    current, sub = "", None
                    continue
            if depth == 0 and ch in ",;":
                items.append(current)
                current = ""
            elif depth == 0 or sub is not None:
                current += ch
        items.append(current)
        for item in items:
            words = item.split(":")[-1].split()
            if words:
                found.add(f"{pkg}.{words[0]}")
    return found


def test_design_docs_layout_tree_lists_every_module():
    """The tree a newcomer reads first (docs/design.md) names every module of every package, and no module that
    does not exist."""
    named = _tree_modules((REPO / "docs" / "design.md").read_text())
    actual = {".".join(f.relative_to(REPO).with_suffix("").parts) for pkg in PACKAGES
              for f in (REPO / pkg).rglob("*.py") if f.name != "__init__.py"}
    assert sorted(actual - named) == [], "modules the tree leaves out"
    assert sorted(named - actual) == [], "names in the tree that are no module"
    # The parser sees a sub-package's list and skips notes.
    assert _tree_modules("<!-- layout-tree -->\n```\np/  label: a (note, b), s/ (x, y); c\n```\n") == \
        {"p.a", "p.s.x", "p.s.y", "p.c"}

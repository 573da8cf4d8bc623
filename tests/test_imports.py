"""The package's import graph, read from the source files with `ast`: intra-package imports at
module level form no cycle, no module imports another module's private (`_name`) name, and
every import inside a function is of an optional or heavy dependency, marked as such."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parent.parent / "mjxgrip"
MARKS = ("# optional dependency", "# heavy: lazy")
# Modules whose function-level imports of mjxgrip modules and of the standard library are not
# yet moved to the top (issue 61 item 3, still to do): shrink this set, never grow it.
NOT_YET_TOP_LEVEL = {
    "mjxgrip.cache",
    "mjxgrip.cli",
    "mjxgrip.config",
    "mjxgrip.configdoc",
    "mjxgrip.scene",
    "mjxgrip.vision.errors",
    "mjxgrip.vision.match",
    "mjxgrip.vision.render",
    "mjxgrip.vision.report",
    "mjxgrip.vision.verdict",
}


def _modules() -> dict[str, Path]:
    out = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        rel = path.relative_to(PACKAGE.parent).with_suffix("")
        parts = list(rel.parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _resolve(name: str) -> str | None:
    """The package module that `import name` loads (a module, or its package), else None."""
    while name:
        if name in MODULES:
            return name
        name = name.rpartition(".")[0]
    return None


def _imports(module: str, tree: ast.Module, *, top_level: bool):
    """(node, imported module, imported names) of the intra-package imports of `tree`."""
    nodes = tree.body if top_level else ast.walk(tree)
    package = module if MODULES[module].name == "__init__.py" else module.rpartition(".")[0]
    for node in nodes:
        if isinstance(node, ast.Import):
            for alias in node.names:
                if (target := _resolve(alias.name)) is not None:
                    yield node, target, []
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            if not base.startswith("mjxgrip"):
                continue
            for alias in node.names:
                # `from mjxgrip import vision` imports a module; `from mjxgrip.x import f` a name
                sub = f"{base}.{alias.name}"
                if sub in MODULES:
                    yield node, sub, []
                elif (target := _resolve(base)) is not None:
                    yield node, target, [alias.name]


def _trees() -> dict[str, ast.Module]:
    return {m: ast.parse(p.read_text(), str(p)) for m, p in MODULES.items()}


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = {m: set() for m in MODULES}
    for m, tree in _trees().items():
        graph[m] |= {t for _, t, _ in _imports(m, tree, top_level=True) if t != m}
    return graph


def _cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m: str) -> list[str] | None:
        state[m] = 1
        stack.append(m)
        for n in sorted(graph[m]):
            if state.get(n) == 1:
                return stack[stack.index(n) :] + [n]
            if n not in state and (found := visit(n)) is not None:
                return found
        stack.pop()
        state[m] = 2
        return None

    for m in sorted(graph):
        if m not in state and (found := visit(m)) is not None:
            return found
    return None


def test_the_graph_is_read():
    graph = _graph()
    assert {"mjxgrip._jax", "mjxgrip.pipeline", "mjxgrip.grasp"} <= set(graph)
    assert "mjxgrip._jax" in graph["mjxgrip.grasp"]
    assert not {t for t in graph["mjxgrip._jax"]}  # the leaf
    # a cycle is found where there is one
    assert _cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert _cycle({"a": {"b"}, "b": set()}) is None


def test_no_import_cycle():
    # a package's __init__ importing its own submodules is no cycle of the modules' own
    graph = {
        m: {t for t in ts if not (MODULES[m].name == "__init__.py" and t.startswith(m + "."))}
        for m, ts in _graph().items()
    }
    assert _cycle(graph) is None, " -> ".join(_cycle(graph))


def test_no_private_names_of_other_modules():
    bad = []
    for m, tree in _trees().items():
        for _node, target, names in _imports(m, tree, top_level=False):
            bad += [
                f"{m}: {target}.{n}"
                for n in names
                if n.startswith("_") and not n.startswith("__") and target != m
            ]
        # `module._name` on a module imported by name (`from mjxgrip import api; api._x`)
        aliases = {
            (a.asname or a.name): f"{node.module}.{a.name}"
            for node in ast.walk(tree)
            if isinstance(node, ast.ImportFrom) and (node.module or "").startswith("mjxgrip")
            for a in node.names
            if f"{node.module}.{a.name}" in MODULES
        }
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id in aliases
                and node.attr.startswith("_")
                and not node.attr.startswith("__")
            ):
                bad.append(f"{m}:{node.lineno}: {aliases[node.value.id]}.{node.attr}")
    assert not bad, "\n".join(bad)


def test_function_level_imports_are_marked():
    unmarked = []
    for m, path in MODULES.items():
        if m in NOT_YET_TOP_LEVEL:
            continue
        tree, lines = ast.parse(path.read_text()), path.read_text().splitlines()
        top = {id(n) for n in tree.body}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import | ast.ImportFrom) and id(node) not in top:
                text = "\n".join(lines[node.lineno - 1 : node.end_lineno])
                if getattr(node, "module", None) == "__future__" or any(
                    mark in text for mark in MARKS
                ):
                    continue
                unmarked.append(f"{m}:{node.lineno}: {text.strip()}")
    assert not unmarked, "mark with " + " or ".join(MARKS) + ":\n" + "\n".join(unmarked)


@pytest.mark.parametrize("module", ["mjxgrip.api", "mjxgrip.optimize"])
def test_libraries_hold_no_scheduling(module):
    """optimize and api are libraries: no threads, compile-ahead, GC switching or plotting."""
    tree = ast.parse(MODULES[module].read_text())
    imported = {
        a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names
    } | {(n.module or "").split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)}
    assert not imported & {"threading", "concurrent", "gc", "matplotlib", "tqdm"}, imported

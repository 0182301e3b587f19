"""The house plan (docs/architecture.md), checked by parsing every module's imports.

Subpackages form layers in the order data flows; a module may import its own subpackage, an
earlier layer and the base modules, never a later layer, never another subpackage's private
(``_``) names. No import cycles between modules, lazy (in-function) imports included.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "cm_mitsuba"
PLUGINS = ROOT / "plugins"

BASE = ("errors", "llvm", "config", "spec", "parallel")                  # importable from every layer
TOP = ("cli", "commands", "variant", "__init__")       # may import every layer (variant registers the plugins)
LAYERS = ("mesh", "fields", "plugins", "io", "render", "edit", "geometry", "texture", "fidelity", "pipeline")


def _modules() -> dict[str, Path]:
    """Dotted name -> file, for the package and its plugins (installed as cm_mitsuba.plugins)."""
    found = {}
    for path in PACKAGE.rglob("*.py"):
        parts = list(path.relative_to(ROOT).with_suffix("").parts)
        found[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    for path in PLUGINS.glob("*.py"):
        stem = path.stem
        found["cm_mitsuba.plugins" + ("" if stem == "__init__" else f".{stem}")] = path
    return found


MODULES = _modules()


def _imports(name: str, path: Path) -> list[tuple[str, list[str], int]]:
    """(imported module, imported names, line) for every import in the file, lazy ones too."""
    is_package = path.name == "__init__.py"
    package = name.split(".") if is_package else name.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            names = [a.name for a in node.names]
            # `from pkg import module` imports the module
            subs = [f"{target}.{n}" for n in names if f"{target}.{n}" in MODULES]
            if subs:
                out += [(s, [], node.lineno) for s in subs]
                names = [n for n in names if f"{target}.{n}" not in MODULES]
            if names or not subs:
                out.append((target, names, node.lineno))
        elif isinstance(node, ast.Import):
            out += [(a.name, [], node.lineno) for a in node.names]
    return [(t, n, line) for t, n, line in out if t == "cm_mitsuba" or t.startswith("cm_mitsuba.")]


def _unit(module: str) -> str:
    """The layer or base/top module a dotted name belongs to."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else "__init__"


def test_every_module_lives_in_a_subpackage_or_is_a_top_level_file():
    loose = sorted(n for n, p in MODULES.items() if n.count(".") == 1 and p.parent == PACKAGE
                   and _unit(n) not in BASE + TOP)
    assert not loose, f"modules outside the subpackages: {loose}"
    units = {_unit(n) for n in MODULES}
    assert units <= set(BASE + TOP + LAYERS), units - set(BASE + TOP + LAYERS)


def test_layers_import_only_earlier_layers():
    wrong = []
    for name, path in MODULES.items():
        unit = _unit(name)
        if unit in TOP:
            continue
        for target, _, line in _imports(name, path):
            other = _unit(target)
            if other in BASE or other == unit or target == "cm_mitsuba":
                continue
            if other in TOP or unit in BASE or LAYERS.index(other) > LAYERS.index(unit):
                wrong.append(f"{path.relative_to(ROOT)}:{line} ({unit}) imports {target} ({other})")
    assert not wrong, "imports against the layer order:\n" + "\n".join(wrong)


def test_no_private_names_across_subpackages():
    wrong = []
    for name, path in MODULES.items():
        for target, names, line in _imports(name, path):
            if _unit(target) != _unit(name):
                wrong += [f"{path.relative_to(ROOT)}:{line} imports {target}.{n}" for n in names if n.startswith("_")]
    assert not wrong, "private names imported from another subpackage:\n" + "\n".join(wrong)


def test_no_import_cycles():
    graph = {name: {t for t, _, _ in _imports(name, path) if t in MODULES and t != name}
             for name, path in MODULES.items()}
    # a package's __init__ is not a dependency of its modules here (they import siblings directly)
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph[node]):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt):] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for start in sorted(graph):
        if start not in state and (cycle := visit(start)):
            pytest.fail("import cycle: " + " -> ".join(cycle))


def test_the_checker_sees_a_violation(tmp_path):
    """The parser resolves relative imports the way Python does (a test that cannot fail is none)."""
    path = tmp_path / "blend.py"
    path.write_text("from ..texture.regions import _private\nfrom . import boolean\n")
    found = _imports("cm_mitsuba.geometry.blend", path)
    assert ("cm_mitsuba.texture.regions", ["_private"], 1) in found
    assert ("cm_mitsuba.geometry.boolean", [], 2) in found


#: The longest function body (lines after the docstring) the package keeps: longer ones are split
#: into named steps (docs/architecture.md).
MAX_BODY_LINES = 60


def _long_functions(source: str, where: str) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
            body = node.body
            has_doc = isinstance(body[0], ast.Expr) and isinstance(getattr(body[0], "value", None), ast.Constant) \
                and isinstance(body[0].value.value, str)
            first = body[1].lineno if has_doc and len(body) > 1 else body[0].lineno
            lines = node.end_lineno - first + 1
            if lines > MAX_BODY_LINES:
                found.append(f"{where}:{node.lineno} {node.name} ({lines} lines)")
    return found


def test_functions_are_short():
    long = [f for name, path in MODULES.items() for f in _long_functions(path.read_text(), name)]
    assert not long, "split these into named steps: " + "; ".join(long)
    assert _long_functions("def f():\n    '''doc'''\n" + "    x = 1\n" * (MAX_BODY_LINES + 1), "probe")

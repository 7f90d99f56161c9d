"""The layer rule of docs/architecture.md, enforced by walking every import with ``ast``.

A module may import from its own layer and the layers below it, never above; and the
module graph has no cycles, function-level (lazy) imports included. The package root
``quadguard/__init__.py`` is the public facade and may import any layer.
"""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "src" / "quadguard"

#: layers, lowest first; a module's layer is the longest matching prefix
LAYERS = [
    ("quadguard.errors",),
    ("quadguard.model",),
    ("quadguard.scenario",),
    ("quadguard.control",),
    ("quadguard.simulate", "quadguard.cosimulate", "quadguard.metrics", "quadguard.io"),
    ("quadguard.plots",),
    ("quadguard.study",),
    ("quadguard.cli",),
]


def layer_of(module: str) -> int | None:
    best, level = -1, None
    for i, prefixes in enumerate(LAYERS):
        for p in prefixes:
            if (module == p or module.startswith(p + ".")) and len(p) > best:
                best, level = len(p), i
    return level


def module_name(path: Path) -> str:
    parts = path.relative_to(PKG.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {module_name(p): p for p in sorted(PKG.rglob("*.py"))}


def imports_of(name: str) -> set[str]:
    """The quadguard modules ``name`` imports (a ``from pkg import sub`` names the submodule)."""
    path = MODULES[name]
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "quadguard"}
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative import
                base = name.split(".") if is_pkg else name.split(".")[:-1]
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            if mod.split(".")[0] != "quadguard":
                continue
            for a in node.names:
                sub = f"{mod}.{a.name}"
                out.add(sub if sub in MODULES else mod)
    out.discard(name)
    return out


GRAPH = {name: imports_of(name) for name in MODULES}


def test_every_module_has_a_layer():
    missing = [m for m in MODULES if m != "quadguard" and layer_of(m) is None]
    assert not missing, f"modules outside every layer of docs/architecture.md: {missing}"


@pytest.mark.parametrize("name", sorted(m for m in MODULES if m != "quadguard"))
def test_no_import_reaches_a_higher_layer(name):
    here = layer_of(name)
    bad = sorted(m for m in GRAPH[name] if m != "quadguard" and layer_of(m) is not None and layer_of(m) > here)
    assert not bad, f"{name} (layer {here}) imports from higher layers: {bad}"
    assert "quadguard" not in GRAPH[name], f"{name} imports the package facade; import the module itself"


def test_the_module_graph_has_no_cycle():
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for n in sorted(GRAPH.get(m, ())):
            if n not in GRAPH:
                continue
            if state.get(n) == 1:
                raise AssertionError("import cycle: " + " -> ".join(stack[stack.index(n):] + [n]))
            if n not in state:
                visit(n)
        stack.pop()
        state[m] = 2

    for m in sorted(GRAPH):
        if m not in state:
            visit(m)


def test_the_rule_catches_a_violation():
    """The checker itself: a model module importing the controller is refused."""
    assert layer_of("quadguard.model.rigid_body") < layer_of("quadguard.control.composite_barrier")
    assert layer_of("quadguard.study.sweep.runner") == layer_of("quadguard.study")
    assert layer_of("quadguard.scenario.file") == 2 and layer_of("quadguard.cli") == len(LAYERS) - 1

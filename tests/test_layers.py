"""The package graph: every import in cpjax points down its layers, and none is circular.

Layers, bottom first (DESIGN.md): the base modules (geometry, io, errors, schema, the compile
helpers); sim and render; nets, losses and optim; config; train; the command lines
(`__main__` modules). A module may import its own package and anything in a lower layer, never
a peer package of its own layer (sim never imports render, nor render sim) nor a higher one,
not even inside a function: every import statement counts, wherever it stands. The checker
reads the source with `ast` (nothing is imported), so it also sees imports that only run in a
rarely taken branch, and the planted tests show that it fails on what it must refuse.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1] / "cpjax"

BASE = ("cpjax", "cpjax.geometry", "cpjax.io", "cpjax.errors", "cpjax.schema", "cpjax._cache", "cpjax._compile",
        "cpjax.progress", "cpjax.cli")
# Each layer a list of packages (a package covers its submodules); bottom first.
LAYERS = (BASE, ("cpjax.sim", "cpjax.render"), ("cpjax.nets", "cpjax.losses", "cpjax.optim"), ("cpjax.config",),
          ("cpjax.train",))


def read_sources(root: Path = ROOT) -> dict[str, str]:
    """{module name: source} of every .py file under cpjax."""
    out = {}
    for f in sorted(root.rglob("*.py")):
        parts = list(f.relative_to(root.parent).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts.pop()
        out[".".join(parts)] = f.read_text()
    return out


def imports(name: str, source: str, modules: set[str]) -> set[str]:
    """The cpjax modules `name` imports anywhere in its source (module level, in functions,
    under `if TYPE_CHECKING`): `from a import b` names a.b when a.b is a module, else a."""
    package = name if f"{name}.__init__" in modules or any(m.startswith(name + ".") for m in modules) else \
        name.rpartition(".")[0]
    out = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.split(".")[0] == "cpjax"}
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: resolve against this module's package
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([node.module] if node.module else []))
            if base.split(".")[0] != "cpjax":
                continue
            for a in node.names:
                out.add(f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base)
    out.discard(name)
    return out


def rank(module: str) -> tuple[int, str]:
    """(layer index, the package that owns `module` in it). `__main__` modules are the top
    layer, each its own package."""
    if module.endswith(".__main__"):
        return len(LAYERS), module
    best = None
    for i, layer in enumerate(LAYERS):
        for pkg in layer:
            if module == pkg or module.startswith(pkg + "."):
                if best is None or len(pkg) > len(best[1]):
                    best = (i, pkg)
    if best is None:
        raise AssertionError(f"module {module} is in no layer: add it to tests/test_layers.py's LAYERS")
    return best


def violations(sources: dict[str, str]) -> list[str]:
    """One line for every import that points up or sideways, and for every import cycle."""
    modules = set(sources)
    graph = {m: imports(m, src, modules) for m, src in sources.items()}
    bad = []
    for m, targets in sorted(graph.items()):
        lm, pm = rank(m)
        for t in sorted(targets):
            lt, pt = rank(t)
            if lt > lm or (lt == lm and pt != pm and lm > 0):
                bad.append(f"{m} imports {t}: layer {pt} is {'above' if lt > lm else 'beside'} {pm}")
    # Cycles: a depth-first search over the whole graph (imports inside a package included).
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(m):
        state[m] = 1
        stack.append(m)
        for t in sorted(graph.get(m, ())):
            if state.get(t) == 1:
                bad.append("import cycle: " + " -> ".join(stack[stack.index(t):] + [t]))
            elif t not in state:
                visit(t)
        stack.pop()
        state[m] = 2

    for m in sorted(graph):
        if m not in state:
            visit(m)
    return bad


def test_every_import_points_down_and_none_is_circular():
    assert violations(read_sources()) == []


def test_a_planted_upward_import_fails():
    """render sits below train: an import of the train step inside a render function (where a
    lazy import would hide it from a check that only imports modules) is refused."""
    sources = read_sources()
    sources["cpjax.render.cloud"] += "\n\ndef _planted():\n    from cpjax.train import step  # noqa\n"
    found = violations(sources)
    assert found[0] == "cpjax.render.cloud imports cpjax.train.step: layer cpjax.train is above cpjax.render"
    # Every other complaint is a cycle the planted edge closes (train.step imports render).
    assert all(v.startswith("import cycle:") and "cpjax.render.cloud -> cpjax.train.step" in v for v in found[1:])


def test_a_planted_sideways_import_and_cycle_fail():
    """sim and render are peers (neither may import the other), and two modules importing each
    other inside one package form a cycle even though no layer is crossed."""
    sources = read_sources()
    sources["cpjax.sim.scene"] += "\nfrom cpjax.render import cloud  # noqa\n"
    sources["cpjax.sim.robot"] += "\nfrom cpjax.sim import scene  # noqa\n"  # scene imports robot
    found = violations(sources)
    assert "cpjax.sim.scene imports cpjax.render.cloud: layer cpjax.render is beside cpjax.sim" in found
    assert any(v.startswith("import cycle:") and "cpjax.sim.robot" in v and "cpjax.sim.scene" in v for v in found)


@pytest.mark.parametrize("module", ["cpjax.sim.raycast", "cpjax.train.step", "cpjax.sim.__main__"])
def test_modules_are_found_and_ranked(module):
    """The checker sees the tree as it is: these modules exist and have a layer."""
    sources = read_sources()
    assert module in sources
    rank(module)

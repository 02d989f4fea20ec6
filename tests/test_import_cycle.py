"""No module of hmc_usd imports itself back, through any chain of imports (lazy ones inside functions too).

``tests/test_layers.py`` checks the layers (subpackages) against each other; this checks the
modules within them: ``usd/read_skel.py`` and ``usd/read_source.py`` once imported each other.
"""

from __future__ import annotations

from test_layers import PACKAGE, find_cycle, imports, module_name


def module_graph() -> dict:
    """``{module: {hmc_usd modules it imports}}``; ``from X import a`` counts ``X.a`` when it is a module."""
    modules = {module_name(p)[0]: p for p in PACKAGE.rglob("*.py")}
    graph = {}
    for mod, path in modules.items():
        is_pkg = path.name == "__init__.py"
        deps = set()
        for name, _ in imports(path.read_text(), mod, is_pkg):
            if name in modules:
                deps.add(name)
        # A package's __init__ runs before any of its modules: importing ``hmc_usd.usd.x`` is no edge
        # back to ``hmc_usd`` (every module would then "import" the package it sits in).
        deps.discard(mod)
        graph[mod] = {d for d in deps if not mod.startswith(d + ".")}
    return graph


def test_no_module_imports_itself_back():
    graph = module_graph()
    assert "hmc_usd.usd.read_source" in graph and "hmc_usd.usd.meshes" in graph
    cycle = find_cycle(graph)
    assert cycle is None, "import cycle: " + " -> ".join(cycle)


def test_the_finder_sees_a_cycle():
    graph = module_graph()
    graph["hmc_usd.usd.meshes"] = graph["hmc_usd.usd.meshes"] | {"hmc_usd.usd.read_source"}
    cycle = find_cycle(graph)
    assert cycle is not None and "hmc_usd.usd.meshes" in cycle and "hmc_usd.usd.read_source" in cycle


def test_no_module_of_usd_over_450_lines():
    long = {p.name: n for p in (PACKAGE / "usd").glob("*.py") if (n := len(p.read_text().splitlines())) > 450}
    assert not long, f"modules of hmc_usd/usd over 450 lines: {long}"

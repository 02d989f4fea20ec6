"""The house drawn from the imports: every arrow runs down a layer, and no package imports itself back.

A *layer* is a subpackage of ``hmc_usd`` (``cli``, ``usd``, ...) or one of its top-level
modules (``api``, ``structures``, ...); ``hmc_usd`` itself is the package's ``__init__``.
Every ``import`` statement of every module counts, also those inside functions (the
lazy ones: a dependency is a dependency whenever it runs).  ``ALLOWED`` below is the
design; a module importing a layer its own layer does not list fails the test, naming
the file and line.  ``BASE`` may be imported from anywhere.

In short (each arrow may also skip layers downwards, as ``ALLOWED`` lists)::

    cli → training → {data, eval, model}
          eval → api → {usd, methods}
          data → usd → structures → geometry
          methods → {model, structures, geometry}
          model → geometry

Read it top-down: ``cli`` drives everything; ``training``, ``eval`` and ``data`` form the
wing above the core; the core is ``api → {usd, methods} → {model, geometry}``, with
``structures`` (the plain arrays passed between stages) above ``geometry`` because a
:class:`~hmc_usd.structures.MethodOutput` skins its frames with ``geometry.skinning``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

PACKAGE = Path(__file__).resolve().parents[1] / "hmc_usd"

#: Importable by every layer.
BASE = {"errors", "_version", "_checksum", "atomic_io"}

#: layer → the layers it may import (besides BASE and itself).
ALLOWED = {
    "hmc_usd": {"api", "usd", "batching"},  # the package __init__: schema registration, a lazy hmc_usd.retarget
    "cli": {"api", "training", "eval", "data", "methods", "usd", "model", "geometry", "structures", "render",
            "batching"},
    # batching: many retarget jobs on Dask, above the API
    "batching": {"api", "methods", "usd", "geometry", "structures"},
    # training: a user library is read as rigs by the UsdSkel reader (usd/read_skel.read_skinned)
    "training": {"data", "eval", "model", "usd", "gltf", "geometry", "structures"},
    "eval": {"api", "methods", "usd", "gltf", "geometry", "structures", "render"},
    "data": {"usd", "geometry", "structures", "render"},
    # render: flat-shaded pictures of meshes (arrays in, PNG/GIF out), for preview and benchmarks
    "render": set(),
    "api": {"methods", "usd", "geometry", "structures"},
    "methods": {"model", "geometry", "structures"},
    "usd": {"gltf", "geometry", "structures"},
    # gltf: glTF files as numpy arrays (hmc-usd import's reader and reference), an input format like usd
    "gltf": set(),
    "model": {"geometry"},
    "structures": {"geometry"},
    "geometry": set(),
    "errors": set(),
    "_version": set(),
    "_checksum": set(),
    # atomic_io: the one atomic file writer (layers, pictures, checkpoints, caches), so importable by all
    "atomic_io": set(),
}

#: layer → third-party top-level packages it must never import.
FORBIDDEN = {
    "usd": {"torch"},
    "model": {"pxr"},
    "geometry": {"pxr", "torch"},
    "gltf": {"pxr", "torch"},
    "structures": {"pxr", "torch"},
    "errors": {"pxr", "torch"},
    "_checksum": {"pxr", "torch"},
    "atomic_io": {"pxr", "torch"},
    "api": {"torch"},  # the method brings torch when it needs it
}


def module_name(path: Path, root: Path = PACKAGE) -> tuple[str, bool]:
    """``hmc_usd/usd/write.py`` → (``"hmc_usd.usd.write"``, False); a package's ``__init__`` → (its name, True)."""
    parts = list(path.relative_to(root.parent).with_suffix("").parts)
    if parts[-1] == "__init__":
        return ".".join(parts[:-1]), True
    return ".".join(parts), False


def imports(source: str, module: str, is_package: bool = False) -> list[tuple[str, int]]:
    """Absolute names (with line numbers) that ``source``, the text of ``module``, imports.

    ``from X import a`` yields ``X`` and ``X.a`` (``a`` may be a submodule); ``from .. import a``
    yields the parent package's ``a`` alone (a name that is no module still counts as its
    ``__init__``); relative imports are resolved against ``module``'s package.
    """
    package = module.split(".") if is_package else module.split(".")[:-1]
    out = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(alias.name, node.lineno) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                if node.level > len(package):
                    raise ValueError(f"{module}:{node.lineno}: relative import above the top package")
                base = package[: len(package) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module
            if node.module or not node.level:  # ``from .. import gltf`` imports the submodule, not the package's names
                out.append((name, node.lineno))
            out += [(f"{name}.{alias.name}", node.lineno) for alias in node.names if alias.name != "*"]
    return out


def layer(module: str) -> str:
    """The layer of a module: ``hmc_usd.usd.write`` → ``usd``; ``hmc_usd.api`` → ``api``; ``hmc_usd`` → ``hmc_usd``."""
    parts = module.split(".")
    return parts[1] if len(parts) > 1 else parts[0]


def imported_layer(name: str) -> str:
    """The layer an imported name lands in: as :func:`layer`, except that a name of the package's
    own namespace that is no module (``from hmc_usd import __version__``) is the package's ``__init__``."""
    parts = name.split(".")
    if len(parts) > 1 and parts[1] not in ALLOWED and not (
        (PACKAGE / parts[1]).is_dir() or (PACKAGE / f"{parts[1]}.py").is_file()
    ):
        return parts[0]
    return layer(name)


def violations(edges, allowed=ALLOWED, base=BASE, forbidden=FORBIDDEN) -> list[str]:
    """Messages for the edges (importer module, imported name, ``file:line``) that break the table."""
    out = []
    for importer, name, where in edges:
        src = layer(importer)
        top = name.split(".")[0]
        if src not in allowed:
            out.append(f"{where}: layer {src!r} is not in the table")
        elif top != "hmc_usd":
            if top in forbidden.get(src, ()):
                out.append(f"{where}: {src} must not import {top}")
        else:
            dst = imported_layer(name)
            if dst == src or dst in base:
                continue
            if dst not in allowed:
                out.append(f"{where}: {name}: layer {dst!r} is not in the table")
            elif dst not in allowed[src]:
                out.append(f"{where}: {src} imports {name} ({src} → {dst} runs against the layers)")
    return list(dict.fromkeys(_first_per_line(out)))


def _first_per_line(messages):
    """One message per ``file:line`` (``from X import a`` yields both X and X.a)."""
    seen = set()
    for m in messages:
        where = m.split(": ", 1)[0]
        if where not in seen:
            seen.add(where)
            yield m


def layer_graph(edges) -> dict:
    """``{layer: {layers it imports}}`` (hmc_usd names only, self-edges dropped)."""
    graph: dict = {}
    for importer, name, _ in edges:
        src = layer(importer)
        graph.setdefault(src, set())
        if name.split(".")[0] == "hmc_usd" and imported_layer(name) != src:
            graph[src].add(imported_layer(name))
    return graph


def find_cycle(graph: dict) -> list | None:
    """One cycle of ``graph`` (``[a, b, ..., a]``) or None (iterative depth-first search)."""
    state: dict = {}  # 1: on the current path, 2: done
    for start in sorted(graph):
        if state.get(start):
            continue
        path, stack = [start], [iter(sorted(graph.get(start, ())))]
        state[start] = 1
        while stack:
            nxt = next(stack[-1], None)
            if nxt is None:
                state[path.pop()] = 2
                stack.pop()
            elif state.get(nxt) == 1:
                return path[path.index(nxt):] + [nxt]
            elif not state.get(nxt):
                state[nxt] = 1
                path.append(nxt)
                stack.append(iter(sorted(graph.get(nxt, ()))))
    return None


def project_edges() -> list:
    """(importer module, imported name, ``file:line``) for every import in hmc_usd."""
    out = []
    for path in sorted(PACKAGE.rglob("*.py")):
        mod, is_pkg = module_name(path)
        rel = path.relative_to(PACKAGE.parent)
        out += [(mod, name, f"{rel}:{line}") for name, line in imports(path.read_text(), mod, is_pkg)]
    return out


# --------------------------------------------------------------------------- the project


def test_every_layer_is_in_the_table():
    found = {layer(module_name(p)[0]) for p in PACKAGE.rglob("*.py")}
    assert {"hmc_usd", "cli", "usd", "api", "structures"} <= found
    assert found - set(ALLOWED) == set(), f"add to ALLOWED in {__file__}: {sorted(found - set(ALLOWED))}"


def test_imports_run_down_the_layers():
    edges = project_edges()
    assert len(edges) > 200  # the walk found the imports
    bad = violations(edges)
    assert not bad, "\n".join(bad)


#: Numeric modules that read a user's file, and so are a boundary of the exception policy (hmc_usd/errors.py).
NUMERIC_BOUNDARIES = {"hmc_usd.model.checkpoint"}


def test_numeric_code_raises_value_errors_not_hmc_errors():
    """geometry/ and model/ raise ValueError / TypeError as numpy does; only the boundary knows files."""
    edges = project_edges()
    bad = [f"{where}: imports {name}" for mod, name, where in edges
           if layer(mod) in ("geometry", "model") and mod not in NUMERIC_BOUNDARIES
           and name.startswith("hmc_usd.errors")]
    assert not bad, "\n".join(bad)


def test_no_package_cycle():
    graph = layer_graph(project_edges())
    assert {"cli", "usd", "model", "data"} <= set(graph)
    cycle = find_cycle(graph)
    assert cycle is None, " → ".join(cycle)


def test_the_table_itself_is_layered():
    assert find_cycle({k: set(v) for k, v in ALLOWED.items()}) is None
    assert all(v <= set(ALLOWED) for v in ALLOWED.values())


# --------------------------------------------------------------------------- the checker on made-up imports


def test_relative_imports_are_resolved():
    src = "from ..usd import stage\nfrom . import mesh\nimport numpy as np\n\ndef f():\n    from ...hmc_usd import api\n"
    got = imports(src.replace("...hmc_usd", ".."), "hmc_usd.geometry.proximity")
    names = {n for n, _ in got}
    assert {"hmc_usd.usd", "hmc_usd.usd.stage", "hmc_usd.geometry.mesh", "numpy", "hmc_usd.api"} <= names
    assert ("hmc_usd.api", 6) in got  # a lazy import inside a function counts, with its line
    assert {n for n, _ in imports("from .lbs import lbs\n", "hmc_usd.model", is_package=True)} >= {"hmc_usd.model.lbs"}
    with pytest.raises(ValueError, match="above the top"):
        imports("from .... import x\n", "hmc_usd.usd.write")


def test_a_back_edge_fails():
    ok = [("hmc_usd.api", "hmc_usd.usd.write", "api.py:1"), ("hmc_usd.usd.write", "hmc_usd.errors", "write.py:2"),
          ("hmc_usd.usd.write", "numpy", "write.py:3"), ("hmc_usd.usd.write", "hmc_usd.usd.stage", "write.py:4")]
    assert violations(ok) == []
    back = ok + [("hmc_usd.geometry.mesh", "hmc_usd.usd.stage", "geometry/mesh.py:9")]
    (msg,) = violations(back)
    assert "geometry/mesh.py:9" in msg and "geometry → usd" in msg
    (msg,) = violations([("hmc_usd.data.dataset", "hmc_usd.model.graph_tensors", "data/dataset.py:147")])
    assert "data → model" in msg
    # the old ``from .. import __version__`` in usd/write.py: the package's __init__, above usd
    old = imports("def f():\n    from .. import __version__\n", "hmc_usd.usd.write")
    msgs = violations([("hmc_usd.usd.write", name, f"usd/write.py:{line}") for name, line in old])
    assert msgs and all("usd → hmc_usd" in m for m in msgs)


def test_forbidden_third_party_imports_fail():
    (msg,) = violations([("hmc_usd.usd.write", "torch.nn", "usd/write.py:5")])
    assert "usd must not import torch" in msg
    (msg,) = violations([("hmc_usd.model.hmc", "pxr", "model/hmc.py:5")])
    assert "model must not import pxr" in msg
    assert violations([("hmc_usd.methods.hmc", "torch", "methods/hmc.py:5")]) == []


def test_an_unknown_layer_fails():
    (msg,) = violations([("hmc_usd.newpkg.x", "hmc_usd.usd.stage", "newpkg/x.py:1")])
    assert "'newpkg' is not in the table" in msg


def test_cycles_are_found():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": set()}) is None
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    graph = layer_graph([("hmc_usd.data.x", "hmc_usd.model.y", "1"), ("hmc_usd.model.y", "hmc_usd.data.z", "2")])
    assert find_cycle(graph) == ["data", "model", "data"]
    # the old __init__ -> api -> usd/write -> __init__ loop
    graph = layer_graph([("hmc_usd", "hmc_usd.api", "1"), ("hmc_usd.api", "hmc_usd.usd.write", "2"),
                         ("hmc_usd.usd.write", "hmc_usd", "3")])
    assert find_cycle(graph) == ["api", "usd", "hmc_usd", "api"]

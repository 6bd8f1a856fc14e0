"""The package layout's rules, held by a test (the rules are stated in each subpackage's
docstring and in the README's layout table):

* the pipeline's packages import only the packages before them (:data:`ALLOWED`);
* ``plant/`` and ``vdc/`` never import CasADi; only ``numeric/`` imports both SymPy and CasADi;
* below the bridge (simulation, tuning, analysis, export) nothing imports SymPy;
* nothing imports ``cli/``; no module imports itself back through others (no circles).

Every import counts, also one inside a function: a lazy import is still a dependency.
"""

import ast
from pathlib import Path

import pytest

PKG = Path(__file__).resolve().parents[1] / "eha_design"

#: Cross-cutting helpers every package may use; they import no package of the pipeline.
UTILS = {"errors", "io", "limits", "profiles"}
#: package -> the packages it may import (besides itself and UTILS), in pipeline order.
ALLOWED = {
    "plant": set(),
    "vdc": {"plant"},
    "numeric": {"plant", "vdc"},
    "controllers": {"plant", "vdc", "numeric"},
    "sim": {"plant", "numeric", "controllers"},
    "analysis": {"plant", "vdc", "numeric", "controllers", "sim"},
    "tuning": {"plant", "numeric", "controllers", "sim", "analysis"},
    "export": {"plant", "vdc", "numeric", "controllers", "sim"},
    "report": {"plant", "vdc", "numeric", "controllers", "sim", "tuning", "analysis", "export"},
    "bench": {"plant", "vdc", "numeric", "controllers", "sim", "tuning", "analysis", "export"},
    "cli": {"plant", "vdc", "numeric", "controllers", "sim", "tuning", "analysis", "export", "report", "bench"},
    **{u: set() for u in UTILS},
}


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(PKG.parent).with_suffix("").parts)
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


MODULES = {_module_name(f): f for f in PKG.rglob("*.py")}


def _imports(path: Path) -> set[str]:
    """Absolute names of everything ``path`` imports (modules, and module.attribute for
    ``from m import a``)."""
    me = _module_name(path)
    pkg = me if path.name == "__init__.py" else me.rsplit(".", 1)[0]
    out = set()
    tree = ast.parse(path.read_text())
    # imports for annotations only (``if TYPE_CHECKING:``) are not run, so not dependencies
    typing_only = {id(n) for node in ast.walk(tree) if isinstance(node, ast.If)
                   and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING"
                   for stmt in node.body for n in ast.walk(stmt)}
    for node in ast.walk(tree):
        if id(node) in typing_only:
            continue
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")[: len(pkg.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from pkg import mod`` depends on pkg.mod, ``from mod import name`` on mod
            out |= {f"{mod}.{a.name}" if f"{mod}.{a.name}" in MODULES else mod for a in node.names}
    return out


def _internal_deps(name: str) -> set[str]:
    """The package's modules that ``name`` imports (an attribute import counts as its module)."""
    deps = set()
    for i in _imports(MODULES[name]):
        while i and i not in MODULES:
            i = i.rpartition(".")[0]
        if i and i != name and i != "eha_design":
            deps.add(i)
    return deps


def _package(name: str) -> str:
    parts = name.split(".")
    return parts[1] if len(parts) > 1 else ""


def _third_party(name: str) -> set[str]:
    return {i.split(".")[0] for i in _imports(MODULES[name])}


def test_every_module_sits_in_a_known_package():
    unknown = {n for n in MODULES if _package(n) not in ALLOWED and n not in ("eha_design", "eha_design.__main__")}
    assert not unknown, unknown


@pytest.mark.parametrize("name", sorted(n for n in MODULES if _package(n) in ALLOWED))
def test_packages_import_only_the_packages_before_them(name):
    pkg = _package(name)
    bad = {d for d in _internal_deps(name)
           if _package(d) not in ALLOWED[pkg] | UTILS | {pkg}}
    assert not bad, f"{name} ({pkg}/) imports {sorted(bad)}; {pkg}/ may import {sorted(ALLOWED[pkg])}"


def test_plant_and_vdc_never_import_casadi():
    for n in MODULES:
        if _package(n) in ("plant", "vdc"):
            assert "casadi" not in _third_party(n), n


def test_only_numeric_imports_both_sympy_and_casadi():
    both = {n for n in MODULES if {"sympy", "casadi"} <= _third_party(n)}
    assert both and all(_package(n) == "numeric" for n in both), sorted(both)


def test_nothing_below_the_bridge_imports_sympy():
    for n in MODULES:
        if _package(n) in ("controllers", "sim", "tuning", "analysis", "export"):
            assert "sympy" not in _third_party(n), n


def test_nothing_imports_the_cli():
    for n in MODULES:
        if _package(n) != "cli" and n != "eha_design.__main__":
            assert not any(d.startswith("eha_design.cli") for d in _internal_deps(n)), n


def test_no_import_circles():
    # depth-first search over the module graph; a back edge is a circle
    graph = {n: _internal_deps(n) - {"eha_design"} for n in MODULES}
    state, cycles = {}, []

    def visit(n, stack):
        state[n] = 1
        for d in sorted(graph[n]):
            if state.get(d) == 1:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in state:
                visit(d, stack + [d])
        state[n] = 2

    for n in sorted(graph):
        if n not in state:
            visit(n, [n])
    assert not cycles, "\n".join(" -> ".join(c) for c in cycles)


def test_the_graph_holds_known_edges():
    # the graph the checks read is the real one (relative imports resolved): known edges are in it
    assert "eha_design.plant.model" in _internal_deps("eha_design.numeric.functions")
    assert "sympy" in _third_party("eha_design.plant.model")


def test_every_package_folder_is_a_regular_package():
    # a folder without __init__.py imports from a checkout (namespace package) but is left
    # out of the installed wheel: `pip install .` then lacks it (report/ once was, its
    # __init__.py ignored by git)
    folders = {f.parent for f in PKG.rglob("*.py")}
    missing = sorted(str(d.relative_to(PKG)) for d in folders if not (d / "__init__.py").is_file())
    assert not missing, missing


def test_the_command_lines_controllers_are_the_registrys():
    """The parser spells the controller names so as to import no NumPy; they must be the
    registry's."""
    from eha_design.cli.common import CONTROLLER_NAMES
    from eha_design.controllers.registry import KNOWN_NAMES

    assert CONTROLLER_NAMES == KNOWN_NAMES


def test_the_command_lines_observers_are_the_gains_files():
    from eha_design.cli.common import OBSERVER_NAMES
    from eha_design.controllers.gains import OBSERVERS

    assert OBSERVER_NAMES == OBSERVERS

"""DESIGN's direction of imports, held by a test: model <- design <- verification;
numeric <- model, design; simulation <- numeric; tuning <- simulation; export <- numeric.
SymPy stops at the bridge and the numeric layer; CasADi-side modules never import it."""

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parents[1] / "eha_design"


def _imports(path: Path) -> set[str]:
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names}
        elif isinstance(node, ast.ImportFrom):
            mod = node.module or ""
            out.add(("." * node.level) + mod)
            out |= {("." * node.level) + (mod + "." if mod else "") + a.name for a in node.names}
    return out


def _uses(path: Path, *names: str) -> set[str]:
    imps = _imports(path)
    return {n for n in names if any(i == n or i.startswith(n + ".") or i.lstrip(".") == n.lstrip(".")
                                    or i.lstrip(".").startswith(n.lstrip(".") + ".") for i in imps)}


def test_numeric_side_never_imports_sympy():
    # Below the bridge: simulation, cases, metrics, tuning, controllers, export.
    files = [PKG / f for f in ("simulation.py", "cases.py", "metrics.py", "tuning.py", "controller.py", "bound.py",
                                    "causal.py")]
    files += sorted((PKG / "controllers").glob("*.py")) + sorted((PKG / "export").glob("*.py"))
    for f in files:
        assert "sympy" not in {i.split(".")[0] for i in _imports(f)}, f


def test_upstream_modules_do_not_import_downstream():
    assert not _uses(PKG / "model.py", ".design", ".verification", ".numeric", ".simulation")
    assert not _uses(PKG / "design.py", ".verification", ".numeric", ".simulation", ".tuning")
    assert not _uses(PKG / "verification.py", ".numeric", ".simulation", ".tuning", ".export")
    assert not _uses(PKG / "simulation.py", ".tuning", ".export", ".report", ".bound")
    # The bound sits beside tuning: it optimises over the simulator, no controller inside.
    assert not _uses(PKG / "bound.py", ".tuning", ".export", ".report", ".controllers", ".vdc")
    # The causal reference builds its own controller on the numeric layer and the baselines'
    # operating point; it does not tune, export or reach into the VDC.
    assert not _uses(PKG / "causal.py", ".tuning", ".export", ".report", ".vdc", ".bound")
    for f in PKG.rglob("*.py"):
        if f.parent.name != "cli" and f.name != "__main__.py":
            assert not any(i.lstrip(".").startswith("cli") for i in _imports(f)), f

"""The Python target: one standalone module (NumPy only) with the C library's API.

:func:`generate_functions` prints the step and initial-state functions with the SX printer
(:mod:`eha_design.export.pyprinter`); :func:`render` wraps them in ``eha_vdc.py`` (init,
reset, step, fault flags: the semantics of the C wrapper, :mod:`eha_design.export.c`) and
writes a ``check.py`` that replays the vector files; :func:`run_check` runs it in a fresh
interpreter, so the module is proven to work without CasADi or eha_design.
"""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path
from string import Template
from typing import Mapping, Sequence

import casadi as ca

from .pyprinter import RUNTIME_SOURCE, function_source
from .tmpl import template
from .spec import ExportError
from .vectors import CheckResult, parse_check_output

#: Names of the printed functions inside the module.
PRINTED_NAMES = {"step": "_step_function", "initial_state": "_initial_state_function"}


def generate_functions(functions: Mapping[str, ca.Function]) -> str:
    """The printed step and initial-state functions (with the printer's runtime), as text."""
    missing = set(PRINTED_NAMES) - set(functions)
    if missing:
        raise ExportError(f"the Python target needs the functions {sorted(missing)}")
    body = "\n\n".join(function_source(functions[role], name) for role, name in PRINTED_NAMES.items())
    return RUNTIME_SOURCE + "\n\n" + body


def _tuple(values: Sequence, per_line: int = 4, indent: str = "    ") -> str:
    items = [repr(float(v)) if isinstance(v, float) else repr(v) for v in values]
    rows = [", ".join(items[i:i + per_line]) for i in range(0, len(items), per_line)]
    return "(\n" + "".join(f"{indent}{r},\n" for r in rows) + ")"


_MODULE = template("python/module.py.tmpl")

_CHECK = template("python/check.py.tmpl")

_README = template("python/README.md.tmpl")


def render(desc: Mapping, functions_source: str) -> dict[str, bytes]:
    """``<prefix>.py``, ``check.py`` and ``README.md`` as ``{name: bytes}``."""
    prefix, sig, sz = desc["prefix"], desc["signals"], desc["sizes"]
    common = dict(
        prefix=prefix, version=desc["generator"]["eha_design"], casadi=desc["generator"]["casadi"],
        controller=desc["controller"]["name"],
        options=", ".join(f"{k}={v}" for k, v in desc["controller"]["options"].items()),
        gains=desc["sources"]["gains"], plant=desc["sources"]["plant"], Ts=repr(float(desc["controller"]["Ts"])),
        tol=f"{desc['check']['tolerance']:.1e}", u_floor=repr(float(desc["check"]["u_floor"])),
        **{k: sz[k] for k in ("ny", "nr", "ng", "nq", "nc", "nlog")},
    )
    module = Template(_MODULE).substitute(
        common, n_step=desc["functions"]["step"]["n_instructions"],
        y_names=", ".join(sig["y"]), r_names=", ".join(sig["r"]),
        y_tuple=_tuple(sig["y"]), r_tuple=_tuple(sig["r"]), g_tuple=_tuple(sig["g"]), q_tuple=_tuple(sig["q"]),
        c_tuple=_tuple(sig["c"]), log_tuple=_tuple(sig["log"]),
        g_values=_tuple(desc["defaults"]["g"], 3), q_values=_tuple(desc["defaults"]["q"], 3),
        g_rules=_tuple(desc["rules"]["g"], 8), q_rules=_tuple(desc["rules"]["q"], 8),
        relations=repr(tuple((a, b) for a, op, b in desc["relations"])),
        gain_relations=repr(tuple((a, b) for a, op, b in desc.get("gain_relations", []))),
        functions=functions_source,
    )
    compile(module, f"{prefix}.py", "exec")  # a syntax error here is a bug of the printer
    check = Template(_CHECK).substitute(common)
    readme = Template(_README).substitute(common, vectors=" ".join(v["file"] for v in desc["vectors"]))
    return {f"{prefix}.py": module.encode("utf-8"), "check.py": check.encode("utf-8"),
            "README.md": readme.encode("utf-8")}


def run_check(directory: str | Path, vectors: Sequence[str | Path], python: str | None = None,
              timeout: float = 600.0) -> CheckResult:
    """Run ``check.py`` of an exported Python target in a fresh interpreter."""
    proc = subprocess.run([python or sys.executable, "check.py", *map(str, vectors)], cwd=directory,
                          capture_output=True, text=True, timeout=timeout)
    return parse_check_output(proc.stdout, proc.stderr, proc.returncode)

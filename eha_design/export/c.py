"""The C99 target: CasADi-generated functions, a hand-written-template wrapper, check and build.

Stages (acados_template-style; :mod:`eha_design.export.pipeline` runs them in order):

* :func:`generate_functions` - CasADi's code generator writes the step (in its two parts,
  ``eha_vdc_prepare_casadi`` and ``eha_vdc_step_casadi``) and the initial-state function
  (``eha_vdc_initial_state_casadi``) to one C file and its header; the text is returned,
  nothing is written.
* :func:`render` - from the JSON description (:func:`eha_design.export.pipeline.describe`)
  and that text, every file of the library: ``eha_vdc.h``, ``eha_vdc.c``, ``check.c``,
  ``bench.c``, ``Makefile``, ``README.md``; returned as ``{name: bytes}``.
* :func:`compile_program` / :func:`run_check` - optional build and replay.

Warnings. CasADi's generated functions take ``(arg, res, iw, w, mem)``; straight-line SX
code uses neither ``iw``, ``w`` nor ``mem``, so ``-Wextra`` reports three unused parameters
per function, and no code-generator option removes them. The wrapper therefore includes the
generated file into its own translation unit between ``#pragma GCC diagnostic push`` /
``ignored "-Wunused-parameter"`` / ``pop`` (gcc and clang honour it): every file compiles
with the same strict flags (:data:`STRICT_FLAGS`), the generated code is not edited, and
the one suppression covers only CasADi's text. One translation unit also lets the compiler
inline the step into the wrapper.

``-ffp-contract=off`` keeps the compiler from fusing a multiply and an add into one FMA
instruction (gcc does so by default in GNU mode on targets that have FMA; clang within
an expression): the C controller then performs exactly the rounded operations of the
simulated one. ``-ffast-math`` is refused by an ``#error`` (it breaks the NaN checks).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
from dataclasses import dataclass
from pathlib import Path
from string import Template
from typing import Mapping, Sequence

import casadi as ca

from ..io import ToolProcess
from .tmpl import template
from .spec import PREFIX, ExportError
from .vectors import CheckResult, parse_check_output

#: Flags the library is required to compile cleanly with (gcc, clang).
STRICT_FLAGS = ("-std=c99", "-O2", "-Wall", "-Wextra", "-Werror", "-pedantic", "-ffp-contract=off")
#: Flags of the sanitizer build of the check program.
SANITIZE_FLAGS = ("-fsanitize=address,undefined", "-fno-sanitize-recover=all", "-fno-omit-frame-pointer", "-g")
#: Options of CasADi's code generator: a header, plain ``double`` and ``int``.
CODEGEN_OPTIONS = {"with_header": True, "casadi_real": "double", "casadi_int": "int"}
CASADI_BASENAME = "{prefix}_casadi"

# ----------------------------------------------------------------------------------------------
# stage 2: generate functions


def generate_functions(functions: Mapping[str, ca.Function], prefix: str) -> dict[str, str]:
    """CasADi C code of ``functions`` (one ``.c`` and its ``.h``), as text.

    Parameters
    ----------
    functions : mapping
        Role -> CasADi function (already named systematically).
    prefix : str
        Library prefix; the files are ``<prefix>_casadi.c`` / ``.h`` and CasADi prefixes its
        internal symbols with ``<prefix>_casadi_``.
    """
    base = CASADI_BASENAME.format(prefix=prefix)
    with tempfile.TemporaryDirectory(prefix="eha_cg_") as tmp:
        cg = ca.CodeGenerator(f"{base}.c", dict(CODEGEN_OPTIONS))
        for f in functions.values():
            cg.add(f)
        cg.generate(tmp + os.sep)
        return {f"{base}.c": Path(tmp, f"{base}.c").read_text(), f"{base}.h": Path(tmp, f"{base}.h").read_text()}


# ----------------------------------------------------------------------------------------------
# stage 4: render


def _c_comment(text: str) -> str:
    return text.replace("*/", "* /")


def _c_string(text: str) -> str:
    return '"' + text.replace("\\", "\\\\").replace('"', '\\"') + '"'


def _c_double(v: float) -> str:
    r = repr(float(v))  # shortest round trip; C compilers convert decimal literals correctly rounded
    return r if any(ch in r for ch in ".en") else r + ".0"


def _index_macros(upper: str, kind: str, names: Sequence[str], notes: Sequence[str] | None = None) -> str:
    lines = []
    for k, n in enumerate(names):
        note = f" /* {_c_comment(notes[k])} */" if notes and notes[k] else ""
        lines.append(f"#define {upper}_{kind}_{n} {k}{note}")
    return "\n".join(lines)


def _block_macros(upper: str, kind: str, blocks: Sequence) -> str:
    """``<P>_<KIND>_BLOCK_<block>`` (first index) and ``..._N`` (size) of each block of a
    layout (``[[block, start, stop], ...]``, :func:`eha_design.export.pipeline.describe`)."""
    lines = [f"#define {upper}_{kind}_BLOCK_{b} {start}\n#define {upper}_{kind}_BLOCK_{b}_N {stop - start}"
             for b, start, stop in blocks]
    return ("\n" + "\n".join(lines)) if lines else ""


def _name_table(name: str, size_macro: str, names: Sequence[str], len_macro: str) -> str:
    # Arrays of characters, not of pointers: no relocations, so the tables are plain
    # read-only data (no writable section at all in the object file).
    items = ",\n    ".join(_c_string(n) for n in names)
    return f"const char {name}[{size_macro}][{len_macro}] = {{\n    {items}\n}};"


def _doubles(values: Sequence[float], per_line: int = 3) -> str:
    vals = [_c_double(v) for v in values]
    rows = [", ".join(vals[i:i + per_line]) for i in range(0, len(vals), per_line)]
    return ",\n    ".join(rows)


_RULE_CODE = {"real": 0, "pos": 1, "nonneg": 2, "share": 3}

#: The vector-file reader shared by check.c and bench.c (two standalone programs).
_READ_LE = template("c/read_le.c.tmpl")


def _fill(template: str, **values: object) -> str:
    return Template(template).substitute({k: str(v) for k, v in values.items()})


_HEADER = template("c/header.h.tmpl")

_SOURCE = template("c/source.c.tmpl")

_CHECK = template("c/check.c.tmpl")

_BENCH = template("c/bench.c.tmpl")

_MAKEFILE = template("c/Makefile.tmpl")

_README = template("c/README.md.tmpl")


def _relations_c(prefix: str, relations: Sequence[Sequence[str]], names: Sequence[str], vector: str = "q") -> str:
    """The checks of ``lo < hi`` relations between entries of ``p->q`` (plant) or ``p->g``
    (gains); a failed one names its ``hi``."""
    table = {"q": "plant_names", "g": "gain_names"}[vector]
    out = []
    for lo, op, hi in relations:
        if op != "<":
            raise ExportError(f"unsupported relation {lo} {op} {hi}")
        i, j = names.index(lo), names.index(hi)
        out.append(f"    if (!(p->{vector}[{i}] < p->{vector}[{j}])) {{ /* {lo} < {hi} */\n"
                   f"        if (what != NULL) *what = {prefix}_{table}[{j}];\n"
                   f"        return {prefix.upper()}_ERR_PARAMS;\n    }}\n")
    return "".join(out)


def render(desc: Mapping, casadi_sources: Mapping[str, str]) -> dict[str, bytes]:
    """Every file of the C library but the vectors and the JSON, as ``{name: bytes}``.

    Parameters
    ----------
    desc : mapping
        The JSON description (:func:`eha_design.export.pipeline.describe`).
    casadi_sources : mapping
        :func:`generate_functions` output.
    """
    prefix = desc["prefix"]
    P = prefix.upper()
    sig, sz = desc["signals"], desc["sizes"]
    layouts = desc.get("layouts", {})
    fun = desc["functions"]
    base = CASADI_BASENAME.format(prefix=prefix)
    if set(casadi_sources) != {f"{base}.c", f"{base}.h"}:
        raise ExportError(f"expected CasADi sources {base}.c/.h, got {sorted(casadi_sources)}")
    units = desc["units"]
    common = dict(
        prefix=prefix, PREFIX=P, version=desc["generator"]["eha_design"], casadi=desc["generator"]["casadi"],
        controller=desc["controller"]["name"],
        options=", ".join(f"{k}={v}" for k, v in desc["controller"]["options"].items()),
        gains=_c_comment(desc["sources"]["gains"]), plant=_c_comment(desc["sources"]["plant"]),
        Ts=_c_double(desc["controller"]["Ts"]), casadi_base=base,
        step_fn=fun["step"]["name"], init_fn=fun["initial_state"]["name"], prep_fn=fun["prepare"]["name"],
        tol=f"{desc['check']['tolerance']:.1e}", u_floor=_c_double(desc["check"]["u_floor"]),
        **{k: sz[k] for k in ("ny", "nr", "ng", "nq", "nc", "nlog", "nprep")},
        name_len=1 + max(len(n) for names in sig.values() for n in names),
    )
    L = f"{P}_NAME_LEN"
    tables = {
        "y_table": _name_table(f"{prefix}_y_names", f"{P}_NY", sig["y"], L),
        "r_table": _name_table(f"{prefix}_r_names", f"{P}_NR", sig["r"], L),
        "g_table": _name_table(f"{prefix}_gain_names", f"{P}_NG", sig["g"], L),
        "q_table": _name_table(f"{prefix}_plant_names", f"{P}_NQ", sig["q"], L),
        "c_table": _name_table(f"{prefix}_state_names", f"{P}_NC", sig["c"], L),
        "log_table": _name_table(f"{prefix}_log_names", f"{P}_NLOG", sig["log"], L),
    }
    work = {f"{role}_sz_{k}": max(1, int(fun[name][f"sz_{k}"]))
            for role, name in (("step", "step"), ("init", "initial_state"), ("prep", "prepare"))
            for k in ("arg", "res", "iw", "w")}
    header = _fill(
        _HEADER, **common,
        y_macros=_index_macros(P, "Y", sig["y"], [units["y"].get(n, "") for n in sig["y"]]),
        r_macros=_index_macros(P, "R", sig["r"], [units["r"].get(n, "") for n in sig["r"]]),
        g_macros=_index_macros(P, "G", sig["g"], [units["g"].get(n, "") for n in sig["g"]]),
        q_macros=_index_macros(P, "Q", sig["q"], [units["q"].get(n, "") for n in sig["q"]]),
        c_macros=_index_macros(P, "C", sig["c"]) + _block_macros(P, "C", layouts.get("c", [])),
        log_macros=_index_macros(P, "LOG", sig["log"]) + _block_macros(P, "LOG", layouts.get("log", [])),
        c_summary=", ".join(f"{b} [{stop - start}]" for b, start, stop in layouts["c"]) if "c" in layouts
        else "see the state names",
    )
    source = _fill(
        _SOURCE, **common, **tables, **work,
        g_values=_doubles(desc["defaults"]["g"]), q_values=_doubles(desc["defaults"]["q"]),
        g_rules=", ".join(str(_RULE_CODE[x]) for x in desc["rules"]["g"]),
        q_rules=", ".join(str(_RULE_CODE[x]) for x in desc["rules"]["q"]),
        relations=_relations_c(prefix, desc["relations"], sig["q"])
        + _relations_c(prefix, desc.get("gain_relations", []), sig["g"], "g"),
    )
    vectors = [v["file"] for v in desc["vectors"]]
    makefile = _fill(_MAKEFILE, **common, vectors=" ".join(vectors), first_vector=vectors[0] if vectors else "",
                     sanitize_flags=" ".join(SANITIZE_FLAGS))
    readme = _fill(
        _README, **common, strict=" ".join(STRICT_FLAGS),
        vector_list=", ".join(f"case {v['case']}: {v['samples']} samples" for v in desc["vectors"]),
        y_names=", ".join(sig["y"]), r_names=", ".join(sig["r"]), g_names=", ".join(sig["g"][:9]) + ", then "
        "k_, c_, a_, b_ (adaptation gain, projection return gain, lower and upper bound) of each estimate",
        q_names=", ".join(sig["q"]), c_names=", ".join(sig["c"]), log_names=", ".join(sig["log"]),
    )
    files = {
        f"{prefix}.h": header, f"{prefix}.c": source,
        "check.c": _fill(_CHECK, read_le=_READ_LE, **common), "bench.c": _fill(_BENCH, read_le=_READ_LE, **common),
        "Makefile": makefile, "README.md": readme, **casadi_sources,
    }
    return {name: text.encode("utf-8") for name, text in files.items()}


# ----------------------------------------------------------------------------------------------
# stage 5 (optional): build and check


@dataclass(frozen=True)
class BuildResult:
    """Outcome of one compiler run.

    Attributes
    ----------
    ok : bool
        The compiler exited with status 0.
    command : tuple of str
        The command line.
    output : str
        The compiler's stderr and stdout (warnings would be here).
    executable : Path or None
        What was built.
    """

    ok: bool
    command: tuple[str, ...]
    output: str
    executable: Path | None = None


def find_compiler(name: str | None = None) -> str | None:
    """The path of ``name`` (default: ``$CC``, then ``cc``, ``gcc``, ``clang``), or None."""
    names = [name] if name else [os.environ.get("CC", ""), "cc", "gcc", "clang"]
    for n in names:
        if n and shutil.which(n):
            return shutil.which(n)
    return None


def compile_program(directory: str | Path, program: str = "check", *, cc: str | None = None,
                    flags: Sequence[str] = STRICT_FLAGS, extra: Sequence[str] = (),
                    output: str | None = None, shared: bool = False) -> BuildResult:
    """Compile ``check.c`` / ``bench.c`` (``program = "check" | "bench"``) with the library, or
    the shared library (``shared=True``), in ``directory``.

    Raises
    ------
    ExportError
        No C compiler found.
    """
    directory = Path(directory)
    compiler = find_compiler(cc)
    if compiler is None:
        raise ExportError(f"no C compiler found ({cc or 'cc, gcc, clang'}); cannot build the export")
    prefix = PREFIX
    if shared:
        out = output or f"lib{prefix}.so"
        cmd = [compiler, *flags, *extra, "-fPIC", "-shared", f"{prefix}.c", "-lm", "-o", out]
    else:
        if program not in ("check", "bench"):
            raise ExportError(f"program = {program!r} must be 'check' or 'bench'")
        out = output or f"{prefix}_{program}"
        src = [f"{program}.c", f"{prefix}.c"]
        cmd = [compiler, *flags, *extra, *src, "-lm", "-o", out]
    # an interrupt stops the compiler's whole process group (cc1, as, ld too, not only the driver)
    with ToolProcess(cmd, cwd=directory, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) as proc:
        stdout, stderr = proc.communicate()
    # absolute: run_check runs it from another folder (a relative --out broke `export --check`)
    return BuildResult(proc.returncode == 0, tuple(cmd), stderr + stdout,
                       (directory / out).resolve() if proc.returncode == 0 else None)


def run_check(executable: str | Path, vectors: Sequence[str | Path], cwd: str | Path | None = None,
              env: Mapping[str, str] | None = None, timeout: float = 600.0) -> CheckResult:
    """Run a built check program on ``vectors`` and parse its verdict."""
    proc = subprocess.run([str(executable), *map(str, vectors)], cwd=cwd, capture_output=True, text=True,
                          env=None if env is None else {**os.environ, **env}, timeout=timeout)
    return parse_check_output(proc.stdout, proc.stderr, proc.returncode)

"""The C99 target: CasADi-generated functions, a hand-written-template wrapper, check and build.

Stages (acados_template-style; :mod:`eha_design.export.pipeline` runs them in order):

* :func:`generate_functions` - CasADi's code generator writes the step and initial-state
  functions (``eha_vdc_step_casadi``, ``eha_vdc_initial_state_casadi``) to one C file and
  its header; the text is returned, nothing is written.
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


_RULE_CODE = {"real": 0, "pos": 1, "nonneg": 2}

#: The vector-file reader shared by check.c and bench.c (two standalone programs).
_READ_LE = r"""static int read_le(FILE* f, double* x, long n)
{
    unsigned char b[8];
    long i;
    int j;
    for (i = 0; i < n; ++i) {
        uint64_t v = 0;
        if (fread(b, 1, 8, f) != 8) {
            return 0;
        }
        for (j = 7; j >= 0; --j) {
            v = (v << 8) | (uint64_t)b[j];
        }
        memcpy(&x[i], &v, sizeof v);
    }
    return 1;
}"""


def _fill(template: str, **values: object) -> str:
    return Template(template).substitute({k: str(v) for k, v in values.items()})


_HEADER = r"""/* ${prefix}.h - adaptive Virtual Decomposition Control of an electro-hydrostatic actuator.
 *
 * Generated by eha_design ${version} (CasADi ${casadi}) from controller "${controller}"
 * (${options}); gains ${gains}; nominal plant ${plant}.
 * Do not edit: regenerate with `eha-design export --target c`. README.md has the details.
 *
 * Once per sample period ${PREFIX}_TS (fixed at generation, see eha_vdc_params.Ts):
 *
 *     ${prefix}_params p;  ${prefix}_state s;  double u;
 *     ${prefix}_params_default(&p);            exported gains and nominal plant
 *     p.g[${PREFIX}_G_k1] = 2500.0;            retune at run time, no regeneration
 *     if (${prefix}_init(&s, &p, y0, r0) != ${PREFIX}_OK) { ... }
 *     each sample: status = ${prefix}_step(&s, &p, y, r, &u);   apply u
 *
 * No heap allocation, no global mutable state (a controller is its two structs, so any
 * number of them can run side by side), C99 standard library and libm only.
 */
#ifndef ${PREFIX}_H
#define ${PREFIX}_H

#ifdef __cplusplus
extern "C" {
#endif

/* ---- sizes ---------------------------------------------------------------------------- */
#define ${PREFIX}_NY ${ny}    /* measurements y */
#define ${PREFIX}_NR ${nr}    /* reference r: x_ed and its first five derivatives */
#define ${PREFIX}_NG ${ng}   /* gains g (seed Table I names, adaptation constants k_ c_ a_ b_) */
#define ${PREFIX}_NQ ${nq}   /* nominal plant parameters q */
#define ${PREFIX}_NC ${nc}   /* controller state c: ${c_summary} */
#define ${PREFIX}_NLOG ${nlog} /* logged signals of the last valid step */
#define ${PREFIX}_NAME_LEN ${name_len} /* size of each entry of the name tables */
/* Sample period [s]. The CasADi step function has it built in (the discrete adaptation and
   filter laws are exact for this period), so it is fixed at generation. */
#define ${PREFIX}_TS ${Ts}

/* ---- measurement y[] indices (SI units) ----------------------------------------------- */
${y_macros}

/* ---- reference r[] indices ------------------------------------------------------------ */
${r_macros}

/* ---- gain g[] indices ----------------------------------------------------------------- */
${g_macros}

/* ---- nominal plant q[] indices -------------------------------------------------------- */
${q_macros}

/* ---- controller state c[] indices ----------------------------------------------------- */
${c_macros}

/* ---- log[] indices -------------------------------------------------------------------- */
${log_macros}

/* ---- status codes: 0 success, > 0 output held (see state.fault), < 0 call rejected ------- */
#define ${PREFIX}_OK 0
#define ${PREFIX}_HELD 1                 /* step: fault, last valid output held, state untouched */
#define ${PREFIX}_ERR_NULL (-1)          /* a NULL pointer */
#define ${PREFIX}_ERR_NOT_INITIALIZED (-2) /* step/reset before a successful init */
#define ${PREFIX}_ERR_PARAMS (-3)        /* init: a parameter is out of range (params_check) */
#define ${PREFIX}_ERR_INPUT (-4)         /* init: y0 or r0 not finite */
#define ${PREFIX}_ERR_RESULT (-5)        /* init: the initial state is not finite */
#define ${PREFIX}_ERR_WORK (-6)          /* the CasADi functions need more work space than compiled in */

/* ---- fault bits of state.fault (this step) and state.fault_latched (since init/reset) ---- */
#define ${PREFIX}_FAULT_Y 0x01u       /* a measurement is NaN or infinite */
#define ${PREFIX}_FAULT_R 0x02u       /* a reference value is NaN or infinite */
#define ${PREFIX}_FAULT_RESULT 0x04u  /* the computed output or next state is not finite */
#define ${PREFIX}_FAULT_TS 0x08u      /* params.Ts differs from ${PREFIX}_TS */
#define ${PREFIX}_FAULT_CASADI 0x10u  /* the generated function returned an error */

/* Every tunable number. Set g and q at run time (indices above; ${prefix}_gain_index and
   ${prefix}_plant_index look names up), then call ${prefix}_params_check. Ts is read-only:
   it documents the period the code was generated for, and init and step check it. */
typedef struct {
    double g[${PREFIX}_NG];  /* gains */
    double q[${PREFIX}_NQ];  /* nominal plant (the controller's model), SI units */
    double Ts;              /* sample period [s]; must equal ${PREFIX}_TS */
} ${prefix}_params;

/* The controller's memory. Read freely; write only through the functions. */
typedef struct {
    double c[${PREFIX}_NC];       /* estimates, command filters, last command (indices above) */
    double c_init[${PREFIX}_NC];  /* the state made by the last init (restored by reset) */
    double log[${PREFIX}_NLOG];   /* signals of the last valid step (indices above) */
    double u;                    /* last valid output [V]: returned again while faults hold it */
    unsigned int fault;          /* fault bits of the last step (0: that step was valid) */
    unsigned int fault_latched;  /* OR of the fault bits since init, reset or clear_faults */
    unsigned long n_steps;       /* valid steps since init or reset */
    unsigned long n_faults;      /* held steps since init or reset */
    int initialized;             /* set by a successful init */
} ${prefix}_state;

/* The exported gains and nominal plant, and Ts = ${PREFIX}_TS. */
void ${prefix}_params_default(${prefix}_params* p);
/* ${PREFIX}_OK, or ${PREFIX}_ERR_PARAMS (*what, if not NULL, names the entry); ERR_NULL. */
int ${prefix}_params_check(const ${prefix}_params* p, const char** what);
/* Index of a gain / plant parameter by its symbol ("k1", "A_e"), -1 if unknown. */
int ${prefix}_gain_index(const char* name);
int ${prefix}_plant_index(const char* name);
/* Start the controller at the first measurement y0 and reference r0: estimates at the nominal
   parameters (within their bounds), command filters at the exact required values and rates. */
int ${prefix}_init(${prefix}_state* s, const ${prefix}_params* p, const double y0[${PREFIX}_NY],
                 const double r0[${PREFIX}_NR]);
/* Back to the state made by the last init; clears faults and counters. */
int ${prefix}_reset(${prefix}_state* s);
/* Clear state.fault and state.fault_latched. */
void ${prefix}_clear_faults(${prefix}_state* s);
/* One sample: the command *u [V] for measurement y and reference r. On a NaN or infinite
   input (or result) the last valid output is returned in *u, the state is left untouched,
   the fault bits are set and ${PREFIX}_HELD is returned. */
int ${prefix}_step(${prefix}_state* s, const ${prefix}_params* p, const double y[${PREFIX}_NY],
                 const double r[${PREFIX}_NR], double* u);

/* sizeof the structs, for foreign-function interfaces that mirror them. */
unsigned long ${prefix}_sizeof_state(void);
unsigned long ${prefix}_sizeof_params(void);

/* Signal names, in index order (NUL-terminated, at most ${PREFIX}_NAME_LEN - 1 characters). */
extern const char ${prefix}_y_names[${PREFIX}_NY][${PREFIX}_NAME_LEN];
extern const char ${prefix}_r_names[${PREFIX}_NR][${PREFIX}_NAME_LEN];
extern const char ${prefix}_gain_names[${PREFIX}_NG][${PREFIX}_NAME_LEN];
extern const char ${prefix}_plant_names[${PREFIX}_NQ][${PREFIX}_NAME_LEN];
extern const char ${prefix}_state_names[${PREFIX}_NC][${PREFIX}_NAME_LEN];
extern const char ${prefix}_log_names[${PREFIX}_NLOG][${PREFIX}_NAME_LEN];

#ifdef __cplusplus
}
#endif

#endif /* ${PREFIX}_H */
"""

_SOURCE = r"""/* ${prefix}.c - wrapper of the CasADi-generated VDC functions (generated by eha_design ${version}).
 * Do not edit: regenerate. The control law itself is ${casadi_base}.c, written by CasADi's code
 * generator from the very function the simulation runs.
 */
#include "${prefix}.h"

#include <math.h>
#include <string.h>

#if defined(__FAST_MATH__)
#error "${prefix}: do not compile with -ffast-math: it removes the NaN checks and changes the arithmetic"
#endif

/* CasADi's functions, in this translation unit (inlining). Their signature has work arguments
   (iw, w, mem) that straight-line SX code does not use: the one suppressed warning. */
#if defined(__GNUC__)
#pragma GCC diagnostic push
#pragma GCC diagnostic ignored "-Wunused-parameter"
#endif
#include "${casadi_base}.c"
#if defined(__GNUC__)
#pragma GCC diagnostic pop
#endif

/* Work space of the generated functions, sized at generation; init checks it against
   what the functions report (${prefix}_*_casadi_work). */
#define STEP_SZ_ARG ${step_sz_arg}
#define STEP_SZ_RES ${step_sz_res}
#define STEP_SZ_IW ${step_sz_iw}
#define STEP_SZ_W ${step_sz_w}
#define INIT_SZ_ARG ${init_sz_arg}
#define INIT_SZ_RES ${init_sz_res}
#define INIT_SZ_IW ${init_sz_iw}
#define INIT_SZ_W ${init_sz_w}
#define INITIALIZED_MAGIC 0x56444321

${y_table}

${r_table}

${g_table}

${q_table}

${c_table}

${log_table}

/* The exported numbers (shortest decimal forms that read back to the same doubles). */
static const double default_g[${PREFIX}_NG] = {
    ${g_values}
};
static const double default_q[${PREFIX}_NQ] = {
    ${q_values}
};
/* Sign rules: 0 any finite number, 1 > 0, 2 >= 0 (the gains-file and plant-file rules). */
static const signed char gain_rule[${PREFIX}_NG] = {${g_rules}};
static const signed char plant_rule[${PREFIX}_NQ] = {${q_rules}};

static int all_finite(const double* x, int n)
{
    int k;
    for (k = 0; k < n; ++k) {
        if (!isfinite(x[k])) {
            return 0;
        }
    }
    return 1;
}

static int rule_holds(signed char rule, double v)
{
    if (!isfinite(v)) {
        return 0;
    }
    return rule == 1 ? v > 0.0 : rule == 2 ? v >= 0.0 : 1;
}

static int find_name(const char (*names)[${PREFIX}_NAME_LEN], int n, const char* name)
{
    int k;
    if (name == NULL) {
        return -1;
    }
    for (k = 0; k < n; ++k) {
        if (strcmp(names[k], name) == 0) {
            return k;
        }
    }
    return -1;
}

void ${prefix}_params_default(${prefix}_params* p)
{
    if (p == NULL) {
        return;
    }
    memcpy(p->g, default_g, sizeof default_g);
    memcpy(p->q, default_q, sizeof default_q);
    p->Ts = ${PREFIX}_TS;
}

int ${prefix}_params_check(const ${prefix}_params* p, const char** what)
{
    int k;
    if (p == NULL) {
        return ${PREFIX}_ERR_NULL;
    }
    if (p->Ts != ${PREFIX}_TS) {
        if (what != NULL) *what = "Ts";
        return ${PREFIX}_ERR_PARAMS;
    }
    for (k = 0; k < ${PREFIX}_NG; ++k) {
        if (!rule_holds(gain_rule[k], p->g[k])) {
            if (what != NULL) *what = ${prefix}_gain_names[k];
            return ${PREFIX}_ERR_PARAMS;
        }
    }
    for (k = 0; k < ${PREFIX}_NQ; ++k) {
        if (!rule_holds(plant_rule[k], p->q[k])) {
            if (what != NULL) *what = ${prefix}_plant_names[k];
            return ${PREFIX}_ERR_PARAMS;
        }
    }
${relations}    if (what != NULL) *what = NULL;
    return ${PREFIX}_OK;
}

int ${prefix}_gain_index(const char* name)
{
    return find_name(${prefix}_gain_names, ${PREFIX}_NG, name);
}

int ${prefix}_plant_index(const char* name)
{
    return find_name(${prefix}_plant_names, ${PREFIX}_NQ, name);
}

static int work_fits(void)
{
    casadi_int a, r, iw, w;
    if (${step_fn}_work(&a, &r, &iw, &w) != 0 || a > STEP_SZ_ARG || r > STEP_SZ_RES
        || iw > STEP_SZ_IW || w > STEP_SZ_W) {
        return 0;
    }
    if (${init_fn}_work(&a, &r, &iw, &w) != 0 || a > INIT_SZ_ARG || r > INIT_SZ_RES
        || iw > INIT_SZ_IW || w > INIT_SZ_W) {
        return 0;
    }
    return 1;
}

int ${prefix}_init(${prefix}_state* s, const ${prefix}_params* p, const double y0[${PREFIX}_NY],
                 const double r0[${PREFIX}_NR])
{
    const casadi_real* arg[INIT_SZ_ARG];
    casadi_real* res[INIT_SZ_RES];
    casadi_int iw[INIT_SZ_IW];
    casadi_real w[INIT_SZ_W];
    double c0[${PREFIX}_NC];
    int status;
    if (s == NULL) {
        return ${PREFIX}_ERR_NULL;
    }
    s->initialized = 0;
    if (p == NULL || y0 == NULL || r0 == NULL) {
        return ${PREFIX}_ERR_NULL;
    }
    status = ${prefix}_params_check(p, NULL);
    if (status != ${PREFIX}_OK) {
        return status;
    }
    if (!work_fits()) {
        return ${PREFIX}_ERR_WORK;
    }
    if (!all_finite(y0, ${PREFIX}_NY) || !all_finite(r0, ${PREFIX}_NR)) {
        return ${PREFIX}_ERR_INPUT;
    }
    arg[0] = y0;
    arg[1] = r0;
    arg[2] = p->g;
    arg[3] = p->q;
    res[0] = c0;
    if (${init_fn}(arg, res, iw, w, 0) != 0 || !all_finite(c0, ${PREFIX}_NC)) {
        return ${PREFIX}_ERR_RESULT;
    }
    memcpy(s->c_init, c0, sizeof c0);
    s->initialized = INITIALIZED_MAGIC;
    return ${prefix}_reset(s);
}

int ${prefix}_reset(${prefix}_state* s)
{
    if (s == NULL) {
        return ${PREFIX}_ERR_NULL;
    }
    if (s->initialized != INITIALIZED_MAGIC) {
        return ${PREFIX}_ERR_NOT_INITIALIZED;
    }
    memcpy(s->c, s->c_init, sizeof s->c);
    memset(s->log, 0, sizeof s->log);
    s->u = 0.0; /* no command issued yet (the state's u_prev starts at 0 V as well) */
    s->fault = 0u;
    s->fault_latched = 0u;
    s->n_steps = 0ul;
    s->n_faults = 0ul;
    return ${PREFIX}_OK;
}

void ${prefix}_clear_faults(${prefix}_state* s)
{
    if (s != NULL) {
        s->fault = 0u;
        s->fault_latched = 0u;
    }
}

int ${prefix}_step(${prefix}_state* s, const ${prefix}_params* p, const double y[${PREFIX}_NY],
                 const double r[${PREFIX}_NR], double* u)
{
    const casadi_real* arg[STEP_SZ_ARG];
    casadi_real* res[STEP_SZ_RES];
    casadi_int iw[STEP_SZ_IW];
    casadi_real w[STEP_SZ_W];
    double u_next = 0.0;
    double c_next[${PREFIX}_NC];
    double log_next[${PREFIX}_NLOG];
    unsigned int fault = 0u;
    if (s == NULL || u == NULL) {
        if (u != NULL) *u = 0.0;
        return ${PREFIX}_ERR_NULL;
    }
    if (s->initialized != INITIALIZED_MAGIC) {
        *u = 0.0;
        return ${PREFIX}_ERR_NOT_INITIALIZED;
    }
    if (p == NULL || y == NULL || r == NULL) {
        *u = s->u;
        return ${PREFIX}_ERR_NULL;
    }
    if (p->Ts != ${PREFIX}_TS) fault |= ${PREFIX}_FAULT_TS;
    if (!all_finite(y, ${PREFIX}_NY)) fault |= ${PREFIX}_FAULT_Y;
    if (!all_finite(r, ${PREFIX}_NR)) fault |= ${PREFIX}_FAULT_R;
    if (fault == 0u) {
        arg[0] = s->c;
        arg[1] = y;
        arg[2] = r;
        arg[3] = p->g;
        arg[4] = p->q;
        res[0] = &u_next;
        res[1] = c_next;
        res[2] = log_next;
        if (${step_fn}(arg, res, iw, w, 0) != 0) {
            fault |= ${PREFIX}_FAULT_CASADI;
        } else if (!isfinite(u_next) || !all_finite(c_next, ${PREFIX}_NC)) {
            fault |= ${PREFIX}_FAULT_RESULT;
        }
    }
    if (fault != 0u) {
        /* Hold: nothing of the controller's state changes, only the fault record. */
        s->fault = fault;
        s->fault_latched |= fault;
        s->n_faults += 1ul;
        *u = s->u;
        return ${PREFIX}_HELD;
    }
    memcpy(s->c, c_next, sizeof c_next);
    memcpy(s->log, log_next, sizeof log_next);
    s->u = u_next;
    s->fault = 0u;
    s->n_steps += 1ul;
    *u = u_next;
    return ${PREFIX}_OK;
}

unsigned long ${prefix}_sizeof_state(void)
{
    return (unsigned long)sizeof(${prefix}_state);
}

unsigned long ${prefix}_sizeof_params(void)
{
    return (unsigned long)sizeof(${prefix}_params);
}
"""

_CHECK = r"""/* check.c - replay the recorded closed loops through ${prefix}_step (generated by eha_design ${version}).
 *
 * usage: ${prefix}_check VECTORS...      (make check)
 *
 * For each vector file (format in README.md): params from the file's g and q (which must
 * equal ${prefix}_params_default), ${prefix}_init with the first recorded measurement and
 * reference, then one ${prefix}_step per recorded sample. Deviations:
 *   command  |u_c - u_sim| / max(|u_sim|, ${u_floor} V)
 *   state    |c_c[j] - c_sim[j]| / c_scale[j]   (c_scale: largest |c[j]| of the run)
 * Pass: both <= ${tol} on every sample. Then the fault behaviour is exercised (NaN and
 * infinite inputs, a changed Ts, reset). Exit 0 pass, 1 fail, 2 unreadable input.
 */
#include "${prefix}.h"

#include <math.h>
#include <stdint.h>
#include <stdio.h>
#include <string.h>

#define TOL ${tol}
#define U_FLOOR ${u_floor}
#define REC (${PREFIX}_NY + ${PREFIX}_NR + 1 + ${PREFIX}_NC)

typedef char double_is_64_bits[(sizeof(double) == 8) ? 1 : -1];

/* n little-endian IEEE-754 binary64 numbers, on any host byte order */
${read_le}

typedef struct {
    double dev_u, dev_c;
    long k_u, k_c;
    int j_c;
} result;

/* 0 ok (deviations in *res), 2 unreadable, 1 the controller refused a sample */
static int replay(const char* path, result* res, ${prefix}_state* s, ${prefix}_params* p,
                  double y_last[${PREFIX}_NY], double r_last[${PREFIX}_NR])
{
    char line[256];
    int version, ny, nr, ng, nq, nc, j, status, defaults_equal = 1;
    long n, k;
    int case_no;
    double scale[${PREFIX}_NC], rec[REC], u;
    ${prefix}_params defaults;
    FILE* f = fopen(path, "rb");
    if (f == NULL) {
        fprintf(stderr, "%s: cannot open\n", path);
        return 2;
    }
    if (fgets(line, (int)sizeof line, f) == NULL
        || sscanf(line, "EHAVDC-VECTORS %d case %d samples %ld ny %d nr %d ng %d nq %d nc %d",
                  &version, &case_no, &n, &ny, &nr, &ng, &nq, &nc) != 8
        || version != 1 || ny != ${PREFIX}_NY || nr != ${PREFIX}_NR || ng != ${PREFIX}_NG
        || nq != ${PREFIX}_NQ || nc != ${PREFIX}_NC || n < 1) {
        fprintf(stderr, "%s: not a version-1 vector file of this controller\n", path);
        fclose(f);
        return 2;
    }
    ${prefix}_params_default(&defaults);
    *p = defaults;
    if (!read_le(f, p->g, ${PREFIX}_NG) || !read_le(f, p->q, ${PREFIX}_NQ) || !read_le(f, scale, ${PREFIX}_NC)) {
        fprintf(stderr, "%s: truncated\n", path);
        fclose(f);
        return 2;
    }
    for (j = 0; j < ${PREFIX}_NG; ++j) defaults_equal &= p->g[j] == defaults.g[j];
    for (j = 0; j < ${PREFIX}_NQ; ++j) defaults_equal &= p->q[j] == defaults.q[j];
    res->dev_u = res->dev_c = 0.0;
    res->k_u = res->k_c = 0;
    res->j_c = 0;
    for (k = 0; k < n; ++k) {
        const double* y = rec;
        const double* r = rec + ${PREFIX}_NY;
        double u_sim, d;
        const double* c_sim = rec + ${PREFIX}_NY + ${PREFIX}_NR + 1;
        if (!read_le(f, rec, REC)) {
            fprintf(stderr, "%s: truncated at sample %ld\n", path, k);
            fclose(f);
            return 2;
        }
        u_sim = rec[${PREFIX}_NY + ${PREFIX}_NR];
        if (k == 0) {
            status = ${prefix}_init(s, p, y, r);
            if (status != ${PREFIX}_OK) {
                fprintf(stderr, "%s: ${prefix}_init returned %d\n", path, status);
                fclose(f);
                return 1;
            }
        }
        for (j = 0; j < ${PREFIX}_NC; ++j) {
            d = fabs(s->c[j] - c_sim[j]) / scale[j];
            if (!(d <= res->dev_c)) {
                res->dev_c = d;
                res->k_c = k;
                res->j_c = j;
            }
        }
        status = ${prefix}_step(s, p, y, r, &u);
        if (status != ${PREFIX}_OK) {
            fprintf(stderr, "%s: sample %ld: ${prefix}_step returned %d (fault 0x%x)\n", path, k, status, s->fault);
            fclose(f);
            return 1;
        }
        d = fabs(u - u_sim) / fmax(fabs(u_sim), U_FLOOR);
        if (!(d <= res->dev_u)) {
            res->dev_u = d;
            res->k_u = k;
        }
        memcpy(y_last, y, sizeof(double) * ${PREFIX}_NY);
        memcpy(r_last, r, sizeof(double) * ${PREFIX}_NR);
    }
    fclose(f);
    printf("%s: case %d, %ld samples: command deviation %.3e (sample %ld), state deviation %.3e "
           "(sample %ld, %s)%s\n", path, case_no, n, res->dev_u, res->k_u, res->dev_c, res->k_c,
           ${prefix}_state_names[res->j_c], defaults_equal ? "" : "; recorded g, q differ from the defaults");
    if (!defaults_equal) {
        res->dev_u = res->dev_c = HUGE_VAL;
    }
    return 0;
}

#define EXPECT(cond, what) do { if (!(cond)) { printf("fault test failed: %s\n", what); return 0; } } while (0)

/* Faults hold the output and leave the state untouched; reset restores the initial state. */
static int fault_test(${prefix}_state* s, ${prefix}_params* p, const double y[${PREFIX}_NY],
                      const double r[${PREFIX}_NR])
{
    ${prefix}_state before, blank;
    double yb[${PREFIX}_NY], rb[${PREFIX}_NR], u = -1.0;
    int status;
    memset(&blank, 0, sizeof blank);
    EXPECT(${prefix}_step(&blank, p, y, r, &u) == ${PREFIX}_ERR_NOT_INITIALIZED && u == 0.0, "step before init");
    before = *s;
    memcpy(yb, y, sizeof yb);
    memcpy(rb, r, sizeof rb);
    yb[${PREFIX}_NY - 1] = NAN;
    status = ${prefix}_step(s, p, yb, r, &u);
    EXPECT(status == ${PREFIX}_HELD && u == before.u, "NaN measurement: output held");
    EXPECT(memcmp(s->c, before.c, sizeof s->c) == 0 && memcmp(s->log, before.log, sizeof s->log) == 0,
           "NaN measurement: state untouched");
    EXPECT(s->fault == ${PREFIX}_FAULT_Y && s->fault_latched == ${PREFIX}_FAULT_Y, "NaN measurement: fault flag");
    rb[0] = INFINITY;
    status = ${prefix}_step(s, p, y, rb, &u);
    EXPECT(status == ${PREFIX}_HELD && u == before.u && memcmp(s->c, before.c, sizeof s->c) == 0,
           "infinite reference: held");
    EXPECT(s->fault == ${PREFIX}_FAULT_R && s->fault_latched == (${PREFIX}_FAULT_Y | ${PREFIX}_FAULT_R),
           "infinite reference: fault flags");
    p->Ts *= 2.0;
    status = ${prefix}_step(s, p, y, r, &u);
    p->Ts /= 2.0;
    EXPECT(status == ${PREFIX}_HELD && s->fault == ${PREFIX}_FAULT_TS, "changed Ts: held");
    EXPECT(s->n_faults == before.n_faults + 3ul && s->n_steps == before.n_steps, "fault counters");
    status = ${prefix}_step(s, p, y, r, &u);
    EXPECT(status == ${PREFIX}_OK && s->fault == 0u && s->fault_latched != 0u && isfinite(u),
           "valid step after faults");
    ${prefix}_clear_faults(s);
    EXPECT(s->fault_latched == 0u, "clear_faults");
    EXPECT(${prefix}_reset(s) == ${PREFIX}_OK && memcmp(s->c, s->c_init, sizeof s->c) == 0 && s->u == 0.0,
           "reset restores the initial state");
    return 1;
}

int main(int argc, char** argv)
{
    static ${prefix}_state s;
    ${prefix}_params p;
    double y[${PREFIX}_NY], r[${PREFIX}_NR], worst_u = 0.0, worst_c = 0.0;
    result res;
    int i, status, faults_ok;
    if (argc < 2) {
        fprintf(stderr, "usage: %s VECTORS...\n", argv[0]);
        return 2;
    }
    for (i = 1; i < argc; ++i) {
        status = replay(argv[i], &res, &s, &p, y, r);
        if (status != 0) {
            printf("RESULT fail\n");
            return status;
        }
        worst_u = fmax(worst_u, res.dev_u);
        worst_c = fmax(worst_c, res.dev_c);
    }
    faults_ok = fault_test(&s, &p, y, r);
    printf("fault behaviour: %s\n", faults_ok ? "ok" : "FAILED");
    printf("RESULT %s max_dev_u %.6e max_dev_c %.6e tol %.1e\n",
           (worst_u <= TOL && worst_c <= TOL && faults_ok) ? "pass" : "fail", worst_u, worst_c, TOL);
    return (worst_u <= TOL && worst_c <= TOL && faults_ok) ? 0 : 1;
}
"""

_BENCH = r"""/* bench.c - time ${prefix}_step (generated by eha_design ${version}).
 *
 * usage: ${prefix}_bench VECTORS [RUNS]   (make bench)
 * Replays the recorded measurements of one vector file through ${prefix}_step, RUNS times
 * (default 7), and prints the median and the range of the time per step. Uses POSIX
 * clock_gettime and malloc for the recorded inputs; the library itself uses neither.
 */
#define _POSIX_C_SOURCE 199309L
#include "${prefix}.h"

#include <stdint.h>
#include <stdio.h>
#include <stdlib.h>
#include <string.h>
#include <time.h>

#define REC (${PREFIX}_NY + ${PREFIX}_NR + 1 + ${PREFIX}_NC)

${read_le}

static int cmp(const void* a, const void* b)
{
    double x = *(const double*)a, y = *(const double*)b;
    return (x > y) - (x < y);
}

static double now_ns(void)
{
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec * 1e9 + (double)t.tv_nsec;
}

int main(int argc, char** argv)
{
    static ${prefix}_state s;
    ${prefix}_params p;
    char line[256];
    int version, ny, nr, ng, nq, nc, case_no, runs = 7, run;
    long n, k, passes, pass;
    double scale[${PREFIX}_NC], *rec, times[101], u;
    volatile double sink = 0.0;
    FILE* f;
    if (argc < 2) {
        fprintf(stderr, "usage: %s VECTORS [RUNS]\n", argv[0]);
        return 2;
    }
    if (argc > 2) runs = atoi(argv[2]);
    if (runs < 1 || runs > 101) runs = 7;
    f = fopen(argv[1], "rb");
    if (f == NULL || fgets(line, (int)sizeof line, f) == NULL
        || sscanf(line, "EHAVDC-VECTORS %d case %d samples %ld ny %d nr %d ng %d nq %d nc %d",
                  &version, &case_no, &n, &ny, &nr, &ng, &nq, &nc) != 8 || nc != ${PREFIX}_NC || n < 1) {
        fprintf(stderr, "%s: not a vector file of this controller\n", argv[1]);
        return 2;
    }
    ${prefix}_params_default(&p);
    rec = (double*)malloc(sizeof(double) * (size_t)(n * REC));
    if (rec == NULL || !read_le(f, p.g, ${PREFIX}_NG) || !read_le(f, p.q, ${PREFIX}_NQ)
        || !read_le(f, scale, ${PREFIX}_NC) || !read_le(f, rec, n * REC)) {
        fprintf(stderr, "%s: cannot read\n", argv[1]);
        return 2;
    }
    fclose(f);
    if (${prefix}_init(&s, &p, rec, rec + ${PREFIX}_NY) != ${PREFIX}_OK) {
        fprintf(stderr, "init failed\n");
        return 1;
    }
    passes = 200000 / n + 1; /* at least 2e5 steps per run */
    for (run = 0; run < runs; ++run) {
        double t0 = now_ns();
        for (pass = 0; pass < passes; ++pass) {
            ${prefix}_reset(&s);
            for (k = 0; k < n; ++k) {
                const double* x = rec + k * REC;
                ${prefix}_step(&s, &p, x, x + ${PREFIX}_NY, &u);
                sink += u;
            }
        }
        times[run] = (now_ns() - t0) / (double)(passes * n);
    }
    qsort(times, (size_t)runs, sizeof times[0], cmp);
    printf("BENCH ns_per_step median %.2f min %.2f max %.2f runs %d steps_per_run %ld\n",
           times[runs / 2], times[0], times[runs - 1], runs, passes * n);
    printf("RUNS");
    for (run = 0; run < runs; ++run) printf(" %.2f", times[run]);
    printf("\n");
    free(rec);
    return sink == sink ? 0 : 1;
}
"""

_MAKEFILE = """\
# Makefile of the exported VDC controller (generated by eha_design ${version}; see README.md).
#   make          library lib${prefix}.a, the replay check and the benchmark
#   make check    build and replay the recorded closed loops (must print RESULT pass)
#   make bench    time ${prefix}_step
#   make shared   lib${prefix}.so (for ctypes and other FFIs)
#   make sanitize the check under AddressSanitizer and UndefinedBehaviorSanitizer
#   make clean
CC ?= cc
AR ?= ar
# -ffp-contract=off: no fused multiply-add, so the exact operations of the simulated
# controller (gcc and clang). Drop WERROR= for an unknown compiler's new warnings.
WERROR = -Werror
CFLAGS = -O2
STRICT = -std=c99 -Wall -Wextra -pedantic -ffp-contract=off $$(WERROR)
SANITIZE = ${sanitize_flags}
LDLIBS = -lm
VECTORS = ${vectors}
SOURCES = ${prefix}.c ${prefix}.h ${casadi_base}.c ${casadi_base}.h

all: lib${prefix}.a ${prefix}_check ${prefix}_bench

${prefix}.o: $$(SOURCES)
\t$$(CC) $$(STRICT) $$(CFLAGS) -c ${prefix}.c -o $$@

lib${prefix}.a: ${prefix}.o
\t$$(AR) rcs $$@ ${prefix}.o

lib${prefix}.so: $$(SOURCES)
\t$$(CC) $$(STRICT) $$(CFLAGS) -fPIC -shared ${prefix}.c $$(LDLIBS) -o $$@

${prefix}_check: check.c lib${prefix}.a
\t$$(CC) $$(STRICT) $$(CFLAGS) check.c lib${prefix}.a $$(LDLIBS) -o $$@

${prefix}_bench: bench.c lib${prefix}.a
\t$$(CC) $$(STRICT) $$(CFLAGS) bench.c lib${prefix}.a $$(LDLIBS) -o $$@

${prefix}_check_sanitize: check.c $$(SOURCES)
\t$$(CC) $$(STRICT) -O1 $$(SANITIZE) check.c ${prefix}.c $$(LDLIBS) -o $$@

check: ${prefix}_check
\t./${prefix}_check $$(VECTORS)

bench: ${prefix}_bench
\t./${prefix}_bench ${first_vector}

shared: lib${prefix}.so

sanitize: ${prefix}_check_sanitize
\t./${prefix}_check_sanitize $$(VECTORS)

clean:
\trm -f ${prefix}.o lib${prefix}.a lib${prefix}.so ${prefix}_check ${prefix}_bench ${prefix}_check_sanitize

.PHONY: all check bench shared sanitize clean
"""

_README = """\
# ${prefix}: the adaptive VDC controller as a C99 library

Generated by eha_design ${version} (CasADi ${casadi}) from controller `${controller}`
(${options}), gains `${gains}`, nominal plant `${plant}`. Do not edit the files;
regenerate them:

    eha-design export --gains FILE [--plant FILE] --target c --out DIR

## Files

* `${prefix}.h`, `${prefix}.c`: the API (parameter and state structs, init, reset, step).
* `${casadi_base}.c`, `${casadi_base}.h`: the control law (`${step_fn}`, `${init_fn}`),
  written by CasADi's code generator from the function the simulation runs; compiled
  inside `${prefix}.c`.
* `check.c`: replays the recorded closed loops (`make check`).
* `bench.c`: times the step (`make bench`).
* `vectors/*.bin`: the recorded closed loops (${vector_list}).
* `${prefix}_interface.json`: the interface (sizes, names, units, defaults, generated functions).

## Build

    make            # lib${prefix}.a, ${prefix}_check, ${prefix}_bench
    make check      # must end with "RESULT pass"
    make bench      # nanoseconds per step
    make shared     # lib${prefix}.so
    make sanitize   # the check under -fsanitize=address,undefined

Or add `${prefix}.c` (which includes `${casadi_base}.c`) to your build and link `-lm`.
Flags: `${strict}`. The generated CasADi functions have three work arguments that
straight-line code does not use; `${prefix}.c` includes them between
`#pragma GCC diagnostic push/ignored "-Wunused-parameter"/pop`, the only suppression.
`-ffp-contract=off` forbids fused multiply-adds so that the C code performs the exact
operations of the simulated controller; do not use `-ffast-math` (refused by `#error`).

## API

    ${prefix}_params p;  ${prefix}_state s;  double u;  int status;  const char* what;
    ${prefix}_params_default(&p);                 /* exported gains g[], nominal plant q[], Ts */
    p.g[${PREFIX}_G_k1] = 2500.0;                 /* retune at run time ...               */
    p.g[${prefix}_gain_index("omega_f")] = 800.0; /* ... by macro or by name              */
    if (${prefix}_params_check(&p, &what) != ${PREFIX}_OK) { /* what names the bad entry */ }
    status = ${prefix}_init(&s, &p, y0, r0);      /* first measurement and reference     */
    /* every ${Ts} s: */
    status = ${prefix}_step(&s, &p, y, r, &u);    /* apply u */

* `y[${ny}]`: ${y_names} (SI units; `${PREFIX}_Y_*` indices).
* `r[${nr}]`: ${r_names}: the desired position and its first five time derivatives.
* `g[${ng}]`: ${g_names} (`${PREFIX}_G_*`).
* `q[${nq}]`: the controller's model of the plant, ${q_names} (`${PREFIX}_Q_*`, SI units).
* state `c[${nc}]`: ${c_names} (`${PREFIX}_C_*`); `log[${nlog}]`: ${log_names}.
* The sample period is **fixed at generation** (${Ts} s, `${PREFIX}_TS`): the discrete
  adaptation and filter laws inside the step are exact for it. `p.Ts` only records it;
  `init` rejects and `step` holds when it differs.
* `init` computes the initial state at run time from `y0, r0` exactly as the simulation
  does: estimates at the nominal parameters clipped to `[a_, b_]`, command filters at the
  exact required values and rates.
* `reset` returns to the state made by the last `init`; `clear_faults` clears the flags.
* Returned status: `${PREFIX}_OK` (0); `${PREFIX}_HELD` (1): a measurement or reference was NaN
  or infinite, or the result was not finite, or `p.Ts` changed: `*u` is the last valid
  output, the estimates, filters and every other state are untouched, and the reason is in
  `s.fault` (this step) and `s.fault_latched` (since init/reset/clear_faults): bits
  `${PREFIX}_FAULT_Y`, `_R`, `_RESULT`, `_TS`, `_CASADI`; negative: the call was rejected
  (`${PREFIX}_ERR_NULL`, `_NOT_INITIALIZED`, `_PARAMS`, `_INPUT`, `_RESULT`, `_WORK`).
* `step` does not re-validate `g` and `q` (cost); call `${prefix}_params_check` after retuning.
* No heap allocation (the CasADi work arrays are fixed-size arrays on the stack, sized at
  generation and checked in `init`), no global mutable state, only `<math.h>`, `<string.h>`.

## Proof of equality

`vectors/caseN.bin` are the closed loops of eha_design's simulation (`simulate_closed_loop`)
on the plant and gains above. Format: one ASCII line
`EHAVDC-VECTORS 1 case N samples n ny 6 nr 6 ng ${ng} nq ${nq} nc ${nc}`, then little-endian
binary64: `g[ng] q[nq] c_scale[nc]` and per sample `y[6] r[6] u c[nc]` (`c`: the state before
that sample's step). `check.c` runs `init` on the first sample and `step` on every sample, and
requires on every sample

* command: `|u_c - u_sim| / max(|u_sim|, ${u_floor} V) <= ${tol}`,
* state: `|c_c[j] - c_sim[j]| / c_scale[j] <= ${tol}` (`c_scale[j]`: largest `|c[j]|` in the run),

then exercises the fault behaviour.
"""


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
        step_fn=fun["step"]["name"], init_fn=fun["initial_state"]["name"],
        tol=f"{desc['check']['tolerance']:.1e}", u_floor=_c_double(desc["check"]["u_floor"]),
        **{k: sz[k] for k in ("ny", "nr", "ng", "nq", "nc", "nlog")},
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
            for role, name in (("step", "step"), ("init", "initial_state")) for k in ("arg", "res", "iw", "w")}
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
    proc = subprocess.run(cmd, cwd=directory, capture_output=True, text=True)
    return BuildResult(proc.returncode == 0, tuple(cmd), proc.stderr + proc.stdout,
                       directory / out if proc.returncode == 0 else None)


def run_check(executable: str | Path, vectors: Sequence[str | Path], cwd: str | Path | None = None,
              env: Mapping[str, str] | None = None, timeout: float = 600.0) -> CheckResult:
    """Run a built check program on ``vectors`` and parse its verdict."""
    proc = subprocess.run([str(executable), *map(str, vectors)], cwd=cwd, capture_output=True, text=True,
                          env=None if env is None else {**os.environ, **env}, timeout=timeout)
    return parse_check_output(proc.stdout, proc.stderr, proc.returncode)

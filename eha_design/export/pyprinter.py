"""A printer from CasADi SX functions to straight-line Python (``math`` and NumPy only).

CasADi generates C but not Python. An SX function is a list of scalar instructions
(``Function.n_instructions``, ``instruction_id``, ``instruction_input``,
``instruction_output``, ``instruction_constant``); each becomes one Python assignment
to a local variable ``w<k>`` (``k`` the instruction's work slot), in CasADi's order, so
the printed function performs the same IEEE-754 double operations in the same order as
CasADi's virtual machine and its generated C, and gives the same bits.

Python raises where C returns an IEEE special value (``x / 0.0``, ``math.exp(1000)``,
``math.sqrt(-1)``, ``math.sin(inf)``); the printed code guards division inline and calls
small helpers (:data:`RUNTIME_SOURCE`) for the functions that can raise, so a non-finite
intermediate behaves as in C.

Following ``pydy.codegen``: :func:`function_source` returns text and touches nothing.
"""

from __future__ import annotations

import math

import casadi as ca

from .spec import ExportError

#: Helpers the printed code calls; prepended once to a generated module.
RUNTIME_SOURCE = '''\
import math as _math

import numpy as _np

_INF = _math.inf
_NAN = _math.nan


def _ieee(f_math, f_numpy):
    """``f_math`` where it returns; IEEE-754's answer (via NumPy) where Python would raise."""
    def f(*a):
        try:
            return f_math(*a)
        except (ValueError, OverflowError, ZeroDivisionError):
            with _np.errstate(all="ignore"):
                return float(f_numpy(*a))
    return f


def _div0(a, b):
    """``a / b`` for ``b == 0`` as IEEE-754 defines it (Python raises)."""
    if a != a or a == 0.0:
        return _NAN
    return _math.copysign(_INF, a) * _math.copysign(1.0, b)


def _fmin(a, b):
    """C99 ``fmin`` as glibc computes it: a NaN argument loses; ``fmin(0.0, -0.0)`` is the first."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a <= b else b


def _fmax(a, b):
    """C99 ``fmax`` as glibc computes it: a NaN argument loses; ``fmax(0.0, -0.0)`` is the first."""
    if a != a:
        return b
    if b != b:
        return a
    return a if a >= b else b


def _sign(a):
    """CasADi's sign: -1, 1, or the argument itself (0, -0, NaN)."""
    return -1.0 if a < 0 else (1.0 if a > 0 else a)


_exp = _ieee(_math.exp, _np.exp)
_log = _ieee(_math.log, _np.log)
_sqrt = _ieee(_math.sqrt, _np.sqrt)
_pow = _ieee(_math.pow, _np.power)
_sin = _ieee(_math.sin, _np.sin)
_cos = _ieee(_math.cos, _np.cos)
_tan = _ieee(_math.tan, _np.tan)
_asin = _ieee(_math.asin, _np.arcsin)
_acos = _ieee(_math.acos, _np.arccos)
_sinh = _ieee(_math.sinh, _np.sinh)
_cosh = _ieee(_math.cosh, _np.cosh)
_acosh = _ieee(_math.acosh, _np.arccosh)
_atanh = _ieee(_math.atanh, _np.arctanh)
_log1p = _ieee(_math.log1p, _np.log1p)
_expm1 = _ieee(_math.expm1, _np.expm1)
_hypot = _ieee(_math.hypot, _np.hypot)
_fmod = _ieee(_math.fmod, _np.fmod)
# math.floor/ceil return ints (losing -0.0); the result always has the argument's sign.
_floor = _ieee(lambda a: _math.copysign(float(_math.floor(a)), a), _np.floor)
_ceil = _ieee(lambda a: _math.copysign(float(_math.ceil(a)), a), _np.ceil)
_tanh = _math.tanh
_atan = _math.atan
_atan2 = _math.atan2
_asinh = _math.asinh
_erf = _math.erf
_copysign = _math.copysign
'''

#: CasADi operation -> Python expression template over its operands ``{0}``, ``{1}``.
#: Comparisons and logic give 1.0/0.0 as C does; C's truth (non-zero, NaN true) is Python's.
OPS: dict[int, str] = {
    ca.OP_ASSIGN: "{0}",
    ca.OP_ADD: "{0} + {1}",
    ca.OP_SUB: "{0} - {1}",
    ca.OP_MUL: "{0} * {1}",
    ca.OP_DIV: "({0} / {1} if {1} else _div0({0}, {1}))",
    ca.OP_INV: "(1.0 / {0} if {0} else _div0(1.0, {0}))",
    ca.OP_NEG: "-{0}",
    ca.OP_SQ: "{0} * {0}",
    ca.OP_TWICE: "2.0 * {0}",
    ca.OP_FABS: "abs({0})",
    ca.OP_SIGN: "_sign({0})",
    ca.OP_COPYSIGN: "_copysign({0}, {1})",
    ca.OP_FMIN: "_fmin({0}, {1})",
    ca.OP_FMAX: "_fmax({0}, {1})",
    ca.OP_LT: "(1.0 if {0} < {1} else 0.0)",
    ca.OP_LE: "(1.0 if {0} <= {1} else 0.0)",
    ca.OP_EQ: "(1.0 if {0} == {1} else 0.0)",
    ca.OP_NE: "(1.0 if {0} != {1} else 0.0)",
    ca.OP_NOT: "(0.0 if {0} else 1.0)",
    ca.OP_AND: "(1.0 if ({0} and {1}) else 0.0)",
    ca.OP_OR: "(1.0 if ({0} or {1}) else 0.0)",
    ca.OP_IF_ELSE_ZERO: "({1} if {0} else 0.0)",
    ca.OP_EXP: "_exp({0})",
    ca.OP_LOG: "_log({0})",
    ca.OP_SQRT: "_sqrt({0})",
    ca.OP_POW: "_pow({0}, {1})",
    ca.OP_CONSTPOW: "_pow({0}, {1})",
    ca.OP_SIN: "_sin({0})",
    ca.OP_COS: "_cos({0})",
    ca.OP_TAN: "_tan({0})",
    ca.OP_ASIN: "_asin({0})",
    ca.OP_ACOS: "_acos({0})",
    ca.OP_ATAN: "_atan({0})",
    ca.OP_ATAN2: "_atan2({0}, {1})",
    ca.OP_SINH: "_sinh({0})",
    ca.OP_COSH: "_cosh({0})",
    ca.OP_TANH: "_tanh({0})",
    ca.OP_ASINH: "_asinh({0})",
    ca.OP_ACOSH: "_acosh({0})",
    ca.OP_ATANH: "_atanh({0})",
    ca.OP_LOG1P: "_log1p({0})",
    ca.OP_EXPM1: "_expm1({0})",
    ca.OP_HYPOT: "_hypot({0}, {1})",
    ca.OP_FMOD: "_fmod({0}, {1})",
    ca.OP_FLOOR: "_floor({0})",
    ca.OP_CEIL: "_ceil({0})",
    ca.OP_ERF: "_erf({0})",
}

_OP_NAMES = {getattr(ca, n): n for n in dir(ca) if n.startswith("OP_")}


def _constant(v: float) -> str:
    if math.isnan(v):
        return "_NAN"
    if math.isinf(v):
        return "_INF" if v > 0 else "-_INF"
    return repr(float(v))  # shortest text that reads back to the same double


def function_source(f: ca.Function, name: str | None = None, indent: str = "    ") -> str:
    """Python source of ``def name(arg0, ..., argN): ... return (res0, ..., resM)``.

    Each argument is a sequence of the input's entries (dense columns; lists of floats
    are fastest), each result a list of floats. The code needs :data:`RUNTIME_SOURCE`.

    Parameters
    ----------
    f : casadi.Function
        An SX function with dense column inputs and outputs.
    name : str, optional
        Name of the printed function (default ``f.name()``).

    Raises
    ------
    ExportError
        ``f`` is not an SX function, has a non-dense argument, or uses an operation the
        printer does not know (the message names it).
    """
    if not f.is_a("SXFunction"):
        raise ExportError(f"{f.name()}: only SX functions can be printed (got {f.class_name()})")
    name = name or f.name()
    if not name.isidentifier():
        raise ExportError(f"{name!r} is not a Python identifier")
    args = [f"arg{k}" for k in range(f.n_in())]
    for k in range(f.n_in()):
        if not f.sparsity_in(k).is_dense():
            raise ExportError(f"{f.name()}: input {f.name_in(k)} is not dense")
    lines = [f"def {name}({', '.join(args)}):",
             f'{indent}"""{f.name()}: ({", ".join(f.name_in())}) -> ({", ".join(f.name_out())}); '
             f'{f.n_instructions()} CasADi instructions."""']
    for k in range(f.n_out()):
        if not f.sparsity_out(k).is_dense():
            raise ExportError(f"{f.name()}: output {f.name_out(k)} is not dense")
        lines.append(f"{indent}res{k} = [0.0] * {f.nnz_out(k)}")
    for i in range(f.n_instructions()):
        op = f.instruction_id(i)
        ins, outs = f.instruction_input(i), f.instruction_output(i)
        if op == ca.OP_INPUT:
            lines.append(f"{indent}w{outs[0]} = arg{ins[0]}[{ins[1]}]")
        elif op == ca.OP_OUTPUT:
            lines.append(f"{indent}res{outs[0]}[{outs[1]}] = w{ins[0]}")
        elif op == ca.OP_CONST:
            lines.append(f"{indent}w{outs[0]} = {_constant(f.instruction_constant(i))}")
        elif op in OPS:
            operands = [f"w{j}" for j in ins]
            lines.append(f"{indent}w{outs[0]} = {OPS[op].format(*operands)}")
        else:
            raise ExportError(f"{f.name()}: instruction {i} is {_OP_NAMES.get(op, op)}, which the Python "
                              "printer does not support")
    lines.append(f"{indent}return ({''.join(f'res{k}, ' for k in range(f.n_out()))})")
    return "\n".join(lines) + "\n"


def module_source(functions: dict[str, ca.Function], docstring: str = "") -> str:
    """A self-contained module: :data:`RUNTIME_SOURCE` and every function printed under its key."""
    head = f'"""{docstring}"""\n\n' if docstring else ""
    body = "\n\n".join(function_source(f, name) for name, f in functions.items())
    return head + RUNTIME_SOURCE + "\n\n" + body

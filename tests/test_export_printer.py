"""The SX-to-Python printer against CasADi's own evaluation, op by op and on the VDC functions.

Reference: the CasADi function evaluated numerically (its virtual machine, the code the
simulation runs). Arithmetic, comparisons and libm calls are the same IEEE-754 operations
in both, so the printed code must give the same bits - including signed zeros, infinities
and NaN where Python itself would raise. One ulp is allowed only for the few functions
whose CPython and C++ implementations are not both plain libm calls (listed).
"""

import itertools
import math

import casadi as ca
import numpy as np
import pytest

from eha_design.export.pyprinter import OPS, RUNTIME_SOURCE, function_source, module_source
from eha_design.export.spec import ExportError

x, y = ca.SX.sym("x"), ca.SX.sym("y")

UNARY = {
    ca.OP_NEG: -x, ca.OP_SQ: x * x, ca.OP_TWICE: 2 * x, ca.OP_INV: 1 / x, ca.OP_FABS: ca.fabs(x),
    ca.OP_SIGN: ca.sign(x), ca.OP_NOT: ca.logic_not(x), ca.OP_EXP: ca.exp(x), ca.OP_LOG: ca.log(x),
    ca.OP_SQRT: ca.sqrt(x), ca.OP_SIN: ca.sin(x), ca.OP_COS: ca.cos(x), ca.OP_TAN: ca.tan(x),
    ca.OP_ASIN: ca.asin(x), ca.OP_ACOS: ca.acos(x), ca.OP_ATAN: ca.atan(x), ca.OP_SINH: ca.sinh(x),
    ca.OP_COSH: ca.cosh(x), ca.OP_TANH: ca.tanh(x), ca.OP_ASINH: ca.asinh(x), ca.OP_ACOSH: ca.acosh(x),
    ca.OP_ATANH: ca.atanh(x), ca.OP_LOG1P: ca.log1p(x), ca.OP_EXPM1: ca.expm1(x), ca.OP_FLOOR: ca.floor(x),
    ca.OP_CEIL: ca.ceil(x), ca.OP_ERF: ca.erf(x), ca.OP_CONSTPOW: x ** 2.5,
}
BINARY = {
    ca.OP_ADD: x + y, ca.OP_SUB: x - y, ca.OP_MUL: x * y, ca.OP_DIV: x / y, ca.OP_POW: x ** y,
    ca.OP_FMIN: ca.fmin(x, y), ca.OP_FMAX: ca.fmax(x, y), ca.OP_LT: x < y, ca.OP_LE: x <= y,
    ca.OP_EQ: x == y, ca.OP_NE: x != y, ca.OP_AND: ca.logic_and(x, y), ca.OP_OR: ca.logic_or(x, y),
    ca.OP_IF_ELSE_ZERO: ca.if_else(x, y, 0), ca.OP_ATAN2: ca.atan2(x, y), ca.OP_HYPOT: ca.hypot(x, y),
    ca.OP_FMOD: ca.fmod(x, y), ca.OP_COPYSIGN: ca.copysign(x, y),
}
#: Functions whose CPython and CasADi (C++) versions may differ in the last bit for normal
#: arguments; IEEE special cases are still compared exactly.
ULP_ALLOWED = {ca.OP_ERF}
#: The operations of the VDC step and initial state (filter and exact modes), which must
#: all be covered exactly.
VDC_OPS = {ca.OP_ADD, ca.OP_SUB, ca.OP_MUL, ca.OP_DIV, ca.OP_NEG, ca.OP_EXP, ca.OP_TANH, ca.OP_FABS,
           ca.OP_FMIN, ca.OP_FMAX, ca.OP_SQ, ca.OP_TWICE, ca.OP_LT, ca.OP_LE, ca.OP_NOT, ca.OP_SIGN,
           ca.OP_IF_ELSE_ZERO, ca.OP_OR,  # OR: conditional adaptation (voltage limited or a clamp)
           ca.OP_INV}  # INV: the load filter's discrete map at its chosen bandwidth (omega_fl)

SPECIAL = [0.0, -0.0, 0.5, -0.5, 1.0, -1.0, 2.0, -3.0, 0.7, 1e308, -1e308, 710.0, -750.0, 1e-310,
           math.inf, -math.inf, math.nan]


def _load(src: str, name: str):
    ns: dict = {}
    exec(compile(RUNTIME_SOURCE + "\n" + src, "<printed>", "exec"), ns)
    return ns[name]


def _same(a: float, b: float) -> bool:
    """Same double, NaN equal to NaN, 0.0 different from -0.0."""
    if math.isnan(a) or math.isnan(b):
        return math.isnan(a) and math.isnan(b)
    return a == b and math.copysign(1.0, a) == math.copysign(1.0, b)


def _ops(f: ca.Function) -> set[int]:
    return {f.instruction_id(k) for k in range(f.n_instructions())}


def _check(op: int, f: ca.Function, points) -> None:
    g = _load(function_source(f, "g"), "g")
    with np.errstate(all="ignore"):
        for pt in points:
            want = float(f(*pt))
            (got,), = g(*[[v] for v in pt])
            if op in ULP_ALLOWED and math.isfinite(want) and want != 0:
                assert abs(got - want) <= 2 * math.ulp(want), (op, pt, got, want)
            else:
                assert _same(got, want), f"{op}: {pt}: printed {got!r}, CasADi {want!r}"


@pytest.mark.parametrize("op", list(UNARY), ids=lambda o: str(o))
def test_unary_op_matches_casadi_bit_for_bit(op):
    f = ca.Function("f", [x], [UNARY[op]])
    assert op in _ops(f)
    rng = np.random.default_rng(op)
    _check(op, f, [(v,) for v in SPECIAL + list(rng.uniform(-3, 3, 20))])


@pytest.mark.parametrize("op", list(BINARY), ids=lambda o: str(o))
def test_binary_op_matches_casadi_bit_for_bit(op):
    f = ca.Function("f", [x, y], [BINARY[op]])
    assert op in _ops(f)
    rng = np.random.default_rng(op)
    _check(op, f, list(itertools.product(SPECIAL, SPECIAL)) + [tuple(rng.uniform(-3, 3, 2)) for _ in range(20)])


def test_every_op_of_the_vdc_is_printable_and_tested():
    from eha_design.export.consistent import initial_state_function
    from eha_design.controllers.vdc import vdc_controller

    used = set()
    for mode in ("filter", "exact"):
        ctrl = vdc_controller(derivatives=mode)
        used |= _ops(ctrl.step) | _ops(initial_state_function(ctrl, "init"))
    used -= {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}
    assert used <= VDC_OPS <= set(OPS)
    assert VDC_OPS <= set(UNARY) | set(BINARY)  # each has its own test above


def test_constants_and_vector_arguments():
    v = ca.SX.sym("v", 3)
    f = ca.Function("f", [v, x], [ca.vertcat(v[2] * 0.1 + x, 3.0, -v[0]), ca.inf * v[1], ca.DM(1.0 / 3.0) * x],
                    ["v", "x"], ["a", "b", "c"])
    g = _load(function_source(f, "g"), "g")
    args = ([1.5, -2.0, 7.25], [0.3])
    got = g(*args)
    want = [np.asarray(o).ravel().tolist() for o in f(np.array(args[0]), args[1][0])]
    assert [list(r) for r in got] == want


def test_printed_vdc_step_and_initial_state_equal_casadi():
    """Random states and inputs in both derivative modes: identical outputs, every entry."""
    from eha_design.export.consistent import initial_state_function
    from eha_design.controllers.gains import default_gains
    from eha_design.plant.params import builtin_plant
    from eha_design.controllers.vdc import vdc_controller

    rng = np.random.default_rng(7)
    q = np.array(builtin_plant().as_vector())
    for mode in ("filter", "exact"):
        ctrl = vdc_controller(derivatives=mode)
        g = np.array(default_gains("vdc").vector(ctrl.gain_names))
        init = initial_state_function(ctrl, "init")
        src = module_source({"step": ctrl.step, "init": init})
        ns: dict = {}
        exec(compile(src, "<printed vdc>", "exec"), ns)
        for _ in range(10):
            y0 = rng.normal(size=6) * [0.01, 0.02, 1e6, 50, 5, 1e3]
            r0 = rng.normal(size=6) * [0.01, 0.1, 1, 10, 100, 1e3]
            c0 = np.asarray(ctrl.initial_state(q, g, y0, r0)).ravel()
            (c0_py,) = ns["init"](y0.tolist(), r0.tolist(), g.tolist(), q.tolist())
            assert np.array_equal(np.array(c0_py), c0)
            c = c0 + rng.normal(size=c0.size) * np.abs(c0) * 0.1
            want = [np.asarray(o).ravel() for o in ctrl.step(c, y0, r0, g, q)]
            got = ns["step"](c.tolist(), y0.tolist(), r0.tolist(), g.tolist(), q.tolist())
            for w, o in zip(want, got, strict=True):
                assert np.array_equal(np.array(o), w)


def test_unsupported_op_and_mx_are_refused_by_name():
    f = ca.Function("f", [x], [ca.erfinv(x)])
    with pytest.raises(ExportError, match="OP_ERFINV"):
        function_source(f)
    m = ca.MX.sym("m")
    with pytest.raises(ExportError, match="SX"):
        function_source(ca.Function("h", [m], [2 * m]))

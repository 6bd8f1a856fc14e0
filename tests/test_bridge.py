"""The SymPy -> CasADi bridge evaluates every construct the model uses as SymPy does."""

import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from eha_design.plant import model as m
from eha_design.numeric.bridge import casadi_function
from eha_design.numeric.functions import plant_function
from eha_design.plant.params import builtin_plant

a, b = sp.symbols("a b", real=True)
EXPRS = [
    sp.Piecewise((a - 1, a >= 1), (a + 2, a <= -2), (0, True)),
    sp.Min(sp.Max(a, -b), b), sp.Abs(a) * sp.tanh(a / 3) + sp.exp(-sp.Abs(b)),
    a**3 / (1 + b**2) + sp.sqrt(1 + a**2) + sp.pi * a**-2,
    sp.sign(a) * sp.cos(b) + sp.sin(a) * sp.log(1 + b**2),
]


@settings(max_examples=200, deadline=None)
@given(x=st.floats(-5, 5).filter(lambda v: abs(v) > 1e-3), y=st.floats(-5, 5))
def test_constructs(x, y):
    f = casadi_function("f", [("z", [a, b])], [("o", EXPRS)])
    got = np.asarray(f([x, y])).ravel()
    want = [float(e.subs({a: x, b: y})) for e in EXPRS]
    np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_unknown_symbol_fails_loudly():
    with pytest.raises(KeyError, match="b"):
        casadi_function("f", [("z", [a])], [("o", [a + b])])


def test_plant_function_equals_symbolic_model():
    rng = np.random.default_rng(1)
    p = builtin_plant()
    rhs = m.plant_rhs().subs({m.P[k]: v for k, v in p.as_dict().items()})
    f = plant_function()
    for _ in range(20):
        x = rng.normal(size=5) * [0.01, 0.05, 1e6, 100, 10]
        u = rng.uniform(-300, 300)
        F = rng.normal() * 1e3
        want = np.array(rhs.subs(dict(zip(m.STATE, x)) | {m.u_e: u, m.F_e: F}), dtype=float).ravel()
        got = np.asarray(f(x, u, F, p.as_vector())).ravel()
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-9)

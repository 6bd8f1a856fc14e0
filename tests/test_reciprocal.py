"""Shared reciprocals (eha_design.numeric.reciprocal): fewer divisions, the same values to
rounding, correct derivatives; the simulation's plant step runs so."""

import casadi as ca
import numpy as np
import pytest

from eha_design.numeric.functions import plant_function, rk4_step
from eha_design.numeric.reciprocal import share_reciprocals
from eha_design.plant.params import builtin_plant
from eha_design.sim.simulation import plant_sample_function


def _divisions(f: ca.Function) -> int:
    return sum(f.instruction_id(k) == ca.OP_DIV for k in range(f.n_instructions()))


def _example() -> ca.Function:
    x, d, e = ca.SX.sym("x"), ca.SX.sym("d"), ca.SX.sym("e")
    # (each quotient its own output: the rewrite's rounding is per quotient, ~1 ulp of it)
    out = ca.vertcat(x / d, ca.sin(x) / d, (x * x) / d, x / e, x / 2, x / 3)
    return ca.Function("ex", [x, d, e], [out], ["x", "d", "e"], ["out"])


def test_repeated_denominator_is_inverted_once():
    f = _example()
    g = share_reciprocals(f)
    # x/d three times -> one 1/d; x/e once stays a division; x/2 stays (exact); x/3 -> x*(1/3)
    assert _divisions(f) == 6
    assert _divisions(g) == 2  # x/e and x/2 (1/d is an inversion)
    assert sum(g.instruction_id(k) == ca.OP_INV for k in range(g.n_instructions())) == 1
    assert g.name_in() == f.name_in() and g.name_out() == f.name_out()
    rng = np.random.default_rng(1)
    for _ in range(200):
        a = rng.normal(size=3) * 10.0 ** rng.integers(-3, 4, size=3)
        fa, ga = np.asarray(f(*a)).ravel(), np.asarray(g(*a)).ravel()
        np.testing.assert_allclose(ga, fa, rtol=4.5e-16, atol=0)  # two roundings against one: within 2 ulp
    # the power-of-two division and the one left a division are the same bits
    out = np.asarray(g(1.7, 3.0, 5.0)).ravel()
    assert out[4] == 1.7 / 2 and out[3] == 1.7 / 5.0


def test_derivatives_are_the_originals():
    f = _example()
    g = share_reciprocals(f)
    args = f.sx_in()
    jf = ca.Function("jf", args, [ca.jacobian(f(*args), ca.vertcat(*args))])
    jg = ca.Function("jg", args, [ca.jacobian(g(*args), ca.vertcat(*args))])
    for a in ([0.3, 2.0, -4.0], [-1.5, -0.02, 7.0]):
        np.testing.assert_allclose(np.asarray(jg(*a)), np.asarray(jf(*a)), rtol=1e-14, atol=1e-300)


def test_not_sx_is_refused():
    x = ca.MX.sym("x")
    with pytest.raises(TypeError, match="only an SX function"):
        share_reciprocals(ca.Function("m", [x], [x / 3]))


def test_plant_step_shares_its_reciprocals_and_keeps_its_states():
    """The simulation's plant step: one division a sample left, and over an open-loop run
    the same states as the plain RK4 to ~1e-14 of their range."""
    plain = rk4_step(plant_function(False), 1e-4, 10)
    shared = plant_sample_function(1e-4, 10)
    assert _divisions(plain) > 100
    assert _divisions(shared) <= 1
    p = np.asarray(builtin_plant().as_vector(), float)
    xa = xb = np.zeros(5)
    A, B = [], []
    for k in range(600):
        u = 150.0 * np.sin(2 * np.pi * 20 * k * 1e-4)
        xa = np.asarray(plain(xa, u, 0.0, p)).ravel()
        xb = np.asarray(shared(xb, u, 0.0, p)).ravel()
        A.append(xa)
        B.append(xb)
    A, B = np.array(A), np.array(B)
    span = np.ptp(A, axis=0)
    assert np.all(span > 0)  # every state moved, so the comparison is not vacuous
    assert np.max(np.abs(A - B) / span) < 1e-12

"""The VDC engine: design files, automatic regressors, control laws, the P-function."""

import tomllib
from importlib import resources

import numpy as np
import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.integrate import solve_ivp

from eha_design import DesignError
from eha_design.plant import model
from eha_design.vdc import pfunction
from eha_design.vdc.design import derive, load_design, parse_design


def _default_data():
    return tomllib.loads(resources.files("eha_design").joinpath("data", "design_eha5.toml").read_text())


DERIV = derive(load_design())
RATE = dict(zip(model.STATE, model.state_derivative(model.u_e)))


@settings(max_examples=60, deadline=None)
@given(data=st.data())
def test_regressor_reproduces_the_model_terms(data):
    """Y theta + known equals the model's terms for random parameter values and signals.

    The model side is built from the plant model's balances (inertia * rate of the flow),
    not from the design file, so a design that misstates a balance fails here.
    """
    law = DERIV.laws[data.draw(st.integers(0, len(DERIV.laws) - 1))]
    s = law.subsystem
    model_side = s.inertia * s.d_required - (s.inertia * RATE[s.flow] - s.input)
    expr = sp.expand(law.regressor.reproduce() - model_side)
    vals = {}
    for sym in sorted(expr.free_symbols | model_side.free_symbols, key=str):
        lo, hi = (0.05, 20.0) if sym.is_positive else (-20.0, 20.0)
        vals[sym] = data.draw(st.floats(lo, hi, allow_nan=False, allow_infinity=False))
    scale = 1.0 + abs(float(model_side.subs(vals)))
    assert abs(float(expr.subs(vals))) <= 1e-12 * scale


def test_friction_parameters_are_real_parameters():
    theta = DERIV.laws[0].regressor.theta
    assert model.F_c in theta and model.K_vis in theta and (model.F_s - model.F_c) in theta
    assert all(not t.is_number for law in DERIV.laws for t in law.regressor.theta)


def test_pump_torque_enters_through_V_p():
    law = DERIV.laws[2]
    assert model.V_p in law.regressor.theta
    assert law.regressor.Y[law.regressor.theta.index(model.V_p)] == model.P_e


def test_required_values_chain():
    req = DERIV.required_values()
    names = [str(k) for k in req]
    assert names == ["v_er", "P_ed", "w_ed", "i_ed", "u_ed"]
    # u_ed depends on di_ed and w_ed; w_ed on dP_ed: each level uses only the levels above.
    assert sp.Symbol("di_ed", real=True) in req[sp.Symbol("u_ed", real=True)].free_symbols
    assert sp.Symbol("dw_ed", real=True) not in req[sp.Symbol("w_ed", real=True)].free_symbols


@pytest.mark.parametrize(
    "mutate, needle",
    [
        (lambda d: d["subsystem"][0]["parameters"][0].update(bounds=[50.0, 10.0]), "a < b"),
        (lambda d: d["subsystem"][0]["parameters"][0].update(bounds=[1.0, 1.0]), "a < b"),
        (lambda d: d["subsystem"][0]["parameters"][1].update(k=-1.0), "update gain k = -1.0 must be positive"),
        (lambda d: d["subsystem"][0]["parameters"][1].update(c=0.0), "correction gain c = 0.0 must be positive"),
        (lambda d: d["subsystem"][1].update(dynamics="V_p*w_e - C_x*P_e"), "unknown symbol 'C_x'"),
        (lambda d: d["subsystem"][1].update(dynamics="V_p*w_e - (C_el*P_e"), "cannot parse"),
        # A gain term is any expression of gain symbols ("-k2" parses; its sign is the proof's
        # to judge, tests/test_verification_mutations.py), but nothing else.
        (lambda d: d["subsystem"][1].update(local_gain="k2*P_e"), "local_gain = 'k2*P_e' must be an expression"),
        (lambda d: d["subsystem"][1].update(local_gain="0"), "local_gain = '0' must contain a gain symbol"),
        (lambda d: d["subsystem"][2].update(stabilizing_gain="k5 + x"), "stabilizing_gain = 'k5 + x' must be"),
        (lambda d: d["subsystem"][1].update(known=["A_e", "colour"]), "known = ['A_e', 'colour'] must list"),
        (lambda d: d["subsystem"][0]["parameters"][0].update(bounds=[100.0, 10.0]),
         "parameter 1 (m_e): bounds = [100.0, 10.0]: need [a, b] with a < b"),
        (lambda d: d["required_velocity"].update(definition="dx_ed + lambda*(x_ed - x_e) + 0*9**9**9"),
         "required_velocity.definition = 'dx_ed + lambda*(x_ed - x_e) + 0*9**9**9': exponents must be"),
        (lambda d: d["subsystem"][1].update(dynamics="V_p*w_e" + " + C_el*P_e" * 300), "longer than"),
        (lambda d: d["subsystem"][1].update(dynamics="(" * 40 + "P_e" + ")" * 40), "nested deeper than"),
        (lambda d: d["subsystem"][1].update(dynamics="V_p*w_e + 10**40*P_e"), "exponents must be"),
        (lambda d: d["subsystem"][1].update(dynamics="V_p*w_e + 1" + "0" * 40 + "*P_e"), "integer literal"),
        (lambda d: d["subsystem"][1].update(dynamics="V_p*w_e + [P_e][0]"), "is not allowed in an expression"),
        (lambda d: d["subsystem"][1].update(dynamics="V_p*w_e + P_e.subs(P_e, 1)"), "only calls of"),
        (lambda d: d["subsystem"][2].update(colour="red"), "unknown key 'colour'"),
        (lambda d: d.update(extra=1), "unknown key 'extra'"),
        (lambda d: d["subsystem"][1].update(input="V_p*w_e*w_e"), "must be a coefficient times"),
        (lambda d: d["required_velocity"].update(definition="dx_ed + lambda*(x_ed - x_e) + v_e"),
         "depends on the state v_e"),
        (lambda d: d["subsystem"][3]["parameters"][0].update(theta="L_e*i_e"), "expression of plant parameters"),
    ],
)
def test_bad_designs_are_input_errors(mutate, needle):
    data = _default_data()
    mutate(data)
    with pytest.raises(DesignError) as exc:
        parse_design(data, "bad.toml")
    assert needle in str(exc.value) and "bad.toml" in str(exc.value)


def test_nonlinear_parameter_is_rejected():
    data = _default_data()
    data["subsystem"][0]["parameters"][4].update(theta="alpha")  # appears inside exp(-|v|/alpha)
    with pytest.raises(DesignError, match="not linear"):
        derive(parse_design(data, "bad.toml"))


def test_unparseable_file(tmp_path):
    f = tmp_path / "d.toml"
    f.write_text("name = \n")
    with pytest.raises(DesignError, match="not valid TOML"):
        load_design(f)


# --- the P-function (Definition 1) ---------------------------------------------------------
P, s_, k_, a_, b_, c_ = sp.symbols("P s k a b c", real=True)
_rate = sp.lambdify((P, s_, k_, a_, b_, c_), pfunction.rate(P, s_, k_, a_, b_, c_))


@settings(max_examples=40, deadline=None)
@given(S=st.floats(0.1, 10), c=st.floats(0.5, 20), k=st.floats(0.5, 50),
       f=st.floats(0.5, 20), P0=st.floats(-1, 2), seed=st.integers(0, 1000))
def test_projection_keeps_estimate_within_bounds_plus_margin(S, c, k, f, P0, seed):
    """With |s| <= S the estimate stays within [a - S/c, b + S/c] (up to where it started)."""
    a, b = 0.0, 1.0
    ph = np.random.default_rng(seed).uniform(0, 2 * np.pi)
    sol = solve_ivp(lambda t, y: [_rate(y[0], S * np.sin(f * t + ph), k, a, b, c)], (0, 5), [P0],
                    max_step=0.01, rtol=1e-8, atol=1e-10)
    margin = S / c
    lo = min(a - margin, P0) - 1e-6
    hi = max(b + margin, P0) + 1e-6
    assert lo <= sol.y[0].min() and sol.y[0].max() <= hi


def test_projection_pulls_back_when_outside():
    # s = 0: outside the bounds the estimate decays to the bound, inside it stays.
    assert _rate(1.5, 0.0, 2.0, 0.0, 1.0, 3.0) == pytest.approx(2.0 * 3.0 * (1.0 - 1.5))
    assert _rate(-0.5, 0.0, 2.0, 0.0, 1.0, 3.0) == pytest.approx(2.0 * 3.0 * 0.5)
    assert _rate(0.5, 0.7, 2.0, 0.0, 1.0, 3.0) == pytest.approx(1.4)

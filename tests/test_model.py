"""The symbolic plant: energy balance proven exactly, friction dissipative, dead zone."""

import math

import pytest
import sympy as sp
from hypothesis import given, settings
from hypothesis import strategies as st

from eha_design.plant import model as m

u = sp.Symbol("u", real=True)


def energy_residual(bals):
    """d/dt(stored energy) along the balances minus the supply/dissipation rate (K_m = K_e)."""
    H = m.stored_energy()
    rates = {b.flow: b.rhs / b.inertia for b in bals}
    dH = sum(sp.diff(H, s) * rates[s] for s in (m.v_e, m.P_e, m.w_e, m.i_e))
    supply = (
        u * m.i_e - m.R_e * m.i_e**2 - m.B_m * m.w_e**2 - m.C_el * m.P_e**2
        - m.B_e * m.v_e**2 - m.F_e * m.v_e - m.friction(m.v_e) * m.v_e
    )
    return sp.simplify(sp.expand((dH - supply).subs(m.K_m, m.K_e)))


def test_energy_balance_holds_exactly():
    assert energy_residual(m.balances(u)) == 0


def test_energy_balance_needs_Km_equal_Ke():
    H = m.stored_energy()
    rates = {b.flow: b.rhs / b.inertia for b in m.balances(u)}
    dH = sum(sp.diff(H, s) * rates[s] for s in (m.v_e, m.P_e, m.w_e, m.i_e))
    supply = (u * m.i_e - m.R_e * m.i_e**2 - m.B_m * m.w_e**2 - m.C_el * m.P_e**2
              - m.B_e * m.v_e**2 - m.F_e * m.v_e - m.friction(m.v_e) * m.v_e)
    assert sp.simplify(dH - supply - (m.K_m - m.K_e) * m.i_e * m.w_e) == 0


def _sign_mutations():
    bals = m.balances(u)
    for k, b in enumerate(bals):
        for term in sp.Add.make_args(sp.expand(b.rhs)):
            yield pytest.param(k, term, id=f"{b.name}:{term}")


@pytest.mark.parametrize("k,term", list(_sign_mutations()))
def test_any_sign_error_breaks_the_energy_identity(k, term):
    """The identity is strong enough: flipping the sign of any term of eq. (1) breaks it."""
    bals = list(m.balances(u))
    b = bals[k]
    bals[k] = m.Balance(b.name, b.flow, b.inertia, sp.expand(b.rhs) - 2 * term)
    assert energy_residual(bals) != 0


@settings(max_examples=300, deadline=None)
@given(
    v=st.floats(-10, 10, allow_nan=False),
    Fc=st.floats(0, 1e4), Fs=st.floats(0, 1e4), Kv=st.floats(0, 1e4),
    al=st.floats(1e-4, 1), be=st.floats(1e-5, 1),
)
def test_friction_dissipates(v, Fc, Fs, Kv, al, be):
    Ff = m.friction(m.v_e).subs({m.F_c: Fc, m.F_s: Fs, m.K_vis: Kv, m.alpha: al, m.beta: be, m.v_e: v})
    assert float(Ff) * v >= 0.0


def test_dead_zone_cases():
    vals = {m.m_p: 1.2, m.m_n: 0.8, m.b_p: 0.5, m.b_n: -0.3}
    dz = lambda x: float(m.dead_zone(sp.Float(x)).subs(vals))  # noqa: E731
    assert dz(0.0) == 0.0 and dz(0.49) == 0.0 and dz(-0.29) == 0.0  # the middle case
    assert math.isclose(dz(2.5), 1.2 * 2.0)
    assert math.isclose(dz(-1.3), 0.8 * -1.0)
    assert abs(dz(0.5)) < 1e-12 and abs(dz(-0.3)) < 1e-12  # continuous at the break points


def test_saturation_clips():
    s = lambda x: float(m.saturation(sp.Float(x)).subs(m.u_max, 270))  # noqa: E731
    assert s(300) == 270 and s(-1000) == -270 and s(12.5) == 12.5

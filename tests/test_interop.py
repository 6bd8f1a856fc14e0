"""python-control interop: the plant and controllers as control systems (eha_design.analysis.interop).

Each numerical test has an independent reference: the toolkit's own simulation engine
for the closed loop, SciPy's LSODA on the continuous system against the RK4 engine for
the plant, central finite differences for the Jacobian, the loop's own frequency
response for the margins.
"""

from __future__ import annotations

import math

import control
import numpy as np
import pytest
from matplotlib.figure import Figure

from eha_design import builtin_plant
from eha_design.sim.cases import get_case
from eha_design.controllers import get_controller, starting_gains
from eha_design.errors import ControllerError, GainsError
from eha_design.analysis.interop import (
    NOMINAL_PREFIX,
    closed_loop_system,
    controller_system,
    linearize,
    loop_analysis,
    plant_system,
    sampled_plant_system,
)
from eha_design.plant.model import STATE_NAMES
from eha_design.numeric.functions import plant_function
from eha_design.plant.params import PARAMETER_NAMES
from eha_design.sim.simulation import simulate_closed_loop, simulate_open_loop


@pytest.fixture(scope="module")
def plant():
    return builtin_plant()


def test_plant_system_signals_and_params(plant):
    sys = plant_system(plant)
    assert isinstance(sys, control.NonlinearIOSystem)
    assert sys.isctime(strict=True)  # continuous time
    assert sys.state_labels == list(STATE_NAMES) == sys.output_labels
    assert sys.input_labels == ["u_e", "F_e"]
    assert set(sys.params) == set(PARAMETER_NAMES)
    assert sys.params["A_e"] == plant.A_e
    x, u = np.array([1e-3, 0.1, 2e5, 500.0, 30.0]), np.array([135.0, 1e3])
    expect = np.asarray(plant_function()(x, u[0], u[1], plant.as_vector())).reshape(-1)
    np.testing.assert_array_equal(sys.dynamics(0.0, x, u), expect)
    # A parameter passed at call time reaches the generated plant.
    changed = np.asarray(plant_function()(x, u[0], u[1], plant.replace(m_e=2 * plant.m_e).as_vector())).reshape(-1)
    np.testing.assert_array_equal(sys.dynamics(0.0, x, u, params={"m_e": 2 * plant.m_e}), changed)


def test_continuous_plant_matches_the_sampled_engine(plant):
    # 20 V open loop for 50 ms: LSODA at tight tolerance on the continuous system against the
    # RK4 engine (h = 1e-5 s). The engine matches a tight implicit reference to < 1e-4 relative
    # (tests/test_simulation.py); measured here ~7e-6 of each state's range.
    tr = simulate_open_loop(plant, 20.0, 0.05)
    resp = control.input_output_response(
        plant_system(plant), tr.t, [np.full_like(tr.t, 20.0), np.zeros_like(tr.t)], np.zeros(5),
        solve_ivp_method="LSODA", solve_ivp_kwargs={"rtol": 1e-8, "atol": 1e-12})
    scale = np.abs(tr.x).max(axis=0)
    assert np.all(scale > 0)
    rel = np.abs(resp.outputs.T - tr.x).max(axis=0) / scale
    assert rel.max() < 1e-4, rel


def test_mixed_timebases_are_why_the_loop_is_discrete(plant):
    # The documented reason for sampled_plant_system: python-control rejects a continuous
    # plant interconnected with a discrete controller.
    with pytest.raises(ValueError, match="timebase"):
        control.interconnect([plant_system(plant), controller_system("pid")],
                             inplist=["F_e"], outlist=["x_e"])


def test_controller_system_signals_and_params(plant):
    pid = get_controller("pid")
    csys = controller_system(pid, None, plant)
    # discrete, at the controller's sample period: python-control joins it to the plant
    # sampled at that period and refuses the plant sampled at another (mixed timebases)
    assert csys.isdtime(strict=True)
    control.interconnect([sampled_plant_system(plant, Ts=pid.Ts), csys], inplist=["F_e"], outlist=["x_e"],
                         check_unused=False)
    with pytest.raises(ValueError, match="timebase"):
        control.interconnect([sampled_plant_system(plant, Ts=2 * pid.Ts), csys], inplist=["F_e"],
                             outlist=["x_e"], check_unused=False)
    assert csys.input_labels == ["x_e", "v_e", "P_e", "w_e", "i_e", "F_e",
                                 "x_ed", "dx_ed", "ddx_ed", "d3x_ed", "d4x_ed", "d5x_ed"]
    assert csys.output_labels == ["u_e"]
    assert csys.state_labels == list(pid.state_names)
    gains = starting_gains("pid", plant)
    assert [csys.params[n] for n in pid.gain_names] == gains.vector(pid.gain_names)
    assert csys.params[NOMINAL_PREFIX + "A_e"] == plant.A_e
    assert not set(csys.params) & set(PARAMETER_NAMES)  # no clash with the plant's keys
    # output and update are the step's u and c_next
    c = np.array([1e-3, 2.0, -3.0])
    y = np.array([1e-3, 0.05, 1e5, 300.0, 10.0, 0.0])
    r = np.array([2e-3, 0.1, 0.0, 0.0, 0.0, 0.0])
    u, c_next, _ = pid.step(c, y, r, gains.vector(pid.gain_names), plant.as_vector())
    uin = np.concatenate([y, r])
    assert csys.output(0.0, c, uin)[0] == float(u)
    np.testing.assert_array_equal(csys.dynamics(0.0, c, uin), np.asarray(c_next).reshape(-1))


def test_controller_system_rejects_bad_gains():
    with pytest.raises(GainsError, match="expected 6"):
        controller_system("pid", [1.0, 2.0])
    with pytest.raises(GainsError, match="Kq is not a gain"):
        controller_system("pid", {"Kq": 1.0})
    with pytest.raises(ControllerError):
        controller_system("no-such-controller")


@pytest.mark.parametrize("name", ["pid", "vdc"])
def test_interconnected_loop_reproduces_simulate_closed_loop(plant, name):
    # control.input_output_response on plant (sampled) + controller against the toolkit's
    # engine, Case 1 for 50 ms (500 samples): the same CasADi functions are evaluated in the
    # same order, so the trajectories agree to rounding. Measured: identical (difference 0);
    # the tolerance, 1e-9 of each signal's range, allows a different evaluation order.
    case = get_case(1).truncated(0.05)
    loop = closed_loop_system(name, plant)
    # discrete (its sample period is the case's: python-control refuses time steps T other
    # than the system's sampling time, and the response below steps at case.Ts)
    assert loop.system.isdtime(strict=True)
    assert loop.system.input_labels == ["F_e", "x_ed", "dx_ed", "ddx_ed", "d3x_ed", "d4x_ed", "d5x_ed"]
    assert loop.system.output_labels == [*STATE_NAMES, "u_e"]
    T, U = loop.inputs(case)
    resp = control.input_output_response(loop.system, T, U, loop.initial_state(case))
    ref = simulate_closed_loop(get_controller(name), plant, case, starting_gains(name, plant))
    assert ref.status == "ok"
    y = resp.outputs
    scale = np.abs(ref.x).max(axis=0)
    assert np.all(np.abs(y[:5].T - ref.x) <= 1e-9 * scale), np.abs(y[:5].T - ref.x).max(axis=0)
    assert np.all(np.abs(y[5] - ref.u) <= 1e-9 * np.abs(ref.u).max())
    # and the loop did something: the piston follows the 20 mm sine's start
    assert abs(y[0, -1]) > 1e-3


def test_loop_params_reach_the_plant(plant):
    # The true plant is the loop's plant params: a heavier load changes the trajectory the
    # same way in both engines (Case 1, 20 ms, load mass x 2).
    case = get_case(1).truncated(0.02)
    loop = closed_loop_system("pid", plant)
    T, U = loop.inputs(case)
    heavy = plant.replace(m_e=2 * plant.m_e)
    resp = control.input_output_response(loop.system, T, U, loop.initial_state(case),
                                         params={"m_e": heavy.m_e})
    ref = simulate_closed_loop(get_controller("pid"), heavy, case, starting_gains("pid", plant),
                               plant_nominal=plant)
    base = simulate_closed_loop(get_controller("pid"), plant, case, starting_gains("pid", plant))
    scale = np.abs(ref.x).max(axis=0)
    assert np.all(np.abs(resp.outputs[:5].T - ref.x) <= 1e-9 * scale)
    assert np.abs(base.x[:, 0] - ref.x[:, 0]).max() > 1e-7  # the change is visible


def test_sampled_plant_validates():
    with pytest.raises(ControllerError, match="Ts"):
        sampled_plant_system(Ts=-1.0)
    with pytest.raises(ControllerError, match="n_sub"):
        sampled_plant_system(n_sub=0)


def test_linearization_is_the_exact_jacobian(plant):
    # Independent check: central differences, h = 1e-6 max(1, |z|). Their truncation error
    # (h^2 f'''/6) and rounding (eps |f| / h) stay below 1e-6 of each row's largest entry at
    # this operating point (piston sliding at 0.1 m/s, beyond the dead zone); measured: the
    # largest relative entry error is ~6e-8.
    x0 = np.array([1e-3, 0.1, 2e5, 500.0, 30.0])
    u0, F0 = 135.0, 1e3
    ss = linearize(plant, x0, u0, F0)
    assert isinstance(ss, control.StateSpace) and ss.isctime(strict=True)  # a continuous model (dt 0), not sampled
    assert ss.input_labels == ["u_e", "F_e"] and ss.state_labels == list(STATE_NAMES)
    np.testing.assert_array_equal(ss.C, np.eye(5))
    np.testing.assert_array_equal(ss.D, np.zeros((5, 2)))
    f = plant_function()
    p = plant.as_vector()
    z0 = np.concatenate([x0, [u0, F0]])

    def rhs(z):
        return np.asarray(f(z[:5], z[5], z[6], p)).reshape(-1)

    J = np.zeros((5, 7))
    for k in range(7):
        h = 1e-6 * max(1.0, abs(z0[k]))
        zp, zm = z0.copy(), z0.copy()
        zp[k] += h
        zm[k] -= h
        J[:, k] = (rhs(zp) - rhs(zm)) / (2 * h)
    AB = np.hstack([np.asarray(ss.A), np.asarray(ss.B)])
    row_scale = np.abs(J).max(axis=1, keepdims=True)
    assert np.all(np.abs(AB - J) <= 1e-6 * row_scale), np.abs(AB - J) / row_scale
    # the structure the physics dictates: dx_e/dt = v_e, the voltage drives only the current
    assert ss.A[0, 1] == 1.0 and np.count_nonzero(ss.B[:, 0]) == 1 and ss.B[4, 0] > 0


def test_linearization_in_the_dead_zone_has_no_input(plant):
    ss = linearize(plant, u0=0.5 * (plant.b_n + plant.b_p))
    assert np.all(np.asarray(ss.B)[:, 0] == 0.0)


def test_pid_loop_analysis_gives_finite_consistent_margins(plant):
    la = loop_analysis("pid", plant)
    assert isinstance(la.figure, Figure) and len(la.figure.axes) == 2
    gm, pm = la.gain_margin, la.phase_margin
    # Measured on li2018 with the shipped PID gains: GM 0.090 (-20.9 dB: a lower gain margin,
    # the nested integrators make the loop conditionally stable) and PM 62.6 deg at ~3 krad/s.
    assert math.isfinite(gm) and math.isfinite(pm)
    assert 0 < pm < 180
    # The linearised closed loop is stable, as a positive phase margin says.
    Lsys = la.loop
    A_cl = np.asarray(Lsys.A) - np.asarray(Lsys.B) @ np.asarray(Lsys.C)
    assert np.abs(np.linalg.eigvals(A_cl)).max() < 1.0
    # Independent of control.margin: at the plotted phase crossover nearest in gain, 1/|L|
    # equals the gain margin (within the plot grid's resolution, 2 %).
    H = la.response
    ang = np.degrees(np.angle(H))  # wrapped to (-180, 180]: a -180 crossing is a jump across +-180
    k = np.nonzero((np.abs(ang[:-1]) > 150.0) & (np.sign(ang[:-1]) != np.sign(ang[1:])))[0]
    assert k.size > 0
    assert np.min(np.abs(np.log(1.0 / np.abs(H[k]) / gm))) < 0.02
    # and at the gain crossover the phase is -180 + PM (within 2 deg)
    j = np.nonzero(np.diff(np.sign(np.abs(H) - 1.0)) != 0)[0]
    assert j.size > 0
    assert np.min(np.abs(ang[j] + 180.0 - pm)) < 2.0

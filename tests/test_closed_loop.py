"""Closed-loop engine and baseline controllers.

Measured on the default plant with the default gains (see the report in the final
commit message): Case 1 RMS error 2.71 um (PID), 2.60 um (RSMC); the bounds below are
a few times that, so that a real regression fails and a platform's rounding does not.
"""

import json

import casadi as ca
import numpy as np
import pytest
from scipy.integrate import solve_ivp

import reference_plant
from eha_design import CaseError, GainsError, builtin_plant
from eha_design.sim.cases import get_case
from eha_design.controllers.base import SampledController
from eha_design.controllers import get_controller, pid, rsmc, starting_gains
from eha_design.controllers.open_loop import open_loop_controller
from eha_design.sim.metrics import compute_metrics
from eha_design.sim.simulation import closed_loop_function, simulate_closed_loop, simulate_open_loop

PLANT = builtin_plant()


def _run(name, case, **kw):
    return simulate_closed_loop(get_controller(name), PLANT, case, starting_gains(name, PLANT), **kw)


@pytest.mark.parametrize("name,bound", [("pid", 10e-6), ("rsmc", 10e-6)])
def test_baseline_tracks_case1_short(name, bound):
    """First 0.6 s of Case 1 (window 0.2-0.6 s): measured RMS 3.3 um (PID), 3.0 um (RSMC)."""
    case = get_case(1).truncated(0.6)
    m = compute_metrics(_run(name, case), case, name)
    assert not m.diverged
    assert 0 < m.rms_error_m < bound
    assert m.max_abs_error_m < 5 * bound
    assert m.peak_voltage_V <= PLANT.u_max and m.peak_current_A <= PLANT.i_max


@pytest.mark.parametrize("name", ["pid", "rsmc"])
def test_baselines_run_all_cases_within_limits(name):
    """Full cases 1-5: no divergence, limits held, RMS within a few times the measured values."""
    # measured RMS [um]: pid 2.7, 0.65, 20.6, 2.5, 5.5; rsmc 2.6, 0.22, 16.0, 1.7, 6.2
    bounds = {1: 15e-6, 2: 5e-6, 3: 80e-6, 4: 15e-6, 5: 30e-6}
    for n, bound in bounds.items():
        case = get_case(n)
        tr = _run(name, case)
        m = compute_metrics(tr, case, name)
        assert tr.status == "ok", (n, tr.message)
        assert m.rms_error_m < bound, (n, m.rms_error_m)
        assert m.peak_voltage_V <= PLANT.u_max + 1e-9, n
        assert m.peak_current_A <= PLANT.i_max, (n, m.peak_current_A)
        assert m.peak_pressure_Pa < PLANT.P_max, n


@pytest.mark.parametrize("name", ["pid", "rsmc"])
def test_engine_matches_independent_reference(name):
    """The engine against a plain Python loop: the controller stepped numerically, the
    hand-written NumPy plant integrated between samples by DOP853 at rtol 1e-10, the
    sample's voltage and load held. Case 3 (random load) checks that the true load
    reaches the plant and the measured one the controller. RK4 at h = 1e-5 s agrees to
    ~1e-5 relative (measured); 1e-4 is asserted."""
    case = get_case(3).truncated(0.05)
    ctrl, g = get_controller(name), np.array(starting_gains(name, PLANT).vector())
    tr = simulate_closed_loop(ctrl, PLANT, case, g)
    q = np.array(PLANT.as_vector())
    x = np.zeros(5)
    c = np.asarray(ctrl.initial_state(q, g, np.r_[x, case.F_load[0]], case.reference[0]), float)
    scale = np.array([PLANT.stroke, 0.1, PLANT.P_max / 10, 100.0, 10.0])
    X, U = [x], []
    for k in range(case.n_samples):
        u, c, _ = ctrl.step(c, np.r_[x, case.F_load[k]], case.reference[k], g, q)
        u, c = float(u), np.array(c).ravel()
        sol = solve_ivp(reference_plant.rhs, (0, case.Ts), x, method="DOP853", rtol=1e-10,
                        atol=1e-12 * scale, args=(u, PLANT, case.F_load[k]))
        x = sol.y[:, -1]
        X.append(x)
        U.append(u)
    X = np.array(X)
    rel = np.max(np.abs(tr.x - X), axis=0) / np.max(np.abs(X), axis=0)
    assert np.all(rel < 1e-4), rel
    assert np.max(np.abs(tr.u[:-1] - U)) < 1e-3  # [V]
    assert np.max(np.abs(X[:, 0])) > 1e-4  # the piston moved: a real comparison


def test_halving_the_integration_step():
    """Full Case 1 (2 s), PID: RMS with n_sub 10 vs 20 differs by 1.7e-6 relative (measured)."""
    case = get_case(1)
    rms = [compute_metrics(_run("pid", case, n_sub=n), case).rms_error_m for n in (10, 20)]
    assert abs(rms[0] / rms[1] - 1) < 0.01
    assert rms[0] > 1e-7  # a real error to compare


def test_unstable_gains_diverge_as_data():
    """Positive position feedback runs the piston away; the run is data, not an exception."""
    plant = PLANT.replace(stroke=0.005)  # 10 x stroke = 5 cm, reached within 0.5 s
    case = get_case(1).truncated(0.5)
    g = np.array(starting_gains("pid", PLANT).vector())
    g[0], g[1] = -g[0], -g[1]  # not a valid gains file (negative), but a valid experiment
    tr = simulate_closed_loop(get_controller("pid"), plant, case, g)
    assert tr.status == "diverged" and "10 x stroke" in tr.message
    m = compute_metrics(tr, case, "pid")
    assert m.diverged and m.rms_error_m is None and m.peak_current_A is None
    text = json.dumps(m.to_dict(), allow_nan=False)  # no NaN anywhere
    assert '"rms_error_m": null' in text and '"diverged": true' in text


def test_non_finite_controller_output_is_diverged():
    c, y, r, g, q = (ca.SX.sym(n, k) for n, k in (("c", 0), ("y", 6), ("r", 6), ("g", 1), ("q", 26)))
    u = ca.sqrt(-1 - y[0] ** 2) * g[0]  # NaN from the first sample on
    bad = SampledController("nan", ca.Function("s", [c, y, r, g, q], [u, c, ca.SX(0, 1)]), ("g0",), (), (),
                            lambda *a: np.zeros(0), 1e-4)
    tr = simulate_closed_loop(bad, PLANT, get_case(1).truncated(0.01), [1.0])
    assert tr.status == "diverged" and "not finite" in tr.message
    assert compute_metrics(tr, get_case(1).truncated(0.01)).max_abs_error_m is None


def test_case5_simulates_the_true_plant():
    """The open-loop 'controller' on Case 5 is the open-loop run of the modified plant."""
    case = get_case(5).truncated(0.2)
    tr = simulate_closed_loop(open_loop_controller(30.0), PLANT, case, [])
    ref = simulate_open_loop(case.true_plant(PLANT), 30.0, 0.2)
    np.testing.assert_allclose(tr.x, ref.x, rtol=1e-12, atol=1e-15)
    assert not np.allclose(tr.x, simulate_open_loop(PLANT, 30.0, 0.2).x, rtol=1e-3)


def test_input_errors():
    case = get_case(1).truncated(0.01)
    g = starting_gains("pid", PLANT)
    with pytest.raises(CaseError, match="Ts"):
        simulate_closed_loop(pid.pid_controller(Ts=2e-4), PLANT, case, g)
    with pytest.raises(GainsError, match="expected 6"):
        simulate_closed_loop(get_controller("pid"), PLANT, case, [1.0, 2.0])
    with pytest.raises(GainsError, match="'rsmc', not 'pid'"):
        simulate_closed_loop(get_controller("pid"), PLANT, case, starting_gains("rsmc", PLANT))


@pytest.mark.parametrize("name", ["vdc", "pid", "rsmc"])
@pytest.mark.parametrize("Ts", [0, -1e-4, float("nan"), float("inf"), "fast", True])
def test_a_bad_sample_period_is_refused_naming_the_controller(name, Ts):
    from eha_design.errors import ControllerError

    with pytest.raises(ControllerError, match=rf"^{name}: Ts = .* must be a positive sample period \[s\]$"):
        get_controller(name, Ts=Ts)


def test_gradient_through_the_loop_matches_finite_differences():
    """The tuner differentiates the mapaccum'ed loop; its AD gradient against central FD."""
    ctrl = get_controller("pid")
    case = get_case(1).truncated(0.03)
    N = case.n_samples
    F = closed_loop_function(ctrl, N)
    g = ca.MX.sym("g", 6)
    Z, _, _, _ = F(np.zeros(8), case.reference[:N].T, np.zeros((1, N)), np.zeros((1, N)), np.zeros((12, N)), g,
                PLANT.as_vector(), PLANT.as_vector())
    e = Z[0, :] - ca.DM(case.reference[1:, 0]).T
    J = ca.sumsqr(e) * 1e6
    f = ca.Function("f", [g], [J, ca.gradient(J, g)])
    g0 = np.array(starting_gains("pid", PLANT).vector())
    _, grad = f(g0)
    grad = np.array(grad).ravel()
    for k in (0, 2, 4):  # Kp_x, Kp_w, Kp_i
        h = 1e-4 * g0[k]
        gp, gm = g0.copy(), g0.copy()
        gp[k] += h
        gm[k] -= h
        fd = (float(f(gp)[0]) - float(f(gm)[0])) / (2 * h)
        assert grad[k] == pytest.approx(fd, rel=1e-3, abs=1e-12 * abs(float(f(g0)[0])))


def test_pid_design_margins_and_full_loop_stability():
    """The design's loops meet their margins, and the full sampled loop built from the
    controller's own CasADi Jacobian (not the design's hand-closed matrices) is stable."""
    import control

    from eha_design.numeric.functions import linearize_plant

    gains, report = pid.design_report(PLANT)
    assert [r["loop"] for r in report] == ["current", "speed", "position"]
    for r in report:
        assert r["pm_deg"] >= 45.0 and r["gm"] >= 2.0
    ctrl = get_controller("pid")
    c, y = ca.SX.sym("c", 3), ca.SX.sym("y", 6)
    g = [gains[n] for n in pid.GAIN_NAMES]
    u, cn, _ = ctrl.step(c, y, ca.DM.zeros(6), g, PLANT.as_vector())
    J = ca.Function("J", [c, y], [ca.jacobian(u, ca.vertcat(c, y)), ca.jacobian(cn, ca.vertcat(c, y))])
    Ju, Jc = (np.array(m) for m in J(np.zeros(3), np.zeros(6)))  # zero error: inside all limits
    A, B, _ = linearize_plant(PLANT, [0, 0.1, 0, 0, 0], 0.5 * PLANT.u_max)
    sysd = control.c2d(control.ss(A, B, np.eye(5), np.zeros((5, 1))), ctrl.Ts, "zoh")
    Ad, Bd = np.asarray(sysd.A), np.asarray(sysd.B)
    Acl = np.block([[Jc[:, :3], Jc[:, 3:8]], [Bd @ Ju[:, :3], Ad + Bd @ Ju[:, 3:8]]])
    assert np.max(np.abs(np.linalg.eigvals(Acl))) < 1.0


def test_rsmc_design_checks():
    gains, info = rsmc.design_report(PLANT)
    # The piston mode, from the parameters: the oil column's stiffness 4 E_e/V_e between the
    # load mass (A_e^2/m_e) and the motor rotor seen through the pump (V_p^2/J_m); the
    # design takes it from the eigenvalues of the linearised plant, which damping and the
    # armature circuit move from this undamped closed form by far less than 1e-3.
    p = PLANT
    omega_closed_form = np.sqrt(4 * p.E_e / p.V_e * (p.A_e**2 / p.m_e + p.V_p**2 / p.J_m))
    assert gains["omega_h"] == pytest.approx(omega_closed_form, rel=1e-3)
    assert info["rho_sliding"] < 1 and info["rho_stuck"] < 1
    assert info["rho_stribeck"] > 1  # the documented weakness, measured: keep it visible


def test_the_compiled_loop_is_the_virtual_machines_loop_to_the_bit():
    """simulate_closed_loop's default path (the step and its 100-sample chunk compiled into one
    library, the loop in C) gives the VM's numbers exactly, over several chunks and a padded tail."""
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.plant.params import builtin_plant
    from eha_design.sim.cases import get_case
    from eha_design.sim.simulation import simulate_closed_loop

    plant = builtin_plant()
    ctrl = get_controller("vdc", sensors="typical", derivatives="filter")
    gains = shipped_gains("vdc", plant)
    case = get_case(5).truncated(0.0355)  # 355 samples: 3 whole chunks and a padded one
    fast = simulate_closed_loop(ctrl, plant, case, gains, seed=3)
    vm = simulate_closed_loop(ctrl, plant, case, gains, seed=3, jit=False)
    assert fast.status == vm.status == "ok"
    assert np.array_equal(fast.x, vm.x) and np.array_equal(fast.u, vm.u)
    assert all(np.array_equal(fast.extra[k], vm.extra[k]) for k in vm.extra)
    assert np.array_equal(fast.readings, vm.readings)
    assert np.max(np.abs(fast.x[:, 0])) > 1e-4  # the piston moved: a real comparison

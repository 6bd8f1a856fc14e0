"""The plant's integrators between samples (eha_design.sim.simulation, issue 17).

RK4 (the default) and the linearly implicit Rosenbrock methods ROS2, ROS3, ROS3P: their
convergence order against a tight Radau reference, the closed loop's accuracy against an
independent reference (reference_loop: the hand-written plant by DOP853 at rtol 1e-10
between samples), the gradients the tuner takes through them, and the option's checks.

Measured (tests/measure_integrators.py, ideal sensors, Cases 1-5 on li2018 and 1, 2, 4 on
the small EHA): RK4 x 10 and x 5 meet the targets (metrics within 0.1 %, states within
1e-4 of their range); no Rosenbrock method does at 1 or 2 steps per sample - the lightly
damped 553 Hz piston mode (omega Ts = 0.35) and the friction's slope, which changes
thirty-fold within a few mm/s, are accuracy limits, not stability limits - so the
accuracy test expects ROS3 x 2 to miss (strict xfail: it fails the day it passes).
"""

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from eha_design import CaseError, builtin_plant
from eha_design.cli import main
from eha_design.cli.common import controller_and_gains
from eha_design.controllers import get_controller, starting_gains
from eha_design.numeric.functions import plant_function
from eha_design.sim.cases import get_case
from eha_design.sim.metrics import compute_metrics
from eha_design.sim.simulation import (
    INTEGRATORS,
    closed_loop_function,
    plant_sample_function,
    simulate_closed_loop,
    simulate_open_loop,
)

PLANT = builtin_plant()
SCALE = np.array([PLANT.stroke, 0.1, PLANT.P_max / 10, 100.0, 10.0])


# --- (a) convergence order ------------------------------------------------------------------
#: Steps per 2 ms in the asymptotic range of each method (ROS2's error constant, with
#: gamma = 1.71, is large: its order shows from ~8 us steps on).
STEPS = {"rk4": (16, 32, 64, 128), "ros3": (16, 32, 64, 128), "ros3p": (16, 32, 64, 128),
         "ros2": (128, 256, 512)}
T_ORDER, V_ORDER = 2e-3, 100.0


@pytest.fixture(scope="module")
def moving_start():
    """A start in steady motion (0.05 s after a 100 V step) and the exact plant's state
    ``T_ORDER`` later by Radau at rtol 1e-12 (tighter than 1e-10: the finest RK4 error is
    8e-9 of scale), evaluated from the CasADi plant function. The piston does not reverse
    (``v`` stays above 6 Stribeck velocities), so the ``|v|`` kink is not crossed."""
    x0 = simulate_open_loop(PLANT, V_ORDER, 0.05).x[-1]
    f, pv = plant_function(False), np.array(PLANT.as_vector())
    sol = solve_ivp(lambda t, s: np.asarray(f(s, V_ORDER, 0.0, pv)).ravel(), (0, T_ORDER), x0,
                    method="Radau", rtol=1e-12, atol=1e-15 * SCALE, dense_output=True)
    assert sol.status == 0
    assert np.min(sol.sol(np.linspace(0, T_ORDER, 400))[1]) > 6 * PLANT.alpha
    return x0, sol.y[:, -1]


@pytest.mark.parametrize("integrator", sorted(INTEGRATORS))
def test_convergence_order(integrator, moving_start):
    """The error at ``T_ORDER`` falls at the method's order as the step halves (the
    slope of log error over log step, fitted, within 0.3 of the nominal order)."""
    x0, ref = moving_start
    pv = np.array(PLANT.as_vector())
    steps = STEPS[integrator]
    err = []
    for n in steps:  # n steps: n/8 samples of 8 sub-steps (the graph of 8 steps, accumulated)
        run = plant_sample_function(T_ORDER * 8 / n, 8, False, integrator).mapaccum(n // 8)
        X = run(x0, np.full((1, n // 8), V_ORDER), np.zeros((1, n // 8)), pv)
        err.append(np.max(np.abs(np.asarray(X)[:, -1] - ref) / SCALE))
    err = np.array(err)
    assert err[-1] > 1e-12  # far above the reference's own error: the slope is the method's
    slope = np.polyfit(np.log(T_ORDER / np.array(steps)), np.log(err), 1)[0]
    assert abs(slope - INTEGRATORS[integrator]) <= 0.3, (slope, err)


def test_jacobian_is_finite_and_continuous_at_rest():
    """Rosenbrock needs ``J = df/dx``: at ``v = 0`` the exact plant's friction slope is
    ``F_s/beta`` (``|v|``'s derivative there multiplies ``tanh(0) = 0``), and ``J`` is
    continuous across the kink (the friction is C1; its second derivative jumps)."""
    import casadi as ca

    f, pv = plant_function(False), np.array(PLANT.as_vector())
    x = ca.SX.sym("x", 5)
    J = ca.Function("J", [x], [ca.jacobian(f(x, 20.0, 0.0, pv), x)])
    at = {v: np.array(J([0, v, 0, 0, 0])) for v in (-1e-9, 0.0, 1e-9)}
    assert all(np.all(np.isfinite(a)) for a in at.values())
    expected = -(PLANT.B_e + PLANT.F_s / PLANT.beta) / PLANT.m_e
    assert at[0.0][1, 1] == pytest.approx(expected, rel=1e-12)
    assert at[-1e-9][1, 1] == pytest.approx(expected, rel=1e-5)
    assert at[1e-9][1, 1] == pytest.approx(expected, rel=1e-5)


# --- (b) closed-loop accuracy -----------------------------------------------------------------
#: Case 1 through its first 0.05 s of metric window, and the first 0.05 s of Case 5 (the
#: perturbed true plant; its window then starts at 0).
PIECES = {1: 0.25, 5: 0.05}


@pytest.fixture(scope="module")
def references():
    from reference_loop import reference_closed_loop

    out = {}
    for name in ("vdc", "pid"):
        ctrl, gains, _ = controller_and_gains(name, None, PLANT, None, "ideal")
        for n, duration in PIECES.items():
            case = get_case(n).truncated(duration)
            out[name, n] = (ctrl, gains, case, *reference_closed_loop(ctrl, PLANT, case, gains, sensors="ideal"))
    return out


METRICS = ("rms_error_m", "max_abs_error_m", "peak_voltage_V", "peak_current_A", "peak_pressure_Pa",
           "du_rms_V", "i_rms_A")


@pytest.mark.parametrize("integrator,n_sub", [
    ("rk4", 10), ("rk4", 5),
    pytest.param("ros3", 2, marks=pytest.mark.xfail(strict=True, raises=AssertionError,
                                                    reason="measured: metrics off by up to 3 %, states by up "
                                                    "to 5e-2 of range (accuracy, not stability)")),
])
@pytest.mark.parametrize("name", ["vdc", "pid"])
def test_closed_loop_matches_reference(name, integrator, n_sub, references):
    """Metrics within 0.1 % of the reference's, every state within 1e-4 of its range."""
    from dataclasses import replace

    for n in PIECES:
        ctrl, gains, case, X, U = references[name, n]
        tr = simulate_closed_loop(ctrl, PLANT, case, gains, n_sub=n_sub, sensors="ideal", jit=False,
                                  integrator=integrator)
        assert tr.status == "ok", tr.message
        true = case.true_plant(PLANT)
        m = compute_metrics(tr, case, name, true).to_dict()
        r = compute_metrics(replace(tr, x=X, u=U), case, name, true).to_dict()
        for k in METRICS:
            assert r[k] > 0, k  # a real value to compare
            assert abs(m[k] / r[k] - 1) <= 1e-3, (n, k, m[k], r[k])
        dev = np.max(np.abs(tr.x - X), axis=0) / np.ptp(X, axis=0)
        assert np.all(dev <= 1e-4), (n, dev)


# --- (c) differentiable -------------------------------------------------------------------
@pytest.mark.parametrize("integrator", ["ros2", "ros3"])  # the L-stable ones; ROS3P is the same code
def test_gradient_through_rosenbrock_matches_finite_differences(integrator):
    """The tuner's view: a short closed loop (PID, smooth surrogate plant, Case 2's first
    0.13 s: the step starts at 0.1 s, unsaturated) as one CasADi graph; d(sum of squared tracking errors)/d(gain) by AD equals
    central finite differences."""
    import casadi as ca

    ctrl = get_controller("pid")
    g0 = np.array(starting_gains("pid", PLANT).vector(ctrl.gain_names))
    case = get_case(2).truncated(0.13)
    N = case.n_samples
    loop = closed_loop_function(ctrl, N, n_sub=1, smooth=True, sensors="ideal", integrator=integrator)
    q = np.array(PLANT.as_vector())
    z0 = np.concatenate([case.x0, ctrl.initial_state(q, g0, np.r_[case.x0, 0.0], case.reference[0])])
    g = ca.MX.sym("g", g0.size)
    Z = loop(z0, case.reference[:N].T, case.F_load[None, :N], case.F_load[None, :N], np.zeros((12, N)), g, q, q)[0]
    cost = ca.sumsqr(Z[0, :] - case.reference[1:N + 1, 0][None, :])
    f = ca.Function("f", [g], [cost, ca.gradient(cost, g)])
    c0, grad = (np.asarray(v, dtype=float).ravel() for v in f(g0))
    c0 = float(c0[0])
    assert np.isfinite(c0) and c0 > 0 and np.all(np.isfinite(grad))
    for k in range(g0.size):
        h = 1e-5 * abs(g0[k])
        e = np.zeros(g0.size)
        e[k] = h
        fd = (float(f(g0 + e)[0]) - float(f(g0 - e)[0])) / (2 * h)
        assert grad[k] == pytest.approx(fd, rel=1e-4, abs=1e-9 * abs(c0) / abs(g0[k])), (k, grad[k], fd)
    # every gain moves the cost, far above the differences' rounding (~1e-14 c0): a real comparison
    assert np.all(np.abs(grad * g0) > 1e-6 * c0), grad * g0 / c0


# --- the option ------------------------------------------------------------------------------
def test_unknown_integrator_is_an_input_error():
    case = get_case(1).truncated(0.01)
    ctrl = get_controller("pid")
    for call in (lambda: plant_sample_function(1e-4, 1, False, "euler"),
                 lambda: simulate_open_loop(PLANT, 20.0, 0.01, integrator="euler"),
                 lambda: simulate_closed_loop(ctrl, PLANT, case, starting_gains("pid", PLANT), integrator="euler")):
        with pytest.raises(CaseError, match="unknown integrator 'euler'"):
            call()
    with pytest.raises(CaseError, match="n_sub"):
        simulate_open_loop(PLANT, 20.0, 0.01, integrator="ros3", n_sub=0)


def test_cli_integrator_option(capsys):
    assert main(["simulate", "--integrator", "euler"]) == 2
    err = capsys.readouterr().err
    assert err.strip().count("\n") == 0 and "--integrator 'euler'" in err and "ros3" in err
    assert main(["simulate", "--integrator", "ros3", "--n-sub", "0"]) == 2
    assert "--n-sub" in capsys.readouterr().err
    assert main(["simulate", "--integrator", "ros3", "--n-sub", "4", "--voltage", "20", "--duration", "0.05"]) == 0
    out = capsys.readouterr().out
    x_e = float(out.split("x_e = ")[1].split(" m")[0])
    assert x_e == pytest.approx(simulate_open_loop(PLANT, 20.0, 0.05).x[-1, 0], rel=1e-3)
    assert x_e != simulate_open_loop(PLANT, 20.0, 0.05).x[-1, 0]  # it ran the Rosenbrock method


def test_batch_and_compiled_loop_run_the_chosen_integrator():
    """The batch and the compiled loop key their caches on the integrator: a run with ROS3
    after one with RK4 (same n_sub) is ROS3's, bit for bit the single run's."""
    from eha_design.controllers.open_loop import open_loop_controller
    from eha_design.sim.batch import simulate_batch

    case = get_case(1).truncated(0.02)
    ctrl = open_loop_controller(20.0, case.Ts)
    runs = {i: simulate_closed_loop(ctrl, PLANT, case, [], n_sub=2, jit=False, integrator=i) for i in ("rk4", "ros3")}
    assert not np.array_equal(runs["rk4"].x, runs["ros3"].x)
    for integ, single in runs.items():
        (b,) = simulate_batch(ctrl, [PLANT], case, [], PLANT, [0], n_sub=2, jit=False, integrator=integ)
        assert np.array_equal(b.x, single.x), integ
        compiled = simulate_closed_loop(ctrl, PLANT, case, [], n_sub=2, jit=True, integrator=integ)
        assert np.allclose(compiled.x, single.x, rtol=1e-12, atol=0), integ
    assert "ros3 x 2" in runs["ros3"].message and "n_sub = 2" in runs["rk4"].message

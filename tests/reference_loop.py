"""A closed-loop reference solution: the loop's controller and sensors sample by sample,
the plant between samples by SciPy's Radau at a tight tolerance.

The controller and the sensor chain are the package's own (the loop step of
:func:`eha_design.sim.simulation.closed_loop_step_function` with the plant left out: its
``plant_step`` is the identity), evaluated numerically; the plant is the hand-written NumPy
statement of :mod:`reference_plant` (typed from the physics, not generated), advanced over
each sample period with the applied voltage and the true load of that sample held. What a
comparison against it measures is the integrator of the plant between samples.
"""

import casadi as ca
import numpy as np
from scipy.integrate import solve_ivp

import reference_plant
from eha_design.controllers.sensors import load_sensors, noise_inputs
from eha_design.numeric.functions import jit_function, plant_jacobian_function
from eha_design.sim.simulation import closed_loop_step_function, initial_loop_state

RTOL = 1e-10
#: "Radau" (implicit, order 5) or "DOP853" (explicit, order 8: the friction's stiffness,
#: ~5e4 1/s, is inside its stability region at the steps rtol 1e-10 takes, and it is ~10x
#: cheaper here, measured).
METHOD = "DOP853"


def _identity_plant() -> ca.Function:
    x, u, F, p = ca.SX.sym("x", 5), ca.SX.sym("u"), ca.SX.sym("F_e"), ca.SX.sym("p", 26)
    return ca.Function("plant_sample", [x, u, F, p], [x], ["x", "u", "F_e", "p"], ["x_next"])


def plant_between_samples(x, u, F, plant, Ts, rtol=RTOL, method=METHOD):
    """The plant from ``x`` over ``Ts`` with ``u`` and ``F`` held: ``method`` at ``rtol``."""
    scale = np.array([plant.stroke, 0.1, plant.P_max / 10, 100.0, 10.0])
    pv = plant.as_vector()
    jac = plant_jacobian_function()
    extra = {"jac": lambda t, s, *_: np.asarray(jac(s, u, F, pv)[0])} if method == "Radau" else {}
    sol = solve_ivp(reference_plant.rhs, (0.0, Ts), x, method=method, rtol=rtol, atol=1e-3 * rtol * scale,
                    args=(u, plant, F), **extra)
    assert sol.status == 0, sol.message
    return sol.y[:, -1]


def reference_closed_loop(controller, plant, case, gains, sensors=None, seed=0, rtol=RTOL, method=METHOD,
                          jit=False):
    """``(x[N+1, 5], u[N+1])`` of ``controller`` with ``gains`` on ``case`` against
    ``case.true_plant(plant)`` (the controller believes ``plant``), as
    :func:`eha_design.sim.simulation.simulate_closed_loop` runs it, with the plant integrated
    by :func:`plant_between_samples`.

    ``jit``: evaluate the loop step compiled (the same arithmetic as CasADi's VM; for long
    runs, where the compile pays)."""
    profile = load_sensors(sensors if sensors is not None else (controller.sensors or "ideal"))
    true = case.true_plant(plant)
    g = np.asarray(gains.vector(controller.gain_names) if hasattr(gains, "vector") else gains, dtype=float)
    q, p = np.asarray(plant.as_vector(), float), np.asarray(true.as_vector(), float)
    step = closed_loop_step_function(controller, sensors=profile, plant_step=_identity_plant())
    if jit:
        try:
            step = jit_function(step)
        except RuntimeError:  # no C compiler: the VM, the same numbers
            pass
    N, R, F = case.n_samples, case.reference, case.F_load
    W = noise_inputs(N + 1, seed)
    x0 = np.asarray(case.x0, dtype=float)
    z = initial_loop_state(controller, profile, x0, F[0], R[0], g, q, W[:, 0])
    i_line = 5 + len(controller.state_names) + len(profile.lowpass_signals)  # the drive's delay line
    X, U = [x0], []
    for k in range(N + 1):
        z_next, u, _, _ = step(z, R[k], F[k], F[k], W[:, k], g, q, p)
        u = float(u)
        U.append(u)
        if k == N:
            break
        u_applied = z[i_line] if profile.delay else u
        x = plant_between_samples(z[:5], u_applied, F[k], true, case.Ts, rtol, method)
        z = np.asarray(z_next, dtype=float).ravel()
        z[:5] = x
        X.append(x)
    return np.array(X), np.array(U)

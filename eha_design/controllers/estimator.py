"""Estimators of unmeasured signals, made part of the controller that needs them.

Two things a controller cannot measure on a real EHA are estimated here: the piston
velocity (:func:`with_velocity_observer`) and the voltage the drive actually applied
over the last sample when the drive applies each command some samples late
(:func:`with_drive_delay`).

The piston velocity ``v_e`` has no sensor on a real EHA (:mod:`eha_design.controllers.sensors`,
profile ``typical``), and the VDC's required velocity and friction feedforward use it.
:func:`with_velocity_observer` wraps a controller so that it reads ``v_hat`` in place of
``v_e``: an extended-state observer of the piston driven by the position reading, in the
*current* form (this sample's reading corrects the estimate the controller uses now):

    dv      = Ts ((a_prev + a) / 2 + d_hat) / (1 + Ts max(0, -da/dv) / 2)
    v_m     = v_hat + dv,          x_m = x_hat + Ts (v_hat + v_m) / 2
    e       = x_m_reading - x_m
    x_hat+  = x_m + l1 e,   v_hat+ = v_m + l2 e,   d_hat+ = d_hat + l3 e,

and the controller reads ``v_hat+``. ``a`` is the piston's acceleration from the plant model
(the second row of :func:`eha_design.numeric.functions.plant_function`, the smooth friction,
at this sample's pressure and load and the last estimate) with the controller's nominal
parameters ``q``; ``a_prev`` is the same at the last sample (a state), so the velocity
step integrates the measured acceleration by the trapezoid rule over the sample, both ends
measured. Why: the predictor form (``v_hat+ = v_hat + Ts a``, read at the next sample)
integrates by the forward-Euler rule, half a sample late; the piston's oil-column mode
(~550 Hz on li2018, ``omega Ts`` ~ 0.35 rad per sample) then leaves about a quarter of its
velocity as error (26 % in tests/test_sensors.py's run). Measured on Case 1, every sensor ideal but no velocity sensor, shipped gains:
2.59 mm/s RMS error, 99 % of it at 400-700 Hz, in the predictor form; 0.33 mm/s in this form
(replayed on the same readings). ``d_hat`` takes up what the model gets wrong: with
``x_hat`` and ``v_hat`` alone a constant model error ``d`` of the acceleration leaves a
velocity error ``~2 d / omega_v``; Case 5's true actuator (m_e x 1.3, F_c x 1.5) is ~16 m/s^2
off. The velocity step is linearly implicit in the friction (half a backward-Euler step, the
trapezoid's implicit half, with the exact CasADi derivative ``da/dv``): near rest the
friction's slope ``F_s / (beta m_e)`` is ~3e4 1/s, and an explicit step at 10 kHz multiplies
the estimate's error by ``1 - 3`` per sample there (measured: gradients of 1e38 per decade
through the tuner's loop on Case 2); the negative slope of the Stribeck band is left
explicit, since dividing by it could vanish.

The gains (:func:`observer_gains`) put the error's three poles at ``p = exp(-omega_v Ts)``
(the sampled image of a triple pole at ``-omega_v``) for the model without friction;
``omega_v`` [rad/s] is a gain of the wrapped controller (every gains file may give it;
default :data:`OMEGA_V_DEFAULT`), so the tuner tunes it with the rest and the export
carries it.
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .base import MEASUREMENT_NAMES, SampledController, signals_read
from .gains import ESTIMATOR_GAINS
from ..numeric.functions import plant_function

#: Default observer bandwidth [rad/s] (omega_v Ts = 0.1 at 10 kHz: the error's triple pole
#: at 0.905, fast beside the position loop's ~100 rad/s).
OMEGA_V_DEFAULT = ESTIMATOR_GAINS["omega_v"][0]
_IV = MEASUREMENT_NAMES.index("v_e")
#: The observer's estimate as logged: not ``*_hat``, which names parameter estimates in logs
#: (:data:`eha_design.sim.metrics.ESTIMATE_SUFFIX`), and ``v_e`` is a signal, not a parameter.
OBSERVED_LOG = "v_e_observed"
_IX = MEASUREMENT_NAMES.index("x_e")
#: The observer's states: position, velocity, the model's acceleration error [m/s^2] and the
#: model's acceleration at the last sample [m/s^2] (the trapezoid's other end).
OBSERVER_STATES = ("x_hat", "v_hat", "d_hat", "a_prev")


def observer_gains(omega, Ts: float):
    """``(l1, l2, l3)`` of the current-form observer: the error's transition
    ``(I - l c) A``, with ``A = [[1, Ts, Ts^2/2], [0, 1, Ts], [0, 0, 1]]`` (position,
    velocity, acceleration error) and ``c = [1, 0, 0]``, has its three eigenvalues at
    ``p = exp(-omega Ts)``. Solved from the characteristic polynomial by SymPy; the test
    recomputes the eigenvalues."""
    p = np.exp(-omega * Ts) if isinstance(omega, (int, float)) else ca.exp(-omega * Ts)
    return 1 - p**3, 3 * (1 - p)**2 * (1 + p) / (2 * Ts), (1 - p)**3 / Ts**2


def with_velocity_observer(ctrl: SampledController) -> SampledController:
    """``ctrl`` reading the observer's ``v_hat`` instead of a measured ``v_e``.

    A controller that does not read ``v_e`` (:func:`eha_design.controllers.base.signals_read`)
    is returned unchanged: it needs no estimate.
    """
    if "v_e" not in signals_read(ctrl):
        return ctrl
    f = plant_function(True)
    nc, ng = len(ctrl.state_names), len(ctrl.gain_names)
    c = ca.SX.sym("c", nc + len(OBSERVER_STATES))
    y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
    r = ca.SX.sym("r", ctrl.step.size1_in(2))
    g = ca.SX.sym("g", ng + 1)
    q = ca.SX.sym("q", ctrl.step.size1_in(4))
    x_hat, v_hat, d_hat, a_prev = (c[nc + k] for k in range(len(OBSERVER_STATES)))
    omega = g[ng]
    a = f(ca.vertcat(x_hat, v_hat, y[2], y[3], y[4]), 0, y[5], q)[1]
    damping = ca.fmax(0, -ca.jacobian(a, v_hat))
    Ts = ctrl.Ts
    l1, l2, l3 = observer_gains(omega, Ts)
    dv = Ts * ((a_prev + a) / 2 + d_hat) / (1 + Ts * damping / 2)
    v_m = v_hat + dv
    x_m = x_hat + Ts * (v_hat + v_m) / 2
    e = y[_IX] - x_m
    x_next, v_next, d_next = x_m + l1 * e, v_m + l2 * e, d_hat + l3 * e
    a_next = a - damping * dv  # the model's acceleration at the new velocity, linearised
    u, c_next, log = ctrl.step(c[:nc], ca.vertcat(y[:_IV], v_next, y[_IV + 1:]), r, g[:ng], q)
    step = ca.Function(f"{ctrl.name}_observed_step", [c, y, r, g, q],
                       [u, ca.vertcat(c_next, x_next, v_next, d_next, a_next), ca.vertcat(log, v_next)],
                       ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])

    def initial_state(q0: np.ndarray, g0: np.ndarray, y0: np.ndarray, r0: np.ndarray) -> np.ndarray:
        # The run starts at rest: the observer starts at the position reading, at zero velocity,
        # with no model error and no acceleration.
        y0 = np.array(y0, dtype=float)
        y0[_IV] = 0.0
        inner = np.asarray(ctrl.initial_state(q0, np.asarray(g0)[:ng], y0, r0), dtype=float).ravel()
        return np.concatenate([inner, [y0[_IX], 0.0, 0.0, 0.0]])

    aux = {k: ctrl.aux[k] for k in ("estimate_groups",) if k in ctrl.aux}  # what the wrapper leaves as is
    inner_init = ctrl.aux.get("initial_state")
    if inner_init is not None:  # the same start as a CasADi function, for the export
        y0s, r0s = ca.SX.sym("y0", y.numel()), ca.SX.sym("r0", r.numel())
        y0r = ca.vertcat(y0s[:_IV], 0, y0s[_IV + 1:])
        c0 = ca.vertcat(inner_init(y0r, r0s, g[:ng], q), y0s[_IX], 0, 0, 0)
        aux["initial_state"] = ca.Function(f"{ctrl.name}_observed_initial_state", [y0s, r0s, g, q], [c0],
                                           ["y0", "r0", "g", "q"], ["c0"])
    if "layouts" in ctrl.aux:
        lay = ctrl.aux["layouts"]
        aux["layouts"] = {"c": lay["c"].extended("observer", OBSERVER_STATES),
                          "log": lay["log"].extended("observer", (OBSERVED_LOG,)),
                          "g": lay["g"].extended("observer", ("omega_v",))}
    return SampledController(
        name=ctrl.name, step=step, gain_names=ctrl.gain_names + ("omega_v",),
        state_names=ctrl.state_names + OBSERVER_STATES, log_names=ctrl.log_names + (OBSERVED_LOG,),
        initial_state=initial_state, Ts=ctrl.Ts, options={**ctrl.options, "velocity": "observer"}, aux=aux)


#: The state in which a controller keeps the voltage applied over the last sample (the VDC's
#: composite update integrates the electrical balance with it, its exact rates use it).
APPLIED_STATE = "u_prev"


def with_drive_delay(ctrl: SampledController, delay: int) -> SampledController:
    """``ctrl`` told the truth about the drive: each command is applied ``delay`` samples late.

    A controller that keeps the last applied voltage (a state named :data:`APPLIED_STATE`)
    believes it is its own last command; with a computation delay that is the command of
    ``delay`` samples before. The wrapper keeps the commands still in the drive's line and
    writes the one applied over the coming sample into that state. Measured (VDC, Case 1,
    typical sensors but exact current, starting gains): without it the electrical balance's
    composite fit drove ``R_e`` to -87 ohm and ``K_e`` to 36 V s, and the piston to the stroke
    end (29 mm RMS). A controller without that state is returned unchanged.
    """
    if delay <= 0 or APPLIED_STATE not in ctrl.state_names:
        return ctrl
    nc = len(ctrl.state_names)
    j = ctrl.state_names.index(APPLIED_STATE)
    c = ca.SX.sym("c", nc + delay)
    y = ca.SX.sym("y", ctrl.step.size1_in(1))
    r = ca.SX.sym("r", ctrl.step.size1_in(2))
    g = ca.SX.sym("g", ctrl.step.size1_in(3))
    q = ca.SX.sym("q", ctrl.step.size1_in(4))
    line = c[nc:]
    u, c_next, log = ctrl.step(c[:nc], y, r, g, q)
    # applied over [t_k, t_k+1): the oldest command in the line (0 V before the first)
    c_next = ca.vertcat(c_next[:j], line[0], c_next[j + 1:])
    line_next = ca.vertcat(*[line[k] for k in range(1, delay)], u)
    step = ca.Function(f"{ctrl.step.name()}_delayed", [c, y, r, g, q], [u, ca.vertcat(c_next, line_next), log],
                       ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])

    def initial_state(q0: np.ndarray, g0: np.ndarray, y0: np.ndarray, r0: np.ndarray) -> np.ndarray:
        inner = np.asarray(ctrl.initial_state(q0, g0, y0, r0), dtype=float).ravel()
        inner[j] = 0.0  # the drive has applied nothing yet
        return np.concatenate([inner, np.zeros(delay)])

    aux = {k: ctrl.aux[k] for k in ("estimate_groups",) if k in ctrl.aux}  # what the wrapper leaves as is
    inner_init = ctrl.aux.get("initial_state")
    if inner_init is not None:  # the same start as a CasADi function, for the export
        y0s, r0s = ca.SX.sym("y0", y.numel()), ca.SX.sym("r0", r.numel())
        ci = inner_init(y0s, r0s, g, q)
        c0 = ca.vertcat(ci[:j], 0, ci[j + 1:], ca.SX.zeros(delay))
        aux["initial_state"] = ca.Function(f"{ctrl.name}_delayed_initial_state", [y0s, r0s, g, q], [c0],
                                           ["y0", "r0", "g", "q"], ["c0"])
    line_names = tuple(f"u_line_{k}" for k in range(delay))
    if "layouts" in ctrl.aux:
        aux["layouts"] = {**ctrl.aux["layouts"], "c": ctrl.aux["layouts"]["c"].extended("drive_delay", line_names)}
    return SampledController(
        name=ctrl.name, step=step, gain_names=ctrl.gain_names,
        state_names=ctrl.state_names + line_names, log_names=ctrl.log_names,
        initial_state=initial_state, Ts=ctrl.Ts, options={**ctrl.options, "drive_delay": delay}, aux=aux)

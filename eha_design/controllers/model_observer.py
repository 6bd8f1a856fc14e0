r"""The model observer: a controller that reads its own nominal model's estimates of the states,
not the sensors' readings.

Under the ``typical`` sensors the VDC's error on Case 1 is the burst of the piston's oil-column
mode after each reversal (~550 Hz on li2018; ``eha-design piston-mode``), where the Stribeck
branch's negative slope makes the mode grow. Holding it needs the piston's velocity and pressure
at that frequency, and the readings do not give them: the velocity is not measured, and the
encoder's 1 um steps and the pressure's 0.03 MPa noise are larger than the mode itself. The
velocity observer of :mod:`eha_design.controllers.estimator` infers the velocity from the
position alone. This observer uses all the readings, weighted by the nominal model:

* **prediction**: the state estimate advanced over the sample by the exact nominal plant
  (:func:`eha_design.numeric.functions.rk4_step`, RK4 x :data:`N_SUB`) with the command the drive
  applies over it, the load held (a random walk);
* **correction**: ``z = z_pred + L (m - H z_pred)``, ``m`` the measured readings, ``L`` a constant
  gain (:data:`OBSERVER_GAIN_NAMES`, the controller's gains): the steady Kalman gain of the model
  linearised with the piston at 0.1 m/s (:func:`observer_gain`), whose measurement noise is the
  profile's (noise and quantisation) and whose process noise is :data:`PROCESS_STD`;
* **the computation delay**: the estimate is predicted through the commands still in the drive's
  line, and the controller reads the state at the sample its command will act, with the
  reference there (its Taylor series); so it needs no drive-delay wrapper.

The gain is constant, so the observer costs one plant prediction per sample, where the extended
Kalman filter of :mod:`eha_design.analysis.scheduled` also propagates a 7 x 7 covariance and a
Jacobian (measured: the VDC's exact-mode step 5 579 instructions, with this observer under
``typical`` 7 706; the scheduled LQG's step 19 108). It trusts the model: the process noise is small. That is
what keeps the sensors' noise out of the command, and it is also its limit: where the plant is
not the model, the estimate is biased (Case 1 on three plant samples around li2018: 2.3-7.7 um
against 0.052 um on li2018, the hand-made gains of ``tests/data/vdc_model_observer_hand.json``).
Cases 3-5 chatter with those gains, as they do under ideal sensors without the observer: there the
exact-mode VDC meets the drive's limits, which no observer changes. Measured 2026-12-18 (closing
note of stop 36); the mechanism is in ``tests/test_model_observer.py``.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from ..errors import ControllerError
from .base import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController
from .estimator import OBSERVED_LOG  # its velocity estimate, logged as the velocity observer's is
# The gain's entries ``L_<estimate>_<reading>``: the correction of ``<estimate>`` per unit of
# ``<reading>``'s innovation [SI], row-major; a reading the profile does not measure has its column 0.
from .gains import OBSERVER_GAIN_NAMES, OBSERVERS, needs_observer_gain

#: The option value that selects this observer (``get_controller(..., observer=MODEL)``).
MODEL = OBSERVERS[0]

#: What it estimates: the plant's five states and the load, in :data:`MEASUREMENT_NAMES` order.
ESTIMATED = MEASUREMENT_NAMES
#: The observer's states in the controller's state (the estimate before this sample's correction).
STATE_NAMES = tuple(f"obs_{e}" for e in ESTIMATED)
#: RK4 steps per sample of the prediction: the simulation's (:data:`eha_design.sim.simulation.N_SUB_DEFAULT`);
#: at rest the friction's slope is ~3e4 1/s (``F_s / (beta m_e)``), which fewer steps would not hold.
N_SUB = 10
#: Piston speed [m/s] of the linearisation the gain is designed at (the baselines' and the LQ's).
DESIGN_SPEED = 0.1
#: Scale of each estimate in the gain's design (um, mm/s, kPa, rad/s, A, kN): in SI the
#: covariance's entries span 23 decades and the Riccati solver loses them.
STATE_SCALE = np.array([1e6, 1e3, 1e-3, 1.0, 1.0, 1e-3])
#: Process noise per sample, standard deviations [SI] of ``x_e, v_e, P_e, w_e, i_e`` (what the
#: exact model leaves) and of the load's random walk [N]. Measured on li2018 (2026-12-18), VDC in
#: exact mode (the gains of the tuner's exact mode at a30980f, ``k4`` x 0.5, ``k6`` x 0.15), ``typical``
#: sensors, seed 0, plant samples of ``sample_plants(li2018, 3, 7)``; ``x 1e-8, v 1e-7, P 10, w i 1e-3``
#: scaled by ``sqrt(f)``:
#:
#: ====== ============ ============ ================================= ==================
#: f      Case 1 [um]  Case 2 [um]  Case 1 on 3 plant samples [um]    Case 2 increments
#: ====== ============ ============ ================================= ==================
#: 1e-3   0.054        0.248        8.1, 27.6, 30.0                   0.71 V
#: 1e-2   0.052        0.249        4.2, 14.3, 15.3                   0.76 V
#: 1e-1   0.052        0.302        2.3, 7.7, 7.4                     1.33 V
#: 1      0.098        0.398        9.6 (chattering), 5.2, 2.5 (ch.)  3.92 V
#: 10     0.184        0.552 (ch.)  31.6 (ch.), 4.0, 4.7 (ch.)        10.3 V
#: ====== ============ ============ ================================= ==================
#:
#: The less it trusts the model, the less a plant off the model biases it and the more sensor
#: noise reaches the command: 0.1 is the compromise. A load walk of 1 N per sample instead of 0.01
#: let the load cell's 10 N noise through (Case 1 4.8 V RMS increments against 2.5 V).
PROCESS_STD = np.r_[np.array([1e-8, 1e-7, 10.0, 1e-3, 1e-3]) * math.sqrt(0.1), 0.01]
#: Variance floor of a reading [SI^2]: an exact one (the ideal profile) keeps the design regular,
#: and is taken nearly as it is (the gain's diagonal ~1) when the floor is far below the process noise.
READING_FLOOR = (1e-2 * PROCESS_STD) ** 2


def taylor_ahead(r: ca.SX, h: float) -> ca.SX:
    """The reference ``(x, dx, ..., d5x)`` ``h`` seconds on, by its Taylor series."""
    n = r.numel()
    return ca.vertcat(*[sum(r[i] * h ** (i - j) / math.factorial(i - j) for i in range(j, n)) for j in range(n)])


def reading_variances(profile, floor) -> tuple[list[int], np.ndarray]:
    """The measured signals' indices in ``y`` and their variances [SI^2]: noise and
    quantisation (:attr:`~eha_design.controllers.sensors.SignalSensor.variance`), at least
    ``floor`` (one per signal, :data:`MEASUREMENT_NAMES` order; an estimator's own, sized on
    its process noise)."""
    idx, var = [], []
    for k, name in enumerate(MEASUREMENT_NAMES):
        s = profile.signals[name]
        if s.measured:
            idx.append(k)
            var.append(max(s.variance, float(floor[k])))
    return idx, np.array(var)


def observer_gain(plant, profile, Ts: float) -> dict[str, float]:
    """The gain entries (:data:`OBSERVER_GAIN_NAMES`) for ``plant`` under the sensors ``profile``
    at ``Ts``: the steady Kalman gain of the model of the module docstring. Raises
    :class:`~eha_design.errors.ControllerError` when the profile measures nothing or the design
    has no stable solution."""
    from scipy import linalg

    from ..numeric.functions import linearize_plant, zoh
    from ._common import design_operating_point

    idx, var = reading_variances(profile, READING_FLOOR)
    if not idx:
        raise ControllerError(f"{profile.origin}: the model observer needs at least one measured signal")
    n = len(ESTIMATED)
    x_op, u_op = design_operating_point(plant, DESIGN_SPEED)
    A, B, E = linearize_plant(plant, x_op, u_op)
    Ac = np.zeros((n, n))
    Ac[:5, :5], Ac[:5, 5:6] = A, E
    Ad, _ = zoh(Ac, np.vstack([B, [[0.0]]]), Ts)
    H = np.zeros((len(idx), n))
    H[np.arange(len(idx)), idx] = 1.0
    Tz, Tm = np.diag(STATE_SCALE), np.diag(STATE_SCALE[idx])
    As, Hs = Tz @ Ad @ np.linalg.inv(Tz), Tm @ H @ np.linalg.inv(Tz)
    Qs, Rs = Tz @ np.diag(PROCESS_STD ** 2) @ Tz, Tm @ np.diag(var) @ Tm
    try:
        P = linalg.solve_discrete_are(As.T, Hs.T, Qs, Rs)
    except (np.linalg.LinAlgError, ValueError) as exc:
        raise ControllerError(f"{profile.origin}: no steady observer gain for these sensors ({exc})") from None
    Ls = P @ Hs.T @ np.linalg.inv(Hs @ P @ Hs.T + Rs)
    radius = float(np.max(np.abs(np.linalg.eigvals((np.eye(n) - Ls @ Hs) @ As))))
    if not radius < 1.0:
        raise ControllerError(f"{profile.origin}: the observer's error would not decay (radius {radius:.6g})")
    L = np.zeros((n, len(MEASUREMENT_NAMES)))
    L[:, idx] = np.linalg.inv(Tz) @ Ls @ Tm  # back to SI
    return {name: float(v) for name, v in zip(OBSERVER_GAIN_NAMES, L.ravel())}


def with_designed_gain(gains, plant, ctrl: SampledController):
    """``gains`` (a :class:`~eha_design.controllers.gains.GainSet`), with the observer's gain
    designed for ``plant`` and ``ctrl``'s sensors and sample period (:func:`observer_gain`) when
    they carry none: what every command that runs the observer does with a gains file."""
    if not needs_observer_gain(gains.values):
        return gains
    return gains.replace(**observer_gain(plant, ctrl.sensors, ctrl.Ts))


def with_model_observer(ctrl: SampledController, profile, smooth: bool = False) -> SampledController:
    """``ctrl`` reading the model observer's estimates, predicted to the sample its command acts
    (see the module docstring), under the sensors ``profile``. Its gains are ``ctrl``'s and
    :data:`OBSERVER_GAIN_NAMES`; its nominal parameters ``q`` are ``ctrl``'s (the observer's model).
    ``smooth``: its model is the smooth surrogate (:func:`eha_design.numeric.functions.plant_function`),
    the plant the tuner optimises on. An observer that trusts its model must have the loop's: with
    the exact model on the surrogate plant, the tuner tuned against the mismatch (measured: Case 1
    validated at 13.9 um from a start at 0.041 um), and the surrogate's on the exact plant leaves
    Case 2's step 2.0 um off at rest against 0.25 um."""
    from ..numeric.functions import plant_function, rk4_step

    nc, ng, ne = len(ctrl.state_names), len(ctrl.gain_names), len(ESTIMATED)
    d = int(profile.delay)
    idx, _ = reading_variances(profile, READING_FLOOR)
    Ts = ctrl.Ts
    c = ca.SX.sym("c", nc + ne + d)
    y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
    r = ca.SX.sym("r", len(REFERENCE_NAMES))
    g = ca.SX.sym("g", ng + len(OBSERVER_GAIN_NAMES))
    q = ca.SX.sym("q", ctrl.step.size1_in(4))
    prior, line = c[nc:nc + ne], c[nc + ne:]
    L = ca.reshape(g[ng:], len(MEASUREMENT_NAMES), ne).T  # row-major: row = estimate
    innovation = ca.vertcat(*[y[k] - prior[k] for k in idx])
    z = prior + ca.mtimes(L[:, idx], innovation)
    plant_step = rk4_step(plant_function(smooth), Ts, N_SUB)
    # through the commands still in flight, oldest first, the load held; the first step is also
    # the next sample's prediction (computed once: it is half the observer's arithmetic)
    x_next = plant_step(z[:5], line[0], z[5], q) if d else None
    x_act = x_next if d else z[:5]
    for k in range(1, d):
        x_act = plant_step(x_act, line[k], z[5], q)
    u, c_next, log = ctrl.step(c[:nc], ca.vertcat(x_act, z[5]), taylor_ahead(r, d * Ts), g[:ng], q)
    if not d:  # without delay the command acts at once
        x_next = plant_step(z[:5], u, z[5], q)
    line_next = [line[k] for k in range(1, d)] + ([u] if d else [])
    step = ca.Function(f"{ctrl.name}_model_observed_step", [c, y, r, g, q],
                       [u, ca.vertcat(c_next, x_next, z[5], *line_next), ca.vertcat(log, z[1])],
                       ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])

    def start(y0):
        # The run starts at rest: the estimate is the readings, 0 for what is not measured.
        z0 = np.zeros(len(MEASUREMENT_NAMES))
        z0[idx] = np.asarray(y0, dtype=float)[idx]
        return z0

    def initial_state(q0: np.ndarray, g0: np.ndarray, y0: np.ndarray, r0: np.ndarray) -> np.ndarray:
        z0 = start(y0)
        inner = np.asarray(ctrl.initial_state(q0, np.asarray(g0)[:ng], z0, r0), dtype=float).ravel()
        return np.concatenate([inner, z0, np.zeros(d)])

    line_names = tuple(f"obs_u_line_{k}" for k in range(d))
    aux = {k: ctrl.aux[k] for k in ("estimate_groups",) if k in ctrl.aux}
    inner_init = ctrl.aux.get("initial_state")
    if inner_init is not None:  # the same start as a CasADi function, for the export
        y0s, r0s = ca.SX.sym("y0", y.numel()), ca.SX.sym("r0", r.numel())
        z0 = ca.vertcat(*[y0s[k] if k in idx else 0 for k in range(len(MEASUREMENT_NAMES))])
        c0 = ca.vertcat(inner_init(z0, r0s, g[:ng], q), z0, ca.SX.zeros(d))
        aux["initial_state"] = ca.Function(f"{ctrl.name}_model_observed_initial_state", [y0s, r0s, g, q], [c0],
                                           ["y0", "r0", "g", "q"], ["c0"])
    if "layouts" in ctrl.aux:
        lay = ctrl.aux["layouts"]
        aux["layouts"] = {"c": lay["c"].extended("model_observer", STATE_NAMES + line_names),
                          "log": lay["log"].extended("model_observer", (OBSERVED_LOG,)),
                          "g": lay["g"].extended("model_observer", OBSERVER_GAIN_NAMES)}
    return SampledController(
        name=ctrl.name, step=step, gain_names=ctrl.gain_names + OBSERVER_GAIN_NAMES,
        state_names=ctrl.state_names + STATE_NAMES + line_names, log_names=ctrl.log_names + (OBSERVED_LOG,),
        initial_state=initial_state, Ts=Ts, options={**ctrl.options, "observer": MODEL}, aux=aux)

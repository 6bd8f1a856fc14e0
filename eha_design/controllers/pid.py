r"""Cascade PI(D) baseline: position -> motor speed -> current -> voltage, at ``Ts``.

Three nested PI loops, each with back-calculation anti-windup and a limit, plus
feedforwards from plain nominal parameter values ``q`` (no plant equation re-typed):

* position loop: ``v_c = dx_ed + Kp_x e_x + I_x`` (velocity feedforward); the motor speed
  that makes this piston velocity, with the leakage flow at the measured pressure,
  ``w_ref = (A_e v_c + C_el P_e)/V_p``, limited to ``+-u_max/K_e`` (the speed at which
  the back-EMF takes the whole bus voltage);
* speed loop: ``i_ref = (J_m (A_e/V_p) ddx_ed + B_m w_ref + V_p P_e)/K_m + Kp_w e_w + I_w``
  (acceleration feedforward and the measured pump load torque ``V_p P_e``), limited to
  ``+-i_lim = +-I_LIMIT_FRACTION i_max``;
* current loop: ``u = K_e w_e + R_e i_ref + Kp_i e_i + I_i`` (back-EMF decoupling and the
  resistive drop), limited to ``+-u_max``.

The derivative action of a position PID is the inner speed loop (motor speed feedback
is piston velocity feedback through ``V_p/A_e``), so no numerical differentiation is
needed. Integrators are forward Euler; anti-windup is conditional integration
(clamping) across the cascade: an integrator holds while its own limit *or a limit of
an inner loop* is active in the direction its error pushes, so that the position
integrator does not wind up while the current limit holds the motor back.

Gains (``pid`` gains files): ``Kp_x [1/s], Ki_x [1/s^2], Kp_w [A s/rad], Ki_w [A/rad],
Kp_i [V/A], Ki_i [V/(A s)]``.

Starting gains (:func:`design_gains`): loop shaping on the plant linearised by
:func:`eha_design.numeric.functions.linearize_plant` (CasADi Jacobian of the generated plant) at a
piston velocity of ``V_OP`` and half the bus voltage, discretised with zero-order hold at
``Ts`` (:func:`eha_design.numeric.functions.zoh`), with the decoupling feedforwards above closed around it.
Inner to outer, each loop gets a PI with its zero a factor ``ZERO_RATIO`` below its
crossover ``w_c``, ``Kp`` such that ``|L(e^{j w_c Ts})| = 1``; the crossovers are
``W_CURRENT`` (set by the 10 kHz sampling), then ``/LOOP_RATIO`` per loop. Each loop is
checked with ``control.margin`` (phase margin >= 45 deg, gain margin >= 6 dB); if a loop
misses, its crossover is lowered by 20 % until it passes.
"""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .base import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController, sample_period
from .gains import GainSet, GainSpec
from ..numeric.functions import balance_inputs_function, linearize_plant, zoh
from ..plant.drive import BASELINE_CURRENT_FRACTION, TS_DEFAULT
from ..plant.signals import STATE_NAMES as PLANT_STATES
from ..plant.params import PARAMETER_NAMES, PlantParams
from ._entry import ControllerEntry
from ._common import clamp, design_operating_point, frequency_response, loop_margins, qget

GAIN_NAMES = ("Kp_x", "Ki_x", "Kp_w", "Ki_w", "Kp_i", "Ki_i")
GAIN_UNITS = {"Kp_x": "1/s", "Ki_x": "1/s^2", "Kp_w": "A*s/rad", "Ki_w": "A/rad",
              "Kp_i": "V/A", "Ki_i": "V/(A*s)"}
STATE_NAMES = ("I_x", "I_w", "I_i")
LOG_NAMES = ("w_ref", "i_ref")
#: The required current's clamp, a fraction of i_max (:mod:`eha_design.plant.drive`).
I_LIMIT_FRACTION = BASELINE_CURRENT_FRACTION

# --- design rule constants ----------------------------------------------------------------
#: Piston velocity of the linearisation [m/s]: the order of the cases' peak velocities.
V_OP = 0.1
#: Current-loop crossover [rad/s]: 0.25/Ts at 10 kHz, where the zero-order hold costs 7 deg.
W_CURRENT = 2500.0
#: Ratio of crossovers between nested loops.
LOOP_RATIO = 5.0
#: PI zero ``Ki/Kp`` a factor below the crossover (costs atan(1/4) = 14 deg of phase).
ZERO_RATIO = 4.0
PM_MIN_DEG = 45.0
GM_MIN = 2.0  # 6 dB


def _step_function(Ts: float) -> ca.Function:
    c = ca.SX.sym("c", len(STATE_NAMES))
    y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
    r = ca.SX.sym("r", len(REFERENCE_NAMES))
    g = ca.SX.sym("g", len(GAIN_NAMES))
    q = ca.SX.sym("q", len(PARAMETER_NAMES))
    x_e, _v_e, P_e, w_e, i_e, _F_e = (y[k] for k in range(6))
    I_x, I_w, I_i = c[0], c[1], c[2]
    Kp_x, Ki_x, Kp_w, Ki_w, Kp_i, Ki_i = (g[k] for k in range(6))
    A_e, V_p, K_e = qget(q, "A_e"), qget(q, "V_p"), qget(q, "K_e")
    u_max, i_max = qget(q, "u_max"), qget(q, "i_max")
    # The feedforwards: each balance of the model solved for its input (no equation typed here).
    balance_input = balance_inputs_function()

    def solved(k: int, x: ca.SX, rate: ca.SX) -> ca.SX:
        rates = [0, 0, 0]
        rates[k] = rate
        return balance_input(x, ca.vertcat(*rates), q)[k]

    # position loop -> motor speed reference: the fluid balance at rest (dP_e = 0) for the
    # commanded piston velocity, with the leakage at the measured pressure
    e_x = r[0] - x_e
    v_c = r[1] + Kp_x * e_x + I_x
    w_raw = solved(0, ca.vertcat(x_e, v_c, P_e, w_e, i_e), 0)
    w_max = u_max / K_e
    w_ref = clamp(w_raw, -w_max, w_max)

    # speed loop -> current reference: the rotor balance at the reference's acceleration
    # (dw = (A_e/V_p) ddx_ed) and speed, against the measured pump load torque
    e_w = w_ref - w_e
    i_ff = solved(1, ca.vertcat(x_e, v_c, P_e, w_ref, i_e), (A_e / V_p) * r[2])
    i_raw = i_ff + Kp_w * e_w + I_w
    i_lim = I_LIMIT_FRACTION * i_max
    i_ref = clamp(i_raw, -i_lim, i_lim)

    # current loop -> voltage: the armature balance at a steady current (back-EMF
    # decoupling and the resistive drop)
    e_i = i_ref - i_e
    u_raw = solved(2, ca.vertcat(x_e, v_c, P_e, w_e, i_ref), 0) + Kp_i * e_i + I_i
    u = clamp(u_raw, -u_max, u_max)

    # Anti-windup by conditional integration: an integrator holds while a limit at or
    # below its loop is active in the direction its error pushes. Every limited signal
    # grows with every upstream error, so "same sign" is the test. Without the
    # downstream limits, the position integrator winds up while the current limit
    # holds the motor back at start-up, and overshoots by millimetres.
    x_w, x_i, x_u = w_raw - w_ref, i_raw - i_ref, u_raw - u
    hold_x = ca.logic_or(ca.logic_or(e_x * x_w > 0, e_x * x_i > 0), e_x * x_u > 0)
    hold_w = ca.logic_or(e_w * x_i > 0, e_w * x_u > 0)
    hold_i = e_i * x_u > 0
    I_x_next = I_x + ca.if_else(hold_x, 0.0, Ts * Ki_x * e_x)
    I_w_next = I_w + ca.if_else(hold_w, 0.0, Ts * Ki_w * e_w)
    I_i_next = I_i + ca.if_else(hold_i, 0.0, Ts * Ki_i * e_i)

    return ca.Function("pid_step", [c, y, r, g, q],
                       [u, ca.vertcat(I_x_next, I_w_next, I_i_next), ca.vertcat(w_ref, i_ref)],
                       ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])


def _initial_state(q: np.ndarray, g: np.ndarray, y0: np.ndarray, r0: np.ndarray) -> np.ndarray:
    # Integrators start empty: the plant starts at rest and the feedforwards carry the start.
    return np.zeros(len(STATE_NAMES))


def pid_controller(Ts: float = TS_DEFAULT, derivatives: str | None = None) -> SampledController:
    """The cascade PI(D) controller as a :class:`SampledController`.

    Parameters
    ----------
    Ts : float
        Sample period [s].
    derivatives : str, optional
        Ignored: a VDC option, accepted so that one command line serves every controller
        (the cascade needs only ``dx_ed`` and ``ddx_ed``, taken from the reference).
    """
    Ts = sample_period("pid", Ts)
    return SampledController(name="pid", step=_step_function(Ts), gain_names=GAIN_NAMES,
                             state_names=STATE_NAMES, log_names=LOG_NAMES,
                             initial_state=_initial_state, Ts=Ts, options={})


# --- design rule ---------------------------------------------------------------------------
def _shape_pi(Ad, Bd, Cd, w_c: float, Ts: float, what: str) -> tuple[float, float, dict]:
    """PI for the SISO loop (Ad, Bd, Cd) with crossover ``w_c``, lowered until margins hold.

    The PI as executed, ``u_k = Kp e_k + I_k, I_{k+1} = I_k + Ts Ki e_k``, is
    ``Kp + Ki Ts/(z - 1)``.
    """
    for _ in range(30):
        G = frequency_response(Ad, Bd, Cd, w_c, Ts)
        z = np.exp(1j * w_c * Ts)
        ratio = w_c / ZERO_RATIO
        C_shape = 1.0 + ratio * Ts / (z - 1.0)
        Kp = 1.0 / abs(G * C_shape)
        Ki = Kp * ratio
        gm, pm = loop_margins(Ad, Bd, Cd, lambda zz: Kp + Ki * Ts / (zz - 1.0), Ts)
        if pm >= PM_MIN_DEG and gm >= GM_MIN:
            return Kp, Ki, {"loop": what, "w_c": w_c, "pm_deg": float(pm), "gm": gm}
        w_c *= 0.8
    raise RuntimeError(f"pid design: no crossover of the {what} loop meets the margins")


def _feedforward_coefficients(plant: PlantParams) -> dict[tuple[str, str], float]:
    """``(input, state) -> d input / d state`` of the feedforwards (:func:`_step_function`'s
    balances solved for their inputs; affine, so one Jacobian holds everywhere): the
    decoupling the linear design closes around the plant."""
    ff = balance_inputs_function()
    x, rates = ca.SX.sym("x", 5), ca.SX.sym("rates", 3)
    jac = ca.Function("ff_jac", [x, rates], [ca.jacobian(ca.vertcat(*ff(x, rates, plant.as_vector())), x)])
    J = np.asarray(jac(np.zeros(5), np.zeros(3)))
    return {(n, s): float(J[k, j]) for k, n in enumerate(("w_e", "i_e", "u")) for j, s in enumerate(PLANT_STATES)}


def design_report(plant: PlantParams, Ts: float = TS_DEFAULT) -> tuple[dict[str, float], list[dict]]:
    """Gains by the module's loop-shaping rule and, per loop, crossover and margins."""
    x_op, u_op = design_operating_point(plant, V_OP)
    A, B, _ = linearize_plant(plant, x_op, u_op)
    Ad, Bd = zoh(A, B, Ts)
    e = np.eye(5)
    ix, iP, iw, ii = 0, 2, 3, 4
    report = []

    # current loop: back-EMF decoupling u = u' + K_e w closed around the plant
    ff = _feedforward_coefficients(plant)
    A1 = Ad + Bd * ff["u", "w_e"] @ e[[iw]]
    Kp_i, Ki_i, rep = _shape_pi(A1, Bd, e[[ii]], W_CURRENT, Ts, "current")
    report.append(rep)
    # closed current loop, input i_ref (feedforward R_e i_ref included), states [x; I_i]
    A2 = np.block([[A1 - Bd * Kp_i @ e[[ii]], Bd], [-Ts * Ki_i * e[[ii]], np.ones((1, 1))]])
    B2 = np.vstack([Bd * (Kp_i + ff["u", "i_e"]), [[Ts * Ki_i]]])
    E2 = np.hstack([np.eye(5), np.zeros((5, 1))])
    # pump-torque feedforward i_ref = i' + V_p P / K_m, closed
    A2 = A2 + B2 * ff["i_e", "P_e"] @ e[[iP]] @ E2
    Kp_w, Ki_w, rep = _shape_pi(A2, B2, e[[iw]] @ E2, rep["w_c"] / LOOP_RATIO, Ts, "speed")
    report.append(rep)
    # closed speed loop, input w_ref, states [x; I_i; I_w]
    Cw = e[[iw]] @ E2
    A3 = np.block([[A2 - B2 * Kp_w @ Cw, B2], [-Ts * Ki_w * Cw, np.ones((1, 1))]])
    B3 = np.vstack([B2 * (Kp_w + ff["i_e", "w_e"]), [[Ts * Ki_w]]])
    E3 = np.hstack([E2, np.zeros((5, 1))])
    # leakage feedforward w_ref = (A_e v' + C_el P)/V_p, closed; loop input v'
    A3 = A3 + B3 * ff["w_e", "P_e"] @ e[[iP]] @ E3
    B3v = B3 * ff["w_e", "v_e"]
    Kp_x, Ki_x, rep = _shape_pi(A3, B3v, e[[ix]] @ E3, rep["w_c"] / LOOP_RATIO, Ts, "position")
    report.append(rep)
    gains = {"Kp_x": Kp_x, "Ki_x": Ki_x, "Kp_w": Kp_w, "Ki_w": Ki_w, "Kp_i": Kp_i, "Ki_i": Ki_i}
    return gains, report


def design_gains(plant: PlantParams, Ts: float = TS_DEFAULT) -> GainSet:
    """Starting gains for ``plant`` by the loop-shaping rule of the module docstring."""
    gains, report = design_report(plant, Ts)
    loops = "; ".join(f"{r['loop']}: w_c = {r['w_c']:.4g} rad/s, PM = {r['pm_deg']:.1f} deg, "
                      f"GM = {20 * math.log10(r['gm']) if math.isfinite(r['gm']) else math.inf:.1f} dB"
                      for r in report)
    source = ("eha_design.controllers.pid.design_gains: loop shaping on the CasADi-linearised plant "
              f"(v_e = {V_OP} m/s, u = u_max/2), ZOH at Ts = {Ts:g} s, decoupling feedforwards closed; "
              f"PI zero at w_c/{ZERO_RATIO:g}, crossovers {W_CURRENT:g} rad/s / {LOOP_RATIO:g} per loop, "
              f"lowered until PM >= {PM_MIN_DEG:g} deg and GM >= 6 dB. {loops}")
    return GainSet("pid", {k: float(f"{v:.6g}") for k, v in gains.items()},
                   {"source": source, "plant": plant.source})


GAIN_SPEC = GainSpec("pid", GAIN_NAMES, {n: "pos" for n in GAIN_NAMES}, GAIN_UNITS, "pid_default.json")

ENTRY = ControllerEntry("pid", pid_controller, GAIN_SPEC, design_gains,
                        "cascade PI: position -> motor speed -> current -> voltage")

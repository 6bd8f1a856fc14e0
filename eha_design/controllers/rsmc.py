r"""Robust sliding-mode baseline (RSMC, the seed's comparison [4]/[6]) with a boundary layer.

The design model is the plant linearised at a sliding operating point (piston velocity
``V_OP``, half the bus voltage): ``dx/dt = A(q) x + B(q) u + E(q) F_e``, with ``A, B, E``
the CasADi Jacobians of the generated plant (:func:`eha_design.numeric.functions.plant_jacobian_function`)
evaluated *symbolically in the nominal parameters q* inside the controller, so the same
controller serves any plant. What the linear model leaves out - the dead zone, friction
away from its sliding slope, parameter errors - is what the robust term is for.

Reference. The position is a flat output of the linear model (relative degree five), so
the reference state and the feedforward voltage follow from ``x_ed`` and its
derivatives: ``x_ref = O^{-1} (x_ed, ..., d^4 x_ed - load terms)``,
``u_ff = (d^5 x_ed - C A^5 x_ref - C A^4 E F)/(C A^4 B)``, with ``O`` the observability
matrix of ``x_e`` (lower triangular: a forward substitution). ``F`` is the measured load
plus the friction the linear model leaves out *at the desired velocity* (the velocity
row of ``(f - A x)/E`` of the generated plant at ``(x_ed, dx_ed)``), both treated as
quasi-static (their derivatives are not available); this puts the pressure that carries
load and friction into the reference instead of leaving it to the integral.

Sliding variable. With ``z = int (x_e - x_ed) dt`` (integral action against the
unmatched friction and load) and ``xi = (z, x - x_ref)``, ``s = S xi`` is the combination
of ``z`` and its first five model derivatives whose zero set has the dynamics
``(p + lambda_s)^3 (p^2 + 2 zeta_h omega_h p + omega_h^2)``: three poles at
``-lambda_s`` and the piston mode (natural frequency ``omega_h``) with damping
``zeta_h``. ``S`` is normalised so that ``s`` has the unit of the position error [m].

Control law. ``u = u_ff - (S Abar xi + k_s s + eta sat(s/phi)) / (S Bbar)``, i.e.
``ds/dt = -k_s s - eta sat(s/phi)`` on the model; the boundary layer ``phi`` replaces
``sign(s)`` against chattering of the switching term. Limits: a current limiter
``u in R_e i + K_e w + L_e W_LIMIT (+-i_lim - i)`` (``i_lim = I_LIMIT_FRACTION i_max``),
then ``+-u_max``; the integral holds while a limit is active in the direction it pushes.

Known weakness (measured, default plant): in the Stribeck band (``0 < |v_e| < ~alpha``)
the friction slope is negative, the open-loop piston mode is unstable there, and the
linear design model does not know it: the linearised sampled loop has spectral radius
~1.04 at ``v_e = alpha/2``. The piston crosses the band in milliseconds at each velocity
reversal, where the voltage oscillates (bursts up to the bus limit) although ``|s|``
stays small; the boundary layer cannot help, because it is the equivalent-control
(state-feedback) part that rings.

Gains (``rsmc`` gains files): ``lambda_s [rad/s], zeta_h [-], omega_h [rad/s],
k_s [1/s], eta [m/s], phi [m]``.

Starting gains (:func:`design_gains`): ``omega_h`` and the open-loop damping are those of
the linearised plant's lightly damped (piston) eigenpair; ``zeta_h = ZETA_FACTOR`` x that
damping; ``lambda_s = LAMBDA_TS/Ts`` (at most ``omega_h/5``); ``k_s = K_TS/Ts``;
``eta = ETA_SAFETY |S Bbar| du`` with ``du`` the matched uncertainty (dead-zone half-width
+ 1 % of ``u_max``); ``phi = eta Ts/W_B_TS``. The rule checks that the linearised sampled
loop is stable sliding and stuck (:func:`closed_loop_spectral_radius`).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

from .base import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController, sample_period
from ..errors import ControllerError
from .gains import GainSet, GainSpec
from ..numeric.functions import (current_limit_function, linearize_plant, plant_function, plant_jacobian_function,
                                 within_drive, zoh)
from ..plant.drive import BASELINE_CURRENT_FRACTION, TS_DEFAULT
from ..plant.params import PARAMETER_NAMES, PlantParams
from ._common import design_operating_point, qget, sat_unit
from ._entry import ControllerEntry

GAIN_NAMES = ("lambda_s", "zeta_h", "omega_h", "k_s", "eta", "phi")
GAIN_UNITS = {"lambda_s": "rad/s", "zeta_h": "-", "omega_h": "rad/s", "k_s": "1/s",
              "eta": "m/s", "phi": "m"}
STATE_NAMES = ("z",)
LOG_NAMES = ("s", "u_ff")

#: Piston velocity of the linearisation [m/s] (as the PID design).
V_OP = 0.1
#: Current limit as a fraction of i_max (:mod:`eha_design.plant.drive`, as the PID) and the limiter's bandwidth [rad/s].
I_LIMIT_FRACTION = BASELINE_CURRENT_FRACTION
W_LIMIT = 2500.0


def _poly_coefficients(lambda_s, zeta_h, omega_h) -> list:
    """Coefficients ``a_0..a_5`` of ``(p + lambda_s)^3 (p^2 + 2 zeta_h omega_h p + omega_h^2)``."""
    c = [1.0]  # highest power first
    for root_poly in ([1.0, lambda_s], [1.0, lambda_s], [1.0, lambda_s],
                      [1.0, 2 * zeta_h * omega_h, omega_h**2]):
        out = [0.0] * (len(c) + len(root_poly) - 1)
        for i, ci in enumerate(c):
            for j, rj in enumerate(root_poly):
                out[i + j] = out[i + j] + ci * rj
        c = out
    return c[::-1]  # a_0 first


def _forward_substitution(L: ca.SX, b: ca.SX) -> ca.SX:
    """Solve ``L x = b`` for lower-triangular ``L`` (structurally: checked)."""
    n = L.shape[0]
    for i in range(n):
        for j in range(i + 1, n):
            if not L[i, j].is_zero():
                raise RuntimeError("rsmc: observability matrix is not lower triangular")
    x = []
    for i in range(n):
        acc = b[i]
        for j in range(i):
            acc = acc - L[i, j] * x[j]
        x.append(acc / L[i, i])
    return ca.vertcat(*x)


def _linear_model(q: ca.SX):
    x_op = ca.DM([0.0, V_OP, 0.0, 0.0, 0.0])
    return plant_jacobian_function()(x_op, 0.5 * qget(q, "u_max"), 0.0, q)


def _surface(A, B, lambda_s, zeta_h, omega_h):
    """Augmented model ``(Abar, Bbar)`` of ``xi = (z, x - x_ref)`` and the normalised surface row ``S``.

    ``S = sum_k a_k cbar Abar^k / a_1``: the combination of ``z`` and its first five model
    derivatives with the coefficients of the surface polynomial (works on SX and DM).
    """
    Abar = ca.SX(6, 6) if isinstance(A, ca.SX) else ca.DM(6, 6)
    Abar[0, 1] = 1.0
    Abar[1:, 1:] = A
    Bbar = ca.vertcat(0.0, B)
    a = _poly_coefficients(lambda_s, zeta_h, omega_h)
    Ok = ca.DM([[1.0, 0, 0, 0, 0, 0]])
    S = a[0] * Ok
    for k in range(1, 6):
        Ok = ca.mtimes(Ok, Abar)
        S = S + a[k] * Ok
    return Abar, Bbar, S / a[1]  # unit of s: metres (coefficient 1 on the position error)


def _laws(c, y, r, g, q, Ts: float) -> dict:
    """The RSMC laws on symbols: returns u, c_next, s, u_ff, x_ref."""
    lambda_s, zeta_h, omega_h, k_s, eta, phi = (g[k] for k in range(6))
    x = y[:5]
    F_e = y[5]
    z = c[0]

    A, B, E = _linear_model(q)
    # Friction beyond the linear model's sliding slope, at the desired velocity, as an
    # equivalent load force: the velocity row of (f - A x)/E of the generated plant at
    # the reference's position and velocity. Treated like the load (quasi-static), it
    # puts the pressure that overcomes friction into the reference instead of leaving
    # it to the integral (which cost ~250 um at every velocity reversal).
    x_hat = ca.vertcat(r[0], r[1], 0.0, 0.0, 0.0)
    f_hat = plant_function()(x_hat, 0.0, 0.0, q)
    F_fric = (f_hat[1] - ca.mtimes(A[1, :], x_hat)) / E[1]
    F_e = F_e + F_fric
    C = ca.DM([[1.0, 0, 0, 0, 0]])
    rows = [C]
    for _ in range(5):
        rows.append(ca.mtimes(rows[-1], A))
    O5 = ca.vertcat(*rows[:5])  # C A^k, k = 0..4
    # quasi-static load: d^k x/dt^k = C A^k x + sum_j C A^(k-1-j) E F^(j), with F' ~ 0
    load = [0.0] + [ca.mtimes(rows[k - 1], E) * F_e for k in range(1, 6)]
    x_ref = _forward_substitution(O5, ca.vertcat(*[r[k] - load[k] for k in range(5)]))
    CA4B = ca.mtimes(rows[4], B)
    u_ff = (r[5] - ca.mtimes(rows[5], x_ref) - load[5]) / CA4B

    Abar, Bbar, S = _surface(A, B, lambda_s, zeta_h, omega_h)
    xi = ca.vertcat(z, x - x_ref)
    s = ca.mtimes(S, xi)
    SB = ca.mtimes(S, Bbar)
    # equivalent control on the linear model: ds/dt = S Abar xi + S Bbar (u - u_ff)
    u_raw = u_ff - (ca.mtimes(ca.mtimes(S, Abar), xi) + k_s * s + eta * sat_unit(s / phi)) / SB

    # limits: a current limiter (the drive's protection law of the model, with this
    # controller's fraction and the limiter's bandwidth), then the bus
    u_lo, u_hi = current_limit_function(Ts, I_LIMIT_FRACTION, 1.0 / W_LIMIT)(x, q)
    u_max = qget(q, "u_max")
    u = within_drive(u_raw, u_lo, u_hi, u_max)

    # integral with conditional integration: u falls as z grows when S_z/SB > 0
    e_x = x[0] - r[0]
    push = -e_x * S[0] / SB  # sign of the change of u the integrator is about to make
    hold = (u_raw - u) * push > 0
    z_next = z + ca.if_else(hold, 0.0, Ts * e_x)
    return {"u": u, "c_next": z_next, "s": s, "u_ff": u_ff, "x_ref": x_ref}


def _step_function(Ts: float) -> ca.Function:
    c = ca.SX.sym("c", len(STATE_NAMES))
    y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
    r = ca.SX.sym("r", len(REFERENCE_NAMES))
    g = ca.SX.sym("g", len(GAIN_NAMES))
    q = ca.SX.sym("q", len(PARAMETER_NAMES))
    out = _laws(c, y, r, g, q, Ts)
    return ca.Function("rsmc_step", [c, y, r, g, q],
                       [out["u"], out["c_next"], ca.vertcat(out["s"], out["u_ff"])],
                       ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])


def _initial_state(q: np.ndarray, g: np.ndarray, y0: np.ndarray, r0: np.ndarray) -> np.ndarray:
    return np.zeros(len(STATE_NAMES))


def rsmc_controller(Ts: float = TS_DEFAULT, derivatives: str | None = None) -> SampledController:
    """The boundary-layer sliding-mode controller as a :class:`SampledController`.

    Parameters
    ----------
    Ts : float
        Sample period [s].
    derivatives : str, optional
        Ignored: a VDC option, accepted so that one command line serves every controller
        (the sliding-mode law takes the reference's derivatives, which the cases give exactly).
    """
    Ts = sample_period("rsmc", Ts)
    return SampledController(name="rsmc", step=_step_function(Ts), gain_names=GAIN_NAMES,
                             state_names=STATE_NAMES, log_names=LOG_NAMES,
                             initial_state=_initial_state, Ts=Ts, options={})


GAIN_SPEC = GainSpec("rsmc", GAIN_NAMES, {n: "pos" for n in GAIN_NAMES}, GAIN_UNITS, "rsmc_default.json")


# --- design rule ---------------------------------------------------------------------------
#: Surface poles: ``lambda_s = LAMBDA_TS / Ts`` (300 rad/s at 10 kHz), at most omega_h/5.
LAMBDA_TS = 0.03
#: Piston-mode damping on the surface: ``ZETA_FACTOR`` x the open-loop damping (<= 0.7).
#: Moving the mode far needs large pressure/velocity feedback, which the linear design
#: model gets wrong where friction is not its sliding slope. Measured on the default
#: plant (RMS error, Case 1 / Case 5): zeta_h = 0.023: 2.6 / 6.2 um; 0.1: 29 / 110 um;
#: 0.3: 141 / 740 um (with the piston stuck the loop is then unstable, radius 1.037).
ZETA_FACTOR = 2.0
#: Reaching rate ``k_s = K_TS/Ts`` and boundary-layer gain ``eta/phi = W_B_TS/Ts``: their
#: sum (6000 1/s) keeps ``Ts (k_s + eta/phi) = 0.6 < 1`` so the sampled reaching law
#: converges without overshoot.
K_TS = 0.1
W_B_TS = 0.5
#: Switching gain: ``eta = ETA_SAFETY |S Bbar| du``, ``du`` the matched uncertainty in
#: volts: the dead zone's half-width plus 1 % of the bus voltage.
ETA_SAFETY = 2.0


def _piston_pair(A: np.ndarray) -> tuple[float, float]:
    """Natural frequency [rad/s] and damping ratio of the eigenpair with the largest imaginary part."""
    lam = np.linalg.eigvals(A)
    k = int(np.argmax(np.abs(lam.imag)))
    wn = float(abs(lam[k]))
    return wn, float(-lam[k].real / wn)


def closed_loop_spectral_radius(plant: PlantParams, gains, v_lin: float, Ts: float = TS_DEFAULT) -> float:
    """Spectral radius of the sampled loop linearised while tracking velocity ``v_lin``.

    The reference is a constant velocity ``v_lin``; the plant sits on the controller's
    reference state (zero error, ``s = 0``, inside the boundary layer) and is linearised
    there with the voltage the controller commands (ZOH-discretised); the controller is
    linearised by CasADi at the same point. Below 1 means locally stable. ``v_lin = 0``
    is the stuck piston (the tanh friction's steep slope), ``0 < v_lin < alpha`` the
    Stribeck band where the open-loop piston mode is unstable.
    """
    q = ca.DM(plant.as_vector())
    g = ca.DM(gains)
    r0 = ca.DM([0.0, v_lin, 0.0, 0.0, 0.0, 0.0])
    c = ca.SX.sym("c", 1)
    y = ca.SX.sym("y", 6)
    out = _laws(c, y, r0, g, q, Ts)
    f = ca.Function("lin", [c, y], [out["u"], out["c_next"], out["x_ref"],
                                    ca.jacobian(out["u"], ca.vertcat(c, y)),
                                    ca.jacobian(out["c_next"], ca.vertcat(c, y))])
    # the reference state does not depend on y: evaluate once, then sit on it
    x_ref = np.array(f(0.0, np.zeros(6))[2]).ravel()
    _, _, _, Ju, Jc = (np.array(m) for m in f(0.0, np.concatenate([x_ref, [0.0]])))
    # A does not depend on u; B is taken beyond the dead zone (its slope), where the
    # loop has authority (inside it the loop is open by construction, not unstable)
    A, B, _ = linearize_plant(plant, x_ref, 0.5 * plant.u_max)
    Ad, Bd = zoh(A, B, Ts)
    Acl = np.zeros((6, 6))
    Acl[0, :] = Jc[0, :6]
    Acl[1:, 0:1] = Bd * Ju[0, 0]
    Acl[1:, 1:] = Ad + Bd @ Ju[:, 1:6]
    return float(np.max(np.abs(np.linalg.eigvals(Acl))))


def design_report(plant: PlantParams, Ts: float = TS_DEFAULT) -> tuple[dict[str, float], dict]:
    """Gains by the module's rule, and the numbers behind them (for the ``source`` text)."""
    x_op, u_op = design_operating_point(plant, V_OP)
    A, B, _ = linearize_plant(plant, x_op, u_op)
    omega_h, zeta_ol = _piston_pair(A)
    zeta_h = min(ZETA_FACTOR * zeta_ol, 0.7)
    lambda_s = min(LAMBDA_TS / Ts, omega_h / 5.0)
    _, Bbar, S = _surface(ca.DM(A), ca.DM(B), lambda_s, zeta_h, omega_h)
    SB = abs(float(ca.mtimes(S, Bbar)))
    du = max(abs(plant.b_p), abs(plant.b_n)) + 0.01 * plant.u_max
    eta = ETA_SAFETY * SB * du
    gains = {"lambda_s": lambda_s, "zeta_h": zeta_h, "omega_h": omega_h,
             "k_s": K_TS / Ts, "eta": eta, "phi": eta / (W_B_TS / Ts)}
    g = [gains[n] for n in GAIN_NAMES]
    info = {"zeta_ol": zeta_ol, "SB": SB, "du": du,
            "rho_sliding": closed_loop_spectral_radius(plant, g, V_OP, Ts),
            "rho_stuck": closed_loop_spectral_radius(plant, g, 0.0, Ts),
            "rho_stribeck": closed_loop_spectral_radius(plant, g, 0.5 * plant.alpha, Ts)}
    return gains, info


def design_gains(plant: PlantParams, Ts: float = TS_DEFAULT) -> GainSet:
    """Starting gains for ``plant`` by the rule of :data:`LAMBDA_TS` ... :data:`ETA_SAFETY`.

    Raises
    ------
    ControllerError
        The linearised loop is not stable at the design point or with the piston stuck.
    """
    gains, info = design_report(plant, Ts)
    if not (info["rho_sliding"] < 1.0 and info["rho_stuck"] < 1.0):
        raise ControllerError(
            f"rsmc design for plant {plant.source}: the linearised loop is unstable "
            f"(spectral radius {info['rho_sliding']:.6f} sliding, {info['rho_stuck']:.6f} stuck)")
    source = (
        "eha_design.controllers.rsmc.design_gains: plant linearised by CasADi at v_e = "
        f"{V_OP} m/s, u = u_max/2; omega_h = piston pair's natural frequency, zeta_h = "
        f"min({ZETA_FACTOR:g} x open-loop damping {info['zeta_ol']:.4f}, 0.7), lambda_s = "
        f"min({LAMBDA_TS:g}/Ts, omega_h/5), k_s = {K_TS:g}/Ts, eta = {ETA_SAFETY:g} |S B| "
        f"(dead-zone half-width + 1 % u_max) = {ETA_SAFETY:g} x {info['SB']:.4g} x {info['du']:.4g} V, "
        f"phi = eta Ts/{W_B_TS:g}; linearised sampled loop spectral radius "
        f"{info['rho_sliding']:.6f} sliding, {info['rho_stuck']:.6f} stuck, "
        f"{info['rho_stribeck']:.6f} in the Stribeck band (v_e = alpha/2; the open-loop piston "
        f"mode is unstable there and the linear design model does not know it)")
    return GainSet("rsmc", {k: float(f"{v:.6g}") for k, v in gains.items()},
                   {"source": source, "plant": plant.source})


ENTRY = ControllerEntry("rsmc", rsmc_controller, GAIN_SPEC, design_gains,
                        "robust sliding mode with boundary layer on the linearised plant")

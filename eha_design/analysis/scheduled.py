r"""The scheduled LQG reference: a causal tracker that knows where the friction undamps the
piston mode.

The LQ reference of :mod:`eha_design.analysis.causal` is designed on the plant linearised at
one piston speed (:func:`eha_design.controllers._common.design_operating_point`, 0.1 m/s), where
the friction's slope is the viscous one. Between about 3 and 27 mm/s (li2018) the slope of the
Stribeck branch is negative and the piston mode grows, up to ~490 1/s (``eha-design
piston-mode``); every reversal of Case 1 crosses that band twice in ~30 ms each, so whatever is
left in the mode grows ~2000-fold: Case 1's 2.8-2.9 um of the LQ and of the VDC are this burst.
The LQ cannot act on what its model does not have.

This reference is the same LQ cost (:func:`eha_design.analysis.causal.lq_design`: ``(e_x/1 um)^2 +
q_v (e_v/1 mm/s)^2 + rho ((u - u_d)/u_max)^2``, the flat feedforward, the load model) with

* the gain **scheduled on the piston speed**: the plant linearised at each speed of
  :func:`speed_grid`, the LQ solved there, the gain interpolated linearly in the estimated speed
  at the sample the command will act; :data:`BLEND` of it mixed with the gain at 0.1 m/s;
* a weight :data:`INCREMENT_WEIGHT` on the command's increment (the LQ on the state augmented
  with the last deviation), which halves the voltage increments;
* an **extended Kalman filter** for what the sensors do not give: its prediction is the exact
  nominal plant (:func:`eha_design.sim.simulation.plant_sample_function`, RK4 x 10) and its
  Jacobian, its measurement noise the sensor profile's (noise and quantisation), its covariance
  kept in scaled units (um, mm/s, kPa, ...: in SI the entries span 23 decades and the first
  prediction lost positive definiteness);
* the profile's computation delay handled by predicting the state at the sample the command
  acts, through the commands still in flight. (The pressure's 3 kHz low-pass is left out of
  the filter's model: modelled, it changed nothing measurable, 0.26 against 0.22 um.)

It knows the nominal plant exactly and the case's reference as the controllers do (its
derivatives now; the next samples' by Taylor expansion), and the size of the case's load
(:data:`LOAD_FLOOR_N`), so it is causal; it is a reference, not a bound. Its feedforward is the
flat inverse along the reference, which must be feasible: through a reversal it needs the
friction's jump of ``2 F_s`` within the tanh's ``beta``: on li2018 221 V and 98 A on Case 1,
1880 V and 338 A on Case 4 (:func:`feedforward_peaks`). Where it is not, the scheduled gains
act around a trajectory the piston cannot follow, and the reference fails (measured: Case 4
7.8 um, Cases 3 and 5 worse, all chattering); ``causal --schedule`` says so before it runs.

Measured on Case 1, li2018, rho 400, q_v 0.1 (2026-12-18): under ``typical`` sensors, noise seeds
0-5, 0.087-0.124 um RMS at 2.99-3.68 V RMS increments and 10.4-11.9 V above 250 Hz, at the bus
never, every run rated ok (the LQ of ``causal``, rho 1600: 2.83 um, 14.6 V, 13.2 V; its gain at
0.1 m/s with this filter: 2.83 um, 2.4 V, 9.2 V; the shipped VDC 2.89 um, 1.4 V, 3.3 V); every noise doubled 0.095 um (ok); two samples of delay 0.156 um at 4.4 V and
13.6 V (chattering, just); ideal sensors 0.062 um. Holding the mode costs voltage at its
frequency, ~670 V per um (``piston-mode``), against the estimate's error: what lets the filter
keep that small is a model it can trust (:data:`PROCESS_STD`). Case 2 (a step) is another
matter: the piston decelerates through the band for ~100 ms, and holding the mode that long
chatters (0.92 um, 13 V); there the sweep's unscheduled share wins (:data:`BLENDS`: 0.33 um,
0.17 V RMS increments, rated ok, against the LQ's 0.42 um).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, replace
from functools import partial

import casadi as ca
import numpy as np

from ..controllers.base import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController
from ..controllers.estimator import OBSERVED_LOG  # its velocity estimate, logged as the observer's is
from ..controllers.model_observer import STATE_SCALE as OBSERVER_SCALE, reading_variances, taylor_ahead
from ..controllers.pid import V_OP
from ..numeric.functions import flat_feedforward_function
from ..plant.params import PARAMETER_NAMES, PlantParams
from ..errors import CaseError
from ..sim.cases import CASE3_LOAD_CUTOFF_HZ

#: Piston speeds at which the LQ is solved (both signs), dense where the friction's slope
#: changes: through the stick region, in units of the tanh's width ``beta``, and along the
#: Stribeck branch, in units of the Stribeck velocity ``alpha`` (li2018: 0-2.5 mm/s, then
#: 3-100 mm/s).
STICK_POINTS = (0.0, 0.5, 1.0, 1.5, 2.0, 2.5)
STRIBECK_POINTS = (0.3, 0.4, 0.5, 0.6, 0.8, 1.0, 1.3, 1.6, 2.0, 2.5, 3.0, 4.0, 6.0, 10.0)
#: Share of the scheduled gain; the rest is the gain at 0.1 m/s (the report's one setting; the
#: sweep tries :data:`BLENDS`). Measured on Case 1 (typical,
#: rho 400, q_v 0.1, seed 0; with :data:`INCREMENT_WEIGHT`): the scheduled gain alone 0.23 um at
#: 5.7 V RMS increments, 15.8 V above 250 Hz (chattering); half of it 0.11 um, 3.0 V, 10.4 V (ok).
#: (With the filter of Case 3's load size, a third of it did not hold the mode: 3.6 um.)
BLEND = 0.5
#: Weight of ``(du/u_max)^2``, the command's increment, beside ``rho``. Measured as above: 0
#: 0.065 um at 3.8 V RMS increments; 3e3 0.076 um, 3.4 V; 1e4 0.11 um, 3.0 V; 3e4 0.41 um,
#: 5.7 V (chattering: the mode is held late).
INCREMENT_WEIGHT = 1e4
#: The shares the sweep tries. Holding the mode pays where the piston crosses the growing band
#: quickly (Case 1: 0.11 um at 0.5, 2.83 um at 0); where it decelerates through the band for
#: ~100 ms (Case 2's step), holding it chatters and not scheduling is better (Case 2, rho 400:
#: 0.42 um rated ok at 0, 0.92 um chattering at 0.5).
BLENDS = (0.0, BLEND)
#: Order of the estimated state: the plant's five, the load and its rate.
N_STATE = 7
#: Scale of each state in the filter's covariance: the model observer's for the readings' signals
#: (um, mm/s, kPa, rad/s, A, kN), and kN/s for the load's rate.
STATE_SCALE = np.r_[OBSERVER_SCALE, 1e-3]
#: Variance floor of a reading [SI^2]: an exact one (the ideal profile) keeps the filter regular.
READING_FLOOR = (1e-18, 1e-12, 1.0, 1e-6, 1e-6, 1e-2)
#: The filter's process noise per sample, standard deviations [SI] of the plant's states: what
#: the exact model leaves (the integration, the friction's linearisation). Small, because the
#: model is exact: the less the filter trusts it, the more sensor noise reaches the command.
#: Measured on Case 1 (typical, rho 400, q_v 0.1, seed 0), with the load's below: (1e-8, 1e-5,
#: 1e3, 1e-2, 1e-2) and a load of Case 3's size gave 0.22 um at 7.3 V RMS increments and 20.7 V
#: above 250 Hz (chattering); these give 0.11 um at 3.0 V and 10.4 V (ok).
PROCESS_STD = np.array([1e-8, 1e-7, 10.0, 1e-3, 1e-3])
#: The load's process noise is sized on the case's load, its RMS ``F`` [N] (the reference knows
#: the load's statistics, as the LQ knows its spectrum), at least this: ``0.01 F`` on ``F_e``
#: per sample, and on its rate ``F`` times 0.1 of the load filter's corner [rad/s] per root second.
LOAD_FLOOR_N = 1.0
#: Its initial standard deviations [SI] (the piston at rest, where the case starts).
INITIAL_STD = np.array([1e-6, 1e-3, 1e5, 1.0, 1.0, 1e2, 1e4])


@dataclass(frozen=True)
class ScheduledDesign:
    """The gain table of one setting.

    Attributes
    ----------
    rho, q_v : float
        The LQ weights (:func:`eha_design.analysis.causal.lq_design`).
    load_model : str
    speeds : ndarray, shape (G,)
        The speeds of the table [m/s], increasing (:func:`speed_grid`).
    table : ndarray, shape (G, 8)
        At each speed the gain on ``[x - x_d; F_e; dF_e/dt; du_prev]``: ``du = du_prev - K .``.
    spectral_radius : float
        The largest ``|eig|`` of the closed loop at any speed of the table (< 1).
    open_radius : float
        The largest of the open loop (> 1 where the piston mode grows).
    """

    rho: float
    q_v: float
    load_model: str
    speeds: np.ndarray
    table: np.ndarray
    spectral_radius: float
    open_radius: float

    @property
    def K(self) -> np.ndarray:
        """The table as the controller's gain vector."""
        return self.table.ravel()


def speed_grid(plant: PlantParams) -> np.ndarray:
    """The table's speeds [m/s] for ``plant`` (:data:`STICK_POINTS`, :data:`STRIBECK_POINTS`),
    both signs, increasing; the two parts merged where they overlap (``alpha`` near ``beta``)."""
    pos = np.unique(np.r_[np.array(STICK_POINTS) * plant.beta, np.array(STRIBECK_POINTS) * plant.alpha])
    pos = pos[np.r_[True, np.diff(pos) > 0.1 * plant.beta]]  # no two nodes closer than beta/10
    return np.concatenate([-pos[:0:-1], pos])


def _increment_lq(Ad: np.ndarray, Bd: np.ndarray, Q: np.ndarray, R: np.ndarray,
                  r_du: float) -> tuple[np.ndarray, float]:
    """The LQ gain on ``[s; du_prev]`` with input the increment (``r_du`` its weight), and its
    closed loop's spectral radius."""
    from scipy import linalg

    n = Ad.shape[0]
    Aa = np.block([[Ad, Bd], [np.zeros((1, n)), np.ones((1, 1))]])
    Ba = np.vstack([Bd, [[1.0]]])
    Qa, Ra = linalg.block_diag(Q, R), np.array([[r_du]])
    S = linalg.solve_discrete_are(Aa, Ba, Qa, Ra)
    K = np.linalg.solve(Ra + Ba.T @ S @ Ba, Ba.T @ S @ Aa)
    return K.ravel(), float(np.max(np.abs(np.linalg.eigvals(Aa - Ba @ K))))


def lq_at_speed(plant: PlantParams, Ts: float, rho: float, q_v: float, v: float, load_model: str = "spectrum",
                r_du: float = INCREMENT_WEIGHT) -> tuple[np.ndarray, float, float]:
    """The gain (8,) at piston speed ``v``, the closed loop's and the open loop's spectral
    radius. ``r_du = 0``: the plain LQ (the last entry 0), whose gain at ``V_OP`` is
    :func:`eha_design.analysis.causal.lq_design`'s."""
    from scipy import linalg

    from .causal import lq_model, lq_weights

    Q, R = lq_weights(plant, rho, q_v)
    Ad, Bd = lq_model(plant, Ts, load_model, v)
    open_radius = float(np.max(np.abs(np.linalg.eigvals(Ad))))
    if r_du > 0:
        K, radius = _increment_lq(Ad, Bd, Q, R, r_du / plant.u_max ** 2)
        return K, radius, open_radius
    S = linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
    radius = float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))))
    return np.append(K.ravel(), 0.0), radius, open_radius


def scheduled_design(plant: PlantParams, Ts: float, rho: float, q_v: float = 0.0,
                     load_model: str = "spectrum", blend: float = BLEND) -> ScheduledDesign:
    """The gain table of one setting (see the module docstring); ``blend``: the share of the
    scheduled gain (:data:`BLEND`)."""
    if not (math.isfinite(blend) and 0.0 <= blend <= 1.0):
        raise CaseError(f"blend = {blend!r} must be in [0, 1]")
    speeds = speed_grid(plant)
    fixed = lq_at_speed(plant, Ts, rho, q_v, V_OP, load_model)[0]
    rows, radii, opens = [], [], []
    for v in speeds:
        K, radius, open_radius = lq_at_speed(plant, Ts, rho, q_v, float(v), load_model)
        rows.append((1.0 - blend) * fixed + blend * K)
        radii.append(radius)
        opens.append(open_radius)
    return ScheduledDesign(float(rho), float(q_v), load_model, speeds, np.array(rows), max(radii), max(opens))


def _interpolated_gain(v: ca.SX, table: ca.SX, speeds: np.ndarray) -> ca.SX:
    """The table's row at ``v`` by linear interpolation (held at the ends)."""
    G = len(speeds)
    v = ca.fmin(ca.fmax(v, speeds[0]), speeds[-1])
    rows = ca.reshape(table, 8, G)  # column j: the gain at speeds[j] (the table is row-major)
    K = ca.SX.zeros(8)
    for j in range(G - 1):
        a, b = float(speeds[j]), float(speeds[j + 1])
        inside = ca.logic_and(v >= a, v < b) if j < G - 2 else ca.logic_and(v >= a, v <= b)
        w = (v - a) / (b - a)
        K += ca.if_else(inside, (1 - w) * rows[:, j] + w * rows[:, j + 1], 0)
    return K


#: The built steps, by (Ts, the profile's fields, load model): a profile is not hashable.
_STEPS: dict[tuple, tuple[ca.Function, int]] = {}


def _scheduled_step(Ts: float, profile, load_model: str, speeds: tuple[float, ...],
                    load_rms: float) -> tuple[ca.Function, int]:
    key = (Ts, json.dumps(profile.to_dict(), sort_keys=True), load_model, speeds, load_rms)
    if key not in _STEPS:
        _STEPS[key] = _build_step(Ts, profile, load_model, np.array(speeds), load_rms)
    return _STEPS[key]


def _build_step(Ts: float, profile, load_model: str, speeds: np.ndarray,
                load_rms: float) -> tuple[ca.Function, int]:
    from scipy import linalg

    from ..sim.simulation import plant_sample_function
    from .causal import drive_command_function, load_exosystem

    n_speeds = len(speeds)
    nz, d = N_STATE, int(profile.delay)
    nc = nz + nz * nz + max(d, 1) + 1  # estimate, covariance, commands in flight, last deviation
    c, y = ca.SX.sym("c", nc), ca.SX.sym("y", len(MEASUREMENT_NAMES))
    r, q = ca.SX.sym("r", len(REFERENCE_NAMES)), ca.SX.sym("q", len(PARAMETER_NAMES))
    g = ca.SX.sym("g", 8 * n_speeds)
    zp = c[:nz]
    Pp = ca.reshape(c[nz:nz + nz * nz], nz, nz)
    flight = c[nz + nz * nz:nz + nz * nz + max(d, 1)]
    du_prev = c[-1]

    # --- the filter's update with this sample's readings --------------------------------------
    idx, var = reading_variances(profile, READING_FLOOR)
    H = np.zeros((len(idx), nz))
    for row, k in enumerate(idx):
        H[row, k] = 1.0  # y's first six entries are the plant's states and the load, in order
    Tz = np.diag(STATE_SCALE)
    Tm = np.diag(STATE_SCALE[idx])  # each reading in its state's units
    Hs = ca.DM(Tm @ H @ np.linalg.inv(Tz))
    Rs = ca.DM(Tm @ np.diag(var) @ Tm)
    m = ca.vertcat(*[y[k] for k in idx])
    S = ca.mtimes([Hs, Pp, Hs.T]) + Rs
    L = ca.transpose(ca.solve(S, ca.mtimes(Hs, Pp)))  # P H' S^-1 (S and P symmetric)
    innovation = ca.mtimes(ca.DM(Tm), m - ca.mtimes(ca.DM(H), zp))
    z = zp + ca.mtimes(ca.DM(np.linalg.inv(Tz)), ca.mtimes(L, innovation))
    IKH = ca.DM.eye(nz) - ca.mtimes(L, Hs)
    Pf = ca.mtimes([IKH, Pp, IKH.T]) + ca.mtimes([L, Rs, L.T])  # Joseph form: stays symmetric PSD

    # --- the filter's prediction to the next sample, and the command for the sample at which it acts
    plant_step = plant_sample_function(Ts)
    AFd = ca.DM(linalg.expm(load_exosystem(load_model) * Ts))
    xs, us, Fs = ca.SX.sym("xs", 5), ca.SX.sym("us"), ca.SX.sym("Fs")
    xn = plant_step(xs, us, Fs, q)
    lin = ca.Function("ekf_prediction", [xs, us, Fs, q], [xn, ca.jacobian(xn, xs), ca.jacobian(xn, Fs)])
    F_next = ca.mtimes(AFd, z[5:7])
    if d:  # the prediction is the first step through the commands in flight (oldest first)
        x_next, A, E = lin(z[:5], flight[0], z[5], q)
        x_act, F_act = x_next, F_next
        for k in range(1, d):
            x_act = plant_step(x_act, flight[k], F_act[0], q)
            F_act = ca.mtimes(AFd, F_act)
    else:
        x_act, F_act = z[:5], z[5:7]
    x_d, u_d = flat_feedforward_function()(taylor_ahead(r, d * Ts), q)
    K = _interpolated_gain(x_act[1], g, speeds)
    s = ca.vertcat(x_act - x_d, F_act, du_prev)
    du = du_prev - ca.dot(K, s)
    u = drive_command_function(Ts)(u_d + du, x_act, q)
    if not d:  # without delay the command acts at once
        x_next, A, E = lin(z[:5], u, z[5], q)
    Fd = ca.vertcat(ca.horzcat(A, E, ca.DM.zeros(5, 1)), ca.horzcat(ca.DM.zeros(2, 5), AFd))
    Fs_ = ca.mtimes([ca.DM(Tz), Fd, ca.DM(np.linalg.inv(Tz))])
    load = max(float(load_rms), LOAD_FLOOR_N)
    process = np.r_[PROCESS_STD, 0.01 * load, load * 0.1 * 2 * math.pi * CASE3_LOAD_CUTOFF_HZ * math.sqrt(Ts)]
    Qs = ca.DM(Tz @ np.diag(process ** 2) @ Tz)
    Pn = ca.mtimes([Fs_, Pf, Fs_.T]) + Qs
    Pn = (Pn + Pn.T) / 2
    flight_next = ca.vertcat(*[flight[k] for k in range(1, d)], u)  # oldest dropped, this one in
    c_next = ca.vertcat(x_next, F_next, ca.vec(Pn), flight_next, du)
    step = ca.Function("lqg_step", [c, y, r, g, q], [u, c_next, ca.vertcat(u_d + du, z[1])],
                       ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])
    return step, nc


def scheduled_controller(design: ScheduledDesign, Ts: float, profile, load_rms: float = 0.0) -> SampledController:
    """The scheduled LQG as a :class:`~eha_design.controllers.base.SampledController` named
    ``"lqg"`` for the sensors ``profile`` (the filter's noise and the delay are the profile's)
    and a load of RMS ``load_rms`` [N] (:data:`LOAD_FLOOR_N`). Its gains are the table
    (:attr:`ScheduledDesign.K`): every setting of a sweep is the same code, compiled once."""
    if not (math.isfinite(load_rms) and load_rms >= 0):
        raise CaseError(f"load_rms = {load_rms!r} must be a finite number >= 0 [N]")
    step, nc = _scheduled_step(float(Ts), profile, design.load_model, tuple(float(v) for v in design.speeds),
                               float(load_rms))
    d = int(profile.delay)
    P0 = (np.diag(STATE_SCALE) @ np.diag(INITIAL_STD ** 2) @ np.diag(STATE_SCALE)).ravel(order="F")

    def initial_state(q_, g_, y0, r0) -> np.ndarray:
        y0 = np.asarray(y0, dtype=float)
        z0 = np.r_[y0[:5], y0[5], 0.0]
        z0[1] = y0[1] if profile.signals["v_e"].measured else 0.0
        return np.r_[z0, P0, np.zeros(max(d, 1)), 0.0]

    names = tuple(f"K{j}_{i}" for j in range(len(design.speeds)) for i in range(8))
    return SampledController(
        "lqg", step, names, tuple(f"c{k}" for k in range(nc)), ("u_lq", OBSERVED_LOG), initial_state, Ts,
        options={"rho": design.rho, "q_v": design.q_v, "load_model": design.load_model, "scheduled": True},
    )


def feedforward_peaks(plant: PlantParams, case) -> tuple[float, float]:
    """The largest ``|u_d|`` [V] and ``|i_d|`` [A] of the flat feedforward along the case's
    reference (no load): what the reference must be able to apply."""
    f = flat_feedforward_function().map(case.reference.shape[0])
    X, U = f(case.reference.T, plant.as_vector())
    return float(np.max(np.abs(np.asarray(U)))), float(np.max(np.abs(np.asarray(X)[4])))


def infeasible_feedforward(plant: PlantParams, case) -> str:
    """Empty when the flat feedforward stays within the bus and the current limit on the case,
    else the sentence saying by how much."""
    u_pk, i_pk = feedforward_peaks(plant, case)
    over = []
    if u_pk > plant.u_max:
        over.append(f"{u_pk:.0f} V against the {plant.u_max:g} V bus")
    if i_pk > plant.i_max:
        over.append(f"{i_pk:.0f} A against the {plant.i_max:g} A current limit")
    if not over:
        return ""
    return (f"the flat feedforward of case {case.number} needs " + " and ".join(over) +
            " through its reversals (the friction's jump within the tanh's width): the scheduled "
            "reference tracks a trajectory the piston cannot follow and its figure means little")


def scheduled_reference(plant: PlantParams, case, rhos, q_vs, load_model: str = "spectrum", progress=None,
                        sensors=None, seed: int = 0, blends=BLENDS):
    """:func:`eha_design.analysis.causal.causal_reference` with the scheduled LQG of each setting
    in place of the LQ, over ``rhos x q_vs x blends`` (each run's ``variant`` names its blend): the
    same rating, and the best of all (rated ok first); its filter sized on the case's load."""
    from .causal import CausalReference, causal_reference

    load_rms = float(np.sqrt(np.mean(np.square(case.F_load))))

    def controller_of(design: ScheduledDesign, Ts: float, profile) -> SampledController:
        return scheduled_controller(design, Ts, profile, load_rms)

    refs, runs = [], []
    for b in blends:
        label = f"blend {b:g}"
        said = None if progress is None else (lambda r, label=label: progress(replace(r, variant=label)))
        ref = causal_reference(plant, case, rhos, q_vs, load_model, 0, progress=said, sensors=sensors, seed=seed,
                               designer=partial(scheduled_design, blend=float(b)), controller_of=controller_of)
        runs += [replace(r, variant=label) for r in ref.runs]
        refs.append((ref, label))
    found = [(ref, label) for ref, label in refs if ref.best is not None]
    pool = [x for x in found if x[0].deployable] or found
    if not pool:
        return CausalReference(case.number, load_model, 0, tuple(runs), None, None,
                               sum(ref.wall_s for ref, _ in refs), deployable=False)
    ref, label = min(pool, key=lambda x: x[0].best.rms_m)
    return CausalReference(case.number, load_model, 0, tuple(runs), replace(ref.best, variant=label), ref.trajectory,
                           sum(r.wall_s for r, _ in refs), deployable=ref.deployable)

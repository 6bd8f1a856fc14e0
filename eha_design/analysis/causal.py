r"""How well can a *causal* controller track a case? The linear-quadratic reference.

:mod:`eha_design.analysis.bound` answers "what could any controller reach, knowing the future
reference and load?". A real controller knows only the past. This module gives the
figure a causal controller reaches when it knows far more than the VDC does:

* the plant exactly (its nominal parameters), linearised where the baselines are
  designed (:func:`eha_design.controllers._common.design_operating_point`);
* every state, and the load force from the load cell with its rate (backward difference);
* with ``load_model="spectrum"``, how the random load is generated
  (:func:`eha_design.sim.cases.random_load`: white noise through a Butterworth low-pass of
  order ``CASE3_LOAD_ORDER`` at ``CASE3_LOAD_CUTOFF_HZ``), so that it predicts the load's
  conditional future; with ``"persistent"`` only what the VDC's exact rates assume, that
  the load's rate persists (``d^2F/dt^2 = 0``, damped at ``PERSISTENT_RATE`` so the Riccati
  equation stays regular).

The controller: the flat feedforward of the reference
(:func:`eha_design.numeric.functions.flat_feedforward_function`, friction at the desired velocity)
plus the discrete LQ state feedback of the deviation and the load states, for the cost
``sum((e_x/1 um)^2 + q_v (e_v/1 mm/s)^2 + rho ((u - u_d)/u_max)^2)``, on the plant and the load
model discretised with zero-order hold at ``Ts``; then the exact dead-zone inverse, the
bus voltage and the drive's current protection (the VDC's:
:func:`eha_design.plant.drive.current_limit_voltages`). It runs on the exact nonlinear plant
through :func:`eha_design.sim.simulation.simulate_closed_loop`.

LQ is the optimal causal controller of the *linear, unconstrained* problem with Gaussian
load; with the bus and current limits active it is not. ``horizon = N`` replaces it by its
model-predictive form (:func:`simulate_mpc`): the same cost over ``N`` samples with the LQ
cost-to-go at the end, within the bus voltage and the current limit, solved as a QP at
every sample; without active limits it moves exactly as the LQ does. Either figure is a
reference ("a causal controller with this knowledge reaches this"), not a bound. The best
over a sweep of ``rho`` and ``q_v`` is reported, each setting's run beside it. The best is
the least error among the settings a user could deploy, those whose run
:mod:`eha_design.sim.metrics` rates ``"ok"``: a setting that holds the voltage at the bus for
more than :data:`~eha_design.sim.metrics.AT_LIMIT_FLAG` of the window, or chatters, is not held
against a controller that does neither (measured on Case 3 under ``typical`` sensors: the least
error, 4.2 um, sat at the bus 17.6 % of the window and chattered; the best ``"ok"`` one,
10.4 um at rho 12800: :data:`RHO_DEFAULT`). Only when no setting is rated ``"ok"`` is the
least error of all reported, and said so.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from functools import lru_cache
from typing import TYPE_CHECKING, Callable, Sequence

import casadi as ca
import numpy as np

from ..sim.cases import CASE3_LOAD_CUTOFF_HZ, CASE3_LOAD_ORDER
from ..controllers.base import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController
from ..controllers._common import design_operating_point
from ..controllers.pid import V_OP
from ..errors import CaseError
from ..limits import MPC_HORIZON_MAX  # the longest MPC prediction [samples]
from ..sim.metrics import at_limit_fraction, compute_metrics
from ..numeric.functions import (
    current_limit_function,
    dead_zone_inverse_function,
    flat_feedforward_function,
    linearize_plant,
    within_drive,
    zoh,
)
from ..plant.params import PARAMETER_NAMES, PlantParams
from ..sim.simulation import Trajectory, simulate_closed_loop

if TYPE_CHECKING:
    from ..sim.cases import Case

LOAD_MODELS = ("spectrum", "persistent")
#: Units of the weighted errors: position [m], velocity [m/s].
POSITION_UNIT, VELOCITY_UNIT = 1e-6, 1e-3
#: Decay rate [rad/s] of the "persistent" load model (a double integrator would make the
#: uncontrollable load modes sit on the unit circle, where the DARE has no solution).
PERSISTENT_RATE = 1.0
#: The default sweep: voltage weights ``rho`` and velocity weights ``q_v``.
#: Far up, because under ``typical`` sensors the LQ chatters (the noise it feeds back puts
#: more of its command above the chatter cutoff than :data:`~eha_design.sim.metrics.HF_FLAG`)
#: until its voltage weight is large. Measured, q_v 0.1, the smallest rho in this sweep rated
#: "ok" and its RMS error (the best rated ok): Case 1 1600 (2.83 um), Case 5 6400 (5.92 um),
#: Case 3 with the spectrum load model 12800 (10.4 um), with the persistent one 51200
#: (14.3 um); the least errors, all chattering: 1.88 (rho 20), 4.08 (30), 4.23 (45), 5.05 um.
#: On up to 409600, so that on Case 3 the sweep reaches the tuned PID's RMS current (25.5 A):
#: 25.1 A at 204800 (17.5 um), 24.1 A at 409600 (:meth:`CausalReference.within_current`).
RHO_DEFAULT = (10.0, 20.0, 30.0, 45.0, 70.0, 100.0, 200.0, 400.0, 800.0, 1600.0, 3200.0, 6400.0,
               12800.0, 25600.0, 51200.0, 102400.0, 204800.0, 409600.0)
Q_V_DEFAULT = (0.0, 0.1)


def load_exosystem(load_model: str) -> np.ndarray:
    """``A_F`` of the load model in the coordinates ``(F_e, dF_e/dt)``: ``d/dt [F, F'] = A_F [F, F']``
    (between the white-noise innovations).

    ``"spectrum"``: the analog Butterworth prototype of :func:`eha_design.sim.cases.random_load`
    (``scipy.signal.butter``), whose state is mapped to ``(F, F')`` by its observability
    matrix; it needs relative degree 2 (order 2), or ``F'`` would not fix the state.
    """
    if load_model == "persistent":
        a = PERSISTENT_RATE
        return np.array([[0.0, 1.0], [-a * a, -2.0 * a]])
    if load_model != "spectrum":
        raise CaseError(f"load model {load_model!r} is not one of {', '.join(LOAD_MODELS)}")
    from scipy import signal

    if CASE3_LOAD_ORDER != 2:  # pragma: no cover - a change of the case's constants
        raise CaseError(f"the spectrum load model needs a second-order load filter, the case's has "
                        f"order {CASE3_LOAD_ORDER}")
    zpk = signal.butter(CASE3_LOAD_ORDER, 2 * math.pi * CASE3_LOAD_CUTOFF_HZ, analog=True, output="zpk")
    A, B, C, _ = signal.zpk2ss(*zpk)
    O = np.vstack([C, C @ A])
    return O @ A @ np.linalg.inv(O)


@dataclass(frozen=True)
class LQDesign:
    """The discrete LQ design of one setting.

    Attributes
    ----------
    rho, q_v : float
        Weights of ``((u - u_d)/u_max)^2`` and ``(e_v/1 mm/s)^2`` against ``(e_x/1 um)^2``.
    load_model : str
        One of :data:`LOAD_MODELS`.
    K : ndarray, shape (7,)
        ``u = u_d - K [x - x_d; F_e; dF_e/dt]`` [V per SI unit].
    spectral_radius : float
        Largest ``|eig|`` of the closed loop of the discretised linear model (< 1).
    Ad, Bd : ndarray, shapes (7, 7), (7, 1)
        The discretised augmented model ``s_{k+1} = Ad s_k + Bd (u_k - u_d)``.
    Q, R, S : ndarray
        Stage weights and the Riccati solution (the LQ cost-to-go, the MPC's terminal cost).
    """

    rho: float
    q_v: float
    load_model: str
    K: np.ndarray
    spectral_radius: float
    Ad: np.ndarray
    Bd: np.ndarray
    Q: np.ndarray
    R: np.ndarray
    S: np.ndarray


def _check_weights(rho: float, q_v: float) -> None:
    for name, v in (("rho", rho), ("q_v", q_v)):
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise CaseError(f"LQ weight {name} = {v!r} is not a finite number")
    if rho <= 0 or q_v < 0:
        raise CaseError(f"LQ weights: rho = {rho!r} must be > 0 and q_v = {q_v!r} >= 0")


def _check_horizon(horizon: int) -> None:
    if not (isinstance(horizon, (int, np.integer)) and 1 <= horizon <= MPC_HORIZON_MAX):
        raise CaseError(f"MPC horizon = {horizon!r} must be an integer in 1..{MPC_HORIZON_MAX} samples")


def check_sweep(rhos: Sequence[float], q_vs: Sequence[float], load_model: str, horizon: int = 0) -> None:
    """Raise :class:`~eha_design.errors.CaseError` for a sweep :func:`causal_reference` cannot
    run: no weights, a weight out of range, an unknown load model, a horizon out of range
    (``0`` is the LQ). Cheap: nothing is designed."""
    if not tuple(rhos) or not tuple(q_vs):
        raise CaseError("the LQ sweep needs at least one rho and one q_v")
    for rho in rhos:
        for q_v in q_vs:
            _check_weights(rho, q_v)
    load_exosystem(load_model)  # an unknown load model raises
    if horizon != 0:
        _check_horizon(horizon)


def lq_model(plant: PlantParams, Ts: float, load_model: str = "spectrum",
             v: float = V_OP) -> tuple[np.ndarray, np.ndarray]:
    """``(Ad, Bd)``: the plant linearised with the piston at speed ``v``
    (:func:`~eha_design.controllers._common.design_operating_point`), augmented with the load
    model's states, the voltage held over a sample (zero-order hold at ``Ts``)."""
    A_F = load_exosystem(load_model)
    x_op, u_op = design_operating_point(plant, v)
    A, B, E = linearize_plant(plant, x_op, u_op)
    Ac = np.block([[A, E @ np.array([[1.0, 0.0]])], [np.zeros((2, 5)), A_F]])
    Bc = np.vstack([B, np.zeros((2, 1))])
    return zoh(Ac, Bc, Ts)


def lq_weights(plant: PlantParams, rho: float, q_v: float) -> tuple[np.ndarray, np.ndarray]:
    """``(Q, R)`` of the cost of the module docstring, on the augmented state and the voltage."""
    _check_weights(rho, q_v)
    Q = np.diag([POSITION_UNIT ** -2, q_v * VELOCITY_UNIT ** -2, 0, 0, 0, 0, 0])
    return Q, np.array([[rho / plant.u_max ** 2]])


def lq_design(plant: PlantParams, Ts: float, rho: float, q_v: float = 0.0,
              load_model: str = "spectrum") -> LQDesign:
    """The LQ gain of one setting (see the module docstring)."""
    from scipy import linalg

    Q, R = lq_weights(plant, rho, q_v)
    Ad, Bd = lq_model(plant, Ts, load_model)
    S = linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
    radius = float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))))
    return LQDesign(float(rho), float(q_v), load_model, K.reshape(-1), radius, Ad, Bd, Q, R, S)


@lru_cache(maxsize=None)
def augmented_state_function(Ts: float) -> ca.Function:
    """``causal_state(y[6], F_prev, r[6], q) -> (s[7], u_d, x_d[5])``: what the LQ and its MPC
    feed back, ``s = [x - x_d; F_e; (F_e - F_prev)/Ts]``, with the flat feedforward of ``r``."""
    y, F_prev = ca.SX.sym("y", len(MEASUREMENT_NAMES)), ca.SX.sym("F_prev")
    r, q = ca.SX.sym("r", len(REFERENCE_NAMES)), ca.SX.sym("q", len(PARAMETER_NAMES))
    x_d, u_d = flat_feedforward_function()(r, q)
    F = y[5]
    s = ca.vertcat(y[:5] - x_d, F, (F - F_prev) / Ts)
    return ca.Function("causal_state", [y, F_prev, r, q], [s, u_d, x_d],
                       ["y", "F_prev", "r", "q"], ["s", "u_d", "x_d"])


@lru_cache(maxsize=None)
def drive_command_function(Ts: float) -> ca.Function:
    """``causal_command(u_a, x[5], q) -> u``: the command for an armature voltage ``u_a``: the
    exact dead-zone inverse, then the bus ``+-u_max`` and the drive's current protection."""
    u_a, x, q = ca.SX.sym("u_a"), ca.SX.sym("x", 5), ca.SX.sym("q", len(PARAMETER_NAMES))
    u_cmd = dead_zone_inverse_function()(u_a, q)
    u_lo, u_hi = current_limit_function(Ts)(x, q)
    u_max = q[PARAMETER_NAMES.index("u_max")]
    u = within_drive(u_cmd, u_lo, u_hi, u_max)
    return ca.Function("causal_command", [u_a, x, q], [u], ["u_a", "x", "q"], ["u"])


#: The LQ gain's entries, one per augmented state ``s`` (:func:`augmented_state_function`).
LQ_GAIN_NAMES = ("K_x_e", "K_v_e", "K_P_e", "K_w_e", "K_i_e", "K_F_e", "K_dF_e")


def lq_controller(design: LQDesign, Ts: float) -> SampledController:
    """The LQ reference as a :class:`~eha_design.controllers.base.SampledController` named ``"lq"``
    (its state is the previous load measurement). Its gains are the LQ gain ``K``
    (:data:`LQ_GAIN_NAMES`; ``design.K`` is the design's): an input, not constants, so that
    every setting of a sweep is the same code, compiled once (as constants, the report's
    22 settings were 22 compiles, ~25 s with an empty cache)."""
    c = ca.SX.sym("c", 1)
    y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
    r = ca.SX.sym("r", len(REFERENCE_NAMES))
    g = ca.SX.sym("g", len(LQ_GAIN_NAMES))
    q = ca.SX.sym("q", len(PARAMETER_NAMES))
    s, u_d, _ = augmented_state_function(Ts)(y, c[0], r, q)
    u_lin = u_d - ca.dot(g, s)
    u = drive_command_function(Ts)(u_lin, y[:5], q)
    step = ca.Function("lq_step", [c, y, r, g, q], [u, y[5], u_lin], ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])
    return SampledController(
        "lq", step, LQ_GAIN_NAMES, ("F_prev",), ("u_lq",), lambda q_, g_, y0, r0: np.array([float(y0[5])]), Ts,
        options={"rho": design.rho, "q_v": design.q_v, "load_model": design.load_model},
    )


def _state_index(name: str) -> int:
    """Index of a plant state in ``(x_e, v_e, P_e, w_e, i_e)``."""
    return MEASUREMENT_NAMES.index(name)


@dataclass(frozen=True)
class MPCProblem:
    """The condensed quadratic program of the ``horizon``-step MPC of an :class:`LQDesign`.

    With ``du`` the voltage deviations from ``u_d`` over the horizon and ``s0`` the
    augmented state, the cost is ``du' H du / 2 + (G s0)' du`` (up to a constant, scaled so
    that ``mean(diag(H)) = 1``), and the predicted current deviations at steps ``1..N`` are
    ``Ci_Phi s0 + Ci_Gamma du``.
    """

    horizon: int
    H: np.ndarray
    G: np.ndarray
    Ci_Phi: np.ndarray
    Ci_Gamma: np.ndarray


def mpc_problem(design: LQDesign, horizon: int) -> MPCProblem:
    """The QP of the MPC: the LQ stage cost over ``horizon`` steps and the LQ cost-to-go
    ``S`` at the end, so that without active limits its first move is the LQ's, ``-K s0``,
    for every horizon."""
    _check_horizon(horizon)
    Ad, Bd, n, N = design.Ad, design.Bd, design.Ad.shape[0], int(horizon)
    Phi, Gam = np.zeros((n * N, n)), np.zeros((n * N, N))
    powers = [np.eye(n)]
    for _ in range(N):
        powers.append(Ad @ powers[-1])
    for j in range(N):  # s_{j+1} = Ad^{j+1} s0 + sum_l Ad^{j-l} Bd du_l
        Phi[j * n:(j + 1) * n] = powers[j + 1]
        for l in range(j + 1):
            Gam[j * n:(j + 1) * n, l] = (powers[j - l] @ Bd).ravel()
    from scipy.linalg import block_diag

    Qb = block_diag(*([design.Q] * (N - 1) + [design.S]))
    H = Gam.T @ Qb @ Gam + float(design.R.item()) * np.eye(N)
    G = Gam.T @ Qb @ Phi
    scale = 1.0 / float(np.mean(np.diag(H)))  # the weights span 1e12: keep the QP near unit scale
    rows = np.arange(N) * n + _state_index("i_e")
    return MPCProblem(N, H * scale, G * scale, Phi[rows], Gam[rows])


def simulate_mpc(plant: PlantParams, case: "Case", design: LQDesign, horizon: int) -> Trajectory:
    """Run the MPC of ``design`` with a ``horizon``-step prediction on the exact plant.

    At each sample the QP of :func:`mpc_problem` is solved (DAQP through CasADi) within
    the bus voltage ``|u_d + du_j| <= u_max`` and the predicted current
    ``|i_d + e_i| <= CURRENT_LIMIT_FRACTION i_max`` (``u_d``, ``i_d`` held over the horizon;
    the load follows its model from the measured ``F_e``, ``dF_e/dt``: certainty
    equivalence); the first move is applied through the same dead-zone inverse, bus and
    current protection as :func:`lq_controller`. If a QP fails (limits that cannot all be
    met), that sample takes the clipped LQ move; the count is in the message and in the
    ``qp_fallback`` column. The reference is not previewed: ``u_d`` is the present one.
    """
    from ..plant.drive import CURRENT_LIMIT_FRACTION
    from ..sim.simulation import divergence_check, plant_sample_function

    qp = mpc_problem(design, horizon)
    # DAQP (dense active set, bundled with CasADi): prints nothing, unlike qpOASES's banner.
    solver = ca.conic("causal_mpc", "daqp", {"h": ca.DM(qp.H).sparsity(), "a": ca.DM(qp.Ci_Gamma).sparsity()},
                      {"error_on_fail": False})
    Ts = case.Ts
    true = case.true_plant(plant)
    q, p = np.asarray(plant.as_vector(), float), np.asarray(true.as_vector(), float)
    front, command = augmented_state_function(Ts), drive_command_function(Ts)
    step = plant_sample_function(Ts)
    i_lim = CURRENT_LIMIT_FRACTION * plant.i_max
    n = case.n_samples
    X = np.zeros((n + 1, 5))
    X[0] = case.x0
    U, U_lq, fallback = np.zeros(n + 1), np.zeros(n + 1), np.zeros(n + 1)
    F, F_prev = case.F_load, float(case.F_load[0])
    K = design.K
    for k in range(n + 1):
        x = X[k]
        s0, u_d, x_d = front(np.append(x, F[k]), F_prev, case.reference[k], q)
        s0, u_d, x_d = np.asarray(s0).ravel(), float(u_d), np.asarray(x_d).ravel()
        F_prev = float(F[k])
        base = x_d[_state_index("i_e")] + qp.Ci_Phi @ s0
        sol = solver(h=qp.H, g=qp.G @ s0, a=qp.Ci_Gamma, lbx=-plant.u_max - u_d, ubx=plant.u_max - u_d,
                     lba=-i_lim - base, uba=i_lim - base)
        if solver.stats()["success"]:
            du = float(sol["x"][0])
        else:
            fallback[k] = 1.0
            du = float(np.clip(-K @ s0, -plant.u_max - u_d, plant.u_max - u_d))
        U_lq[k] = u_d + du
        U[k] = float(command(U_lq[k], x, q))
        if k < n:
            X[k + 1] = np.asarray(step(x, U[k], F[k], p)).ravel()
            if not np.all(np.isfinite(X[k + 1])):
                X[k + 2:] = np.nan
                break
    reason = divergence_check(X, true)
    return Trajectory(case.t.copy(), X, U, np.array(case.reference[:, 0]), np.array(F),
                      status="diverged" if reason else "ok",
                      message=reason or f"case {case.number}, MPC horizon {horizon}, "
                                        f"{int(fallback.sum())} QP fallbacks",
                      extra={"u_lq": U_lq, "qp_fallback": fallback})


@dataclass(frozen=True)
class CausalRun:
    """One setting of the sweep on the case: its weights and what its run reached."""

    rho: float
    q_v: float
    status: str  # as :mod:`eha_design.sim.metrics` rates the run: "ok", "saturating", ..., "diverged"
    rms_m: float | None
    at_limit_fraction: float | None
    peak_voltage_V: float | None
    peak_current_A: float | None
    peak_pressure_Pa: float | None
    spectral_radius: float
    qp_fallbacks: int = 0
    # its effort over the window, as the metrics report a controller's (None: diverged)
    du_rms_V: float | None = None
    i_rms_A: float | None = None
    hf_rms_V: float | None = None
    # what else tells the setting apart (the scheduled LQG's share of its scheduled gain); "" for the LQ
    variant: str = ""


@dataclass(frozen=True)
class CausalReference:
    """The LQ sweep on a case (see the module docstring).

    Attributes
    ----------
    case : int
    load_model : str
    horizon : int
        0 for the LQ controller (clipped at the limits), else the MPC's prediction horizon
        [samples].
    runs : tuple of CausalRun
        Every setting, in sweep order.
    best : CausalRun or None
        The setting with the least RMS error over the window among the runs rated ``"ok"``;
        when none is, among those that did not diverge (``None`` if every run diverged: a
        result, not an error).
    deployable : bool
        Whether ``best`` is rated ``"ok"`` (the module docstring).
    trajectory : Trajectory or None
        The best setting's run.
    wall_s : float
        Wall time of the sweep [s].
    """

    case: int
    load_model: str
    horizon: int
    runs: tuple[CausalRun, ...]
    best: CausalRun | None
    trajectory: Trajectory | None
    wall_s: float
    deployable: bool = True

    def within_current(self, i_rms_A: float) -> CausalRun | None:
        """The setting rated ok with the least RMS error among those whose RMS current is at
        most ``i_rms_A`` (a controller's, to hold an effort target against): ``None`` when no
        setting rated ok draws that little (:attr:`least_current` says how little it can)."""
        ok = [r for r in self.runs if r.status == "ok" and r.i_rms_A is not None and r.i_rms_A <= i_rms_A]
        return min(ok, key=lambda r: r.rms_m, default=None)

    @property
    def least_current(self) -> float | None:
        """The least RMS current [A] of the settings rated ok (``None``: none is)."""
        return min((r.i_rms_A for r in self.runs if r.status == "ok" and r.i_rms_A is not None), default=None)


def causal_reference(plant: PlantParams, case: "Case", rhos: Sequence[float] = RHO_DEFAULT,
                     q_vs: Sequence[float] = Q_V_DEFAULT, load_model: str = "spectrum", horizon: int = 0,
                     progress: Callable[[CausalRun], None] | None = None, sensors=None,
                     seed: int = 0, designer: Callable | None = None,
                     controller_of: Callable | None = None) -> CausalReference:
    """Sweep the LQ reference (or its MPC) over ``rhos x q_vs`` on ``case``; the best setting wins.

    Parameters
    ----------
    plant : PlantParams
        The plant (true and nominal: the reference knows it exactly).
    case : Case
        The case (Case 5's perturbed plant is applied to the simulated plant as usual).
    rhos, q_vs : sequence of float
        The weights swept (``rho > 0``, ``q_v >= 0``).
    load_model : str
        One of :data:`LOAD_MODELS`.
    horizon : int
        0: the LQ controller, clipped at the limits (:func:`lq_controller`); ``N >= 1``: the
        MPC with an ``N``-step prediction (:func:`simulate_mpc`, slower: about 6 s per
        second of case at ``N = 50`` on 2 cores).
    progress : callable, optional
        Called with each setting's :class:`CausalRun` as it finishes.
    sensors : str, Path or SensorProfile, optional
        The sensors the LQ reads (:mod:`eha_design.controllers.sensors`; default ideal): an unmeasured
        velocity is estimated by the same observer the controllers use
        (:mod:`eha_design.controllers.estimator`), so the reference is an LQG-type tracker under the
        same sensors as the controller it is held against. The MPC form reads ideal
        sensors only.
    seed : int
        Seed of the sensor noise.
    designer, controller_of : callable, optional
        Another reference over the same sweep: ``designer(plant, Ts, rho, q_v, load_model)`` makes
        one setting's design (with ``K`` its gains, ``spectral_radius``), ``controller_of(design, Ts,
        profile)`` its controller, which reads the sensors itself (no velocity observer around
        it); :func:`eha_design.analysis.scheduled.scheduled_reference` passes the scheduled
        LQG's. Not with the MPC.

    Raises
    ------
    CaseError
        Empty or invalid weights, an unknown load model, a horizon out of range, or the
        MPC asked for under non-ideal sensors.
    """
    from ..controllers.estimator import OMEGA_V_DEFAULT, with_velocity_observer
    from ..controllers.sensors import load_sensors

    rhos, q_vs = tuple(rhos), tuple(q_vs)
    check_sweep(rhos, q_vs, load_model, horizon)
    profile = load_sensors(sensors if sensors is not None else "ideal")
    if horizon and designer is not None:
        raise CaseError(f"the scheduled reference is the LQ's (horizon 0), not the MPC's (horizon {horizon})")
    if horizon and not profile.ideal:
        raise CaseError(f"the MPC reference (horizon {horizon}) reads ideal sensors only; "
                        f"sensors {profile.name!r} go with the LQ (horizon 0)")
    designs = [(designer or lq_design)(plant, case.Ts, rho, qv, load_model) for qv in q_vs for rho in rhos]
    t0 = time.perf_counter()
    runs, trajs = [], []
    for d in designs:
        if controller_of is not None:
            tr = simulate_closed_loop(controller_of(d, case.Ts, profile), plant, case, np.asarray(d.K, dtype=float),
                                      sensors=profile, seed=seed, jit=None)
        elif horizon == 0:
            ctrl = lq_controller(d, case.Ts)
            gains = np.asarray(d.K, dtype=float)
            if "v_e" in profile.unmeasured:
                ctrl = with_velocity_observer(ctrl)
                gains = np.append(gains, OMEGA_V_DEFAULT)
            tr = simulate_closed_loop(ctrl, plant, case, gains, sensors=profile, seed=seed, jit=None)
        else:
            tr = simulate_mpc(plant, case, d, horizon)
        m = compute_metrics(tr, case, "lq", case.true_plant(plant))
        at_limit = None if m.diverged else at_limit_fraction(tr.u[case.window], plant.u_max)
        run = CausalRun(d.rho, d.q_v, m.status, m.rms_error_m, at_limit, m.peak_voltage_V,
                        m.peak_current_A, m.peak_pressure_Pa, d.spectral_radius,
                        int(tr.extra["qp_fallback"].sum()) if "qp_fallback" in tr.extra else 0,
                        du_rms_V=m.du_rms_V, i_rms_A=m.i_rms_A, hf_rms_V=m.hf_rms_V)
        runs.append(run)
        trajs.append(tr)
        if progress is not None:
            progress(run)
    ok = [k for k, r in enumerate(runs) if r.status == "ok"]
    finite = ok or [k for k, r in enumerate(runs) if r.rms_m is not None]
    k_best = min(finite, key=lambda k: runs[k].rms_m) if finite else None
    return CausalReference(case.number, load_model, int(horizon), tuple(runs),
                           runs[k_best] if k_best is not None else None,
                           trajs[k_best] if k_best is not None else None,
                           time.perf_counter() - t0, deployable=bool(ok))

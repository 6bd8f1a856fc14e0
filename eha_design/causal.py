r"""How well can a *causal* controller track a case? The linear-quadratic reference.

:mod:`eha_design.bound` answers "what could any controller reach, knowing the future
reference and load?". A real controller knows only the past. This module gives the
figure a causal controller reaches when it knows far more than the VDC does:

* the plant exactly (its nominal parameters), linearised where the baselines are
  designed (:func:`eha_design.controllers._common.design_operating_point`);
* every state, and the load force from the load cell with its rate (backward difference);
* with ``load_model="spectrum"``, how the random load is generated
  (:func:`eha_design.cases.random_load`: white noise through a Butterworth low-pass of
  order ``CASE3_LOAD_ORDER`` at ``CASE3_LOAD_CUTOFF_HZ``), so that it predicts the load's
  conditional future; with ``"persistent"`` only what the VDC's exact rates assume, that
  the load's rate persists (``d^2F/dt^2 = 0``, damped at ``PERSISTENT_RATE`` so the Riccati
  equation stays regular).

The controller: the flat feedforward of the reference
(:func:`eha_design.numeric.flat_feedforward_function`, friction at the desired velocity)
plus the discrete LQ state feedback of the deviation and the load states, for the cost
``sum((e_x/1 um)^2 + q_v (e_v/1 mm/s)^2 + rho (u/u_max)^2)``, on the plant and the load
model discretised with zero-order hold at ``Ts``; then the exact dead-zone inverse, the
bus voltage and the drive's current protection (the VDC's:
:func:`eha_design.model.current_limit_voltages`). It runs on the exact nonlinear plant
through :func:`eha_design.simulation.simulate_closed_loop`.

LQ is the optimal causal controller of the *linear, unconstrained* problem with Gaussian
load; with the bus and current limits active it is not, so the figure is a reference
("a causal controller with this knowledge reaches this"), not a bound. The best over a
sweep of ``rho`` and ``q_v`` is reported, each setting's run beside it.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable, Sequence

import casadi as ca
import numpy as np

from .cases import CASE3_LOAD_CUTOFF_HZ, CASE3_LOAD_ORDER
from .controller import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController
from .controllers._common import design_operating_point
from .controllers.pid import V_OP
from .errors import CaseError
from .metrics import compute_metrics
from .numeric import current_limit_function, dead_zone_inverse_function, flat_feedforward_function, linearize_plant
from .params import PARAMETER_NAMES, PlantParams
from .simulation import Trajectory, simulate_closed_loop

if TYPE_CHECKING:
    from .cases import Case

LOAD_MODELS = ("spectrum", "persistent")
#: Units of the weighted errors: position [m], velocity [m/s].
POSITION_UNIT, VELOCITY_UNIT = 1e-6, 1e-3
#: Decay rate [rad/s] of the "persistent" load model (a double integrator would make the
#: uncontrollable load modes sit on the unit circle, where the DARE has no solution).
PERSISTENT_RATE = 1.0
#: The default sweep: voltage weights ``rho`` and velocity weights ``q_v``.
RHO_DEFAULT = (10.0, 20.0, 30.0, 45.0, 70.0, 100.0)
Q_V_DEFAULT = (0.0, 0.1)
#: A sample counts as at the bus limit within this fraction of ``u_max`` (as in bound).
AT_LIMIT = 1e-3


def load_exosystem(load_model: str) -> np.ndarray:
    """``A_F`` of the load model in the coordinates ``(F_e, dF_e/dt)``: ``d/dt [F, F'] = A_F [F, F']``
    (between the white-noise innovations).

    ``"spectrum"``: the analog Butterworth prototype of :func:`eha_design.cases.random_load`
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
        Weights of ``(u/u_max)^2`` and ``(e_v/1 mm/s)^2`` against ``(e_x/1 um)^2``.
    load_model : str
        One of :data:`LOAD_MODELS`.
    K : ndarray, shape (7,)
        ``u = u_d - K [x - x_d; F_e; dF_e/dt]`` [V per SI unit].
    spectral_radius : float
        Largest ``|eig|`` of the closed loop of the discretised linear model (< 1).
    """

    rho: float
    q_v: float
    load_model: str
    K: np.ndarray
    spectral_radius: float


def lq_design(plant: PlantParams, Ts: float, rho: float, q_v: float = 0.0,
              load_model: str = "spectrum") -> LQDesign:
    """The LQ gain of one setting (see the module docstring)."""
    from scipy import linalg

    for name, v in (("rho", rho), ("q_v", q_v)):
        if not (isinstance(v, (int, float)) and math.isfinite(v)):
            raise CaseError(f"LQ weight {name} = {v!r} is not a finite number")
    if rho <= 0 or q_v < 0:
        raise CaseError(f"LQ weights: rho = {rho!r} must be > 0 and q_v = {q_v!r} >= 0")
    A_F = load_exosystem(load_model)
    x_op, u_op = design_operating_point(plant, V_OP)
    A, B, E = linearize_plant(plant, x_op, u_op)
    Ac = np.block([[A, E @ np.array([[1.0, 0.0]])], [np.zeros((2, 5)), A_F]])
    Bc = np.vstack([B, np.zeros((2, 1))])
    M = linalg.expm(np.block([[Ac, Bc], [np.zeros((1, 8))]]) * Ts)  # ZOH of the voltage
    Ad, Bd = M[:7, :7], M[:7, 7:]
    Q = np.diag([POSITION_UNIT ** -2, q_v * VELOCITY_UNIT ** -2, 0, 0, 0, 0, 0])
    R = np.array([[rho / plant.u_max ** 2]])
    S = linalg.solve_discrete_are(Ad, Bd, Q, R)
    K = np.linalg.solve(R + Bd.T @ S @ Bd, Bd.T @ S @ Ad)
    radius = float(np.max(np.abs(np.linalg.eigvals(Ad - Bd @ K))))
    return LQDesign(float(rho), float(q_v), load_model, K.reshape(-1), radius)


def lq_controller(design: LQDesign, Ts: float) -> SampledController:
    """The LQ reference as a :class:`~eha_design.controller.SampledController` named ``"lq"``
    (no gains; its state is the previous load measurement)."""
    c = ca.SX.sym("c", 1)
    y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
    r = ca.SX.sym("r", len(REFERENCE_NAMES))
    g = ca.SX.sym("g", 0)
    q = ca.SX.sym("q", len(PARAMETER_NAMES))
    x_d, u_d = flat_feedforward_function()(r, q)
    F = y[5]
    s = ca.vertcat(y[:5] - x_d, F, (F - c[0]) / Ts)
    u_lin = u_d - ca.dot(ca.DM(design.K), s)
    u_cmd = dead_zone_inverse_function()(u_lin, q)
    u_lo, u_hi = current_limit_function(Ts)(y[:5], q)
    u_max = q[PARAMETER_NAMES.index("u_max")]
    u = ca.fmin(ca.fmax(u_cmd, ca.fmax(-u_max, u_lo)), ca.fmin(u_max, u_hi))
    step = ca.Function("lq_step", [c, y, r, g, q], [u, F, u_lin], ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])
    return SampledController(
        "lq", step, (), ("F_prev",), ("u_lq",), lambda q_, g_, y0, r0: np.array([float(y0[5])]), Ts,
        options={"rho": design.rho, "q_v": design.q_v, "load_model": design.load_model},
    )


@dataclass(frozen=True)
class CausalRun:
    """One setting of the sweep on the case: its weights and what its run reached."""

    rho: float
    q_v: float
    status: str
    rms_m: float | None
    at_limit_fraction: float | None
    peak_voltage_V: float | None
    peak_current_A: float | None
    peak_pressure_Pa: float | None
    spectral_radius: float


@dataclass(frozen=True)
class CausalReference:
    """The LQ sweep on a case (see the module docstring).

    Attributes
    ----------
    case : int
    load_model : str
    runs : tuple of CausalRun
        Every setting, in sweep order.
    best : CausalRun or None
        The setting with the least RMS error over the window among the runs that did not
        diverge (``None`` if every run diverged: a result, not an error).
    trajectory : Trajectory or None
        The best setting's run.
    wall_s : float
        Wall time of the sweep [s].
    """

    case: int
    load_model: str
    runs: tuple[CausalRun, ...]
    best: CausalRun | None
    trajectory: Trajectory | None
    wall_s: float


def causal_reference(plant: PlantParams, case: "Case", rhos: Sequence[float] = RHO_DEFAULT,
                     q_vs: Sequence[float] = Q_V_DEFAULT, load_model: str = "spectrum",
                     progress: Callable[[CausalRun], None] | None = None) -> CausalReference:
    """Sweep the LQ reference over ``rhos x q_vs`` on ``case``; the best setting wins.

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
    progress : callable, optional
        Called with each setting's :class:`CausalRun` as it finishes.

    Raises
    ------
    CaseError
        Empty or invalid weights, or an unknown load model.
    """
    rhos, q_vs = tuple(rhos), tuple(q_vs)
    if not rhos or not q_vs:
        raise CaseError("the LQ sweep needs at least one rho and one q_v")
    designs = [lq_design(plant, case.Ts, rho, qv, load_model) for qv in q_vs for rho in rhos]
    t0 = time.perf_counter()
    runs, best, best_traj = [], None, None
    for d in designs:
        tr = simulate_closed_loop(lq_controller(d, case.Ts), plant, case, np.zeros(0))
        m = compute_metrics(tr, case, "lq")
        at_limit = None
        if not m.diverged:
            u = tr.u[case.window]
            at_limit = float(np.mean(np.abs(u) >= plant.u_max * (1 - AT_LIMIT)))
        run = CausalRun(d.rho, d.q_v, tr.status, m.rms_error_m, at_limit, m.peak_voltage_V,
                        m.peak_current_A, m.peak_pressure_Pa, d.spectral_radius)
        runs.append(run)
        if run.rms_m is not None and (best is None or run.rms_m < best.rms_m):
            best, best_traj = run, tr
        if progress is not None:
            progress(run)
    return CausalReference(case.number, load_model, tuple(runs), best, best_traj, time.perf_counter() - t0)

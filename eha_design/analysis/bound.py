r"""How well could any controller track a case? The preview optimal-control bound.

A controller that misses a target can be short of the plant's limits or of its own
design. This module tells the two apart: it finds, by direct multiple shooting with
IPOPT, the armature-voltage sequence that minimises the tracking error over a case's
metric window, knowing the plant exactly and the whole reference and load in advance,
subject to the same limits as every controller:

* the voltage the drive can deliver, ``DZ(-u_max) <= u_a <= DZ(u_max)`` (the command
  is then ``DZ^-1(u_a)``, within ``+-u_max``),
* ``|i_e| <= i_max`` and ``|P_e| <= P_max`` at every sample,

on the simulator's own discretisation (zero-order hold, ``n_sub`` RK4 steps per sample).
No causal controller can do better than the *global* optimum of this problem; IPOPT
returns a local one (the friction makes the problem non-convex), so the result is read
as "this accuracy is reachable within the limits", and its status says whether IPOPT
converged. The optimal command is replayed through the exact plant
(:func:`eha_design.sim.simulation.plant_sample_function`) and the replay is what is reported.

Objective: ``mean(((x_e - x_ed)/1 um)^2)`` over the window plus
``EFFORT_WEIGHT * mean((u_a/u_max)^2)``; the effort term (at most ``EFFORT_WEIGHT``) only
makes the problem regular where the tracking does not fix the voltage.

The start is a trajectory of the case, normally a closed-loop run of a controller (the
CLI runs one): it is feasible, and the controller's error on the same window is the
figure the bound is held against.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass
from typing import TYPE_CHECKING, Callable

import casadi as ca
import numpy as np

from ..errors import CaseError
from ..limits import MAX_BOUND_ITER
from ..sim.metrics import at_limit_fraction
from ..numeric.functions import applied_voltage_function, armature_plant_function, dead_zone_inverse_function
from ..plant.params import PlantParams
from ..sim.simulation import N_SUB_DEFAULT, Trajectory, accumulate, plant_sample_function, rk4_step

if TYPE_CHECKING:
    from ..sim.cases import Case

#: Unit of the tracking term [m]: errors are weighed in micrometres.
ERROR_UNIT = 1e-6
#: Weight of ``mean((u_a/u_max)^2)`` against the mean-square error in um^2.
EFFORT_WEIGHT = 1e-3
#: IPOPT's exit statuses read as converged.
CONVERGED = ("Solve_Succeeded", "Solved_To_Acceptable_Level")


@dataclass(frozen=True)
class TrackingBound:
    """The preview optimum of a case (see the module docstring).

    Attributes
    ----------
    case : int
        Case number.
    window_start, duration : float
        The metric window ``[window_start, duration]`` [s].
    status : str
        ``"optimal"`` (IPOPT converged to a local optimum), ``"max_iter"`` or ``"failed"``.
    message : str
        IPOPT's return status and the iteration count.
    rms_m : float
        RMS tracking error over the window of the optimal command replayed on the exact
        plant [m].
    guess_rms_m : float
        The same for the starting trajectory (the controller it came from) [m].
    replay_deviation_m : float
        Largest position difference between the replay and the optimiser's states [m].
    at_limit_fraction : float
        Fraction of the window's samples with the command at ``+-u_max``.
    iterations : int
        IPOPT iterations.
    wall_s : float
        Solver wall time [s].
    trajectory : Trajectory
        The replay (``u`` the commanded voltage).
    """

    case: int
    window_start: float
    duration: float
    status: str
    message: str
    rms_m: float
    guess_rms_m: float
    replay_deviation_m: float
    at_limit_fraction: float
    iterations: int
    wall_s: float
    trajectory: Trajectory

    @property
    def ratio(self) -> float:
        """How many times the starting controller's error exceeds the bound."""
        return self.guess_rms_m / self.rms_m if self.rms_m > 0 else math.inf


def _scales(plant: PlantParams, case: "Case") -> np.ndarray:
    """Typical magnitudes of the states, from the plant's limits and the case's load."""
    v_bus = plant.u_max / plant.K_e * plant.V_p / plant.A_e  # piston speed the bus can drive
    F = max(float(np.max(np.abs(case.F_load))), plant.F_s)  # the largest force to hold
    return np.array([plant.stroke / 2, v_bus, F / plant.A_e, plant.u_max / plant.K_e, plant.i_max])


def _window_rms(x: np.ndarray, ref: np.ndarray, k0: int) -> float:
    e = x[k0:] - ref[k0:]
    return float(np.sqrt(np.mean(e**2)))


def check_max_iter(max_iter: int) -> None:
    """:class:`~eha_design.errors.CaseError` unless ``max_iter`` is an iteration count
    :func:`tracking_bound` takes (1 to :data:`~eha_design.limits.MAX_BOUND_ITER`)."""
    if isinstance(max_iter, bool) or not (isinstance(max_iter, (int, np.integer)) and 1 <= max_iter <= MAX_BOUND_ITER):
        raise CaseError(f"max_iter = {max_iter!r} must be an integer in 1..{MAX_BOUND_ITER} "
                        "(eha_design.limits.MAX_BOUND_ITER)")


def tracking_bound(
    plant: PlantParams,
    case: "Case",
    guess: Trajectory,
    *,
    n_sub: int = N_SUB_DEFAULT,
    max_iter: int = 300,
    progress: Callable[[int, float, float, float], None] | None = None,
) -> TrackingBound:
    """The preview-optimal tracking of ``case`` on ``plant`` within the drive's limits.

    Parameters
    ----------
    plant : PlantParams
        The nominal plant; the case's true-plant modification (Case 5) is applied.
    case : Case
        The case (cut with :meth:`~eha_design.sim.cases.Case.truncated` for a shorter problem;
        its window must start before its end).
    guess : Trajectory
        A run of the case (same samples) to start from, e.g. a closed-loop simulation.
    n_sub : int
        RK4 sub-steps per sample (as in the simulation).
    max_iter : int
        IPOPT iteration limit.
    progress : callable, optional
        Called as ``progress(iteration, rms_m, defect, elapsed_s)`` every 10 iterations:
        the current iterate's window RMS and its largest dynamics defect (in units of
        the state scales; the RMS means little until the defect is small).

    Returns
    -------
    TrackingBound
    """
    N = case.n_samples
    k0 = int(round(case.window_start / case.Ts))
    if guess.x.shape != (N + 1, 5):
        raise CaseError(f"bound: the starting trajectory has {guess.x.shape[0]} samples, case "
                        f"{case.number} has {N + 1}")
    if not np.all(np.isfinite(guess.x)):
        raise CaseError("bound: the starting trajectory is not finite (a diverged run)")
    check_max_iter(max_iter)
    true = case.true_plant(plant)
    p = np.asarray(true.as_vector(), dtype=float)
    ref = np.asarray(case.reference[:, 0], dtype=float)
    F = np.asarray(case.F_load, dtype=float)
    S = _scales(true, case)
    ua = applied_voltage_function()
    ua_lo, ua_hi = float(ua(-true.u_max, p)), float(ua(true.u_max, p))

    step = rk4_step(armature_plant_function(), case.Ts, int(n_sub))
    opti = ca.Opti()
    Xs = opti.variable(5, N + 1)  # states divided by their scales: IPOPT sees numbers near 1
    U = opti.variable(1, N)  # armature voltage [V]
    X = ca.diag(ca.DM(S)) @ Xs
    Xn = step.map(N)(X[:, :-1], U, ca.DM(F[:N]).T, ca.repmat(ca.DM(p), 1, N))
    opti.subject_to(Xs[:, 0] == np.asarray(case.x0) / S)
    defect = ca.diag(ca.DM(1 / S)) @ (X[:, 1:] - Xn)
    opti.subject_to(defect == 0)
    opti.subject_to(opti.bounded(ua_lo, U, ua_hi))
    opti.subject_to(opti.bounded(-true.i_max / S[4], Xs[4, :], true.i_max / S[4]))
    opti.subject_to(opti.bounded(-true.P_max / S[2], Xs[2, :], true.P_max / S[2]))
    e = (X[0, k0:] - ca.DM(ref[k0:]).T) / ERROR_UNIT
    J = ca.sumsqr(e) / (N + 1 - k0) + EFFORT_WEIGHT * ca.sumsqr(U / true.u_max) / N
    opti.minimize(J)
    opti.set_initial(Xs, (guess.x / S).T)
    opti.set_initial(U, np.clip([float(ua(u, p)) for u in guess.u[:N]], ua_lo, ua_hi))

    t0 = time.perf_counter()
    if progress is not None:
        def _cb(i: int) -> None:
            if i % 10 == 0:
                xi = np.asarray(opti.debug.value(X[0, :])).ravel()
                d = float(np.max(np.abs(opti.debug.value(defect))))
                progress(int(i), _window_rms(xi, ref, k0), d, time.perf_counter() - t0)
        opti.callback(_cb)
    opti.solver("ipopt", {"print_time": False},
                {"max_iter": int(max_iter), "print_level": 0, "tol": 1e-8, "mu_strategy": "adaptive",
                 "sb": "yes"})
    sol = opti.solve_limited()
    wall = time.perf_counter() - t0
    stats = opti.stats()
    ret = str(stats.get("return_status", "unknown"))
    iters = int(stats.get("iter_count", -1))
    status = ("optimal" if ret in CONVERGED
              else "max_iter" if ret == "Maximum_Iterations_Exceeded" else "failed")

    # The optimal armature voltage as a command, replayed through DZ(sat(.)) of the exact plant.
    u_a = np.asarray(sol.value(U), dtype=float).reshape(-1)
    inv = dead_zone_inverse_function()
    u_cmd = np.clip([float(inv(v, p)) for v in u_a], -true.u_max, true.u_max)
    step = plant_sample_function(float(case.Ts), int(n_sub))
    xr = np.vstack([np.asarray(case.x0, dtype=float),
                    accumulate(step, case.x0, [u_cmd.reshape(1, -1), F[:N].reshape(1, -1)], [p], name="replay")[0].T])
    x_opt = np.asarray(sol.value(X), dtype=float).T
    traj = Trajectory(t=np.arange(N + 1) * case.Ts, x=xr, u=np.append(u_cmd, u_cmd[-1]), x_ref=ref,
                      F_load=F, status="ok" if np.all(np.isfinite(xr)) else "diverged",
                      message=f"case {case.number} preview optimum, IPOPT {ret}")
    return TrackingBound(
        case=case.number, window_start=case.window_start, duration=case.duration, status=status,
        message=f"IPOPT {ret} after {iters} iterations", rms_m=_window_rms(xr[:, 0], ref, k0),
        guess_rms_m=_window_rms(guess.x[:, 0], ref, k0),
        replay_deviation_m=float(np.max(np.abs(xr[:, 0] - x_opt[:, 0]))),
        at_limit_fraction=at_limit_fraction(u_cmd[k0:], true.u_max), iterations=iters, wall_s=wall, trajectory=traj)

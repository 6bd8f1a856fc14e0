"""Metrics of a closed-loop run: tracking error in the case's window, peaks over the run.

A diverged run has ``diverged = True`` and every metric ``None`` (JSON ``null``), never
NaN: a number that is not a measurement must not look like one.

Logged signals whose names end in ``_hat`` are parameter estimates (the convention of
the adaptive controllers); their final values are reported in ``estimates``.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import TYPE_CHECKING, Any, Mapping

import numpy as np

if TYPE_CHECKING:
    from .cases import Case
    from .simulation import Trajectory

#: Suffix of logged columns that hold parameter estimates.
ESTIMATE_SUFFIX = "_hat"

METRIC_UNITS = {
    "rms_error_m": "m",
    "max_abs_error_m": "m",
    "peak_voltage_V": "V",
    "peak_current_A": "A",
    "peak_pressure_Pa": "Pa",
}


def _opt_float(name: str, v: float | None) -> float | None:
    if v is None:
        return None
    v = float(v)
    if not math.isfinite(v):
        raise ValueError(f"RunMetrics: {name} = {v!r} is not finite (a diverged run has None)")
    return v


@dataclass(frozen=True)
class RunMetrics:
    """Metrics of one run.

    Attributes
    ----------
    case : int
        Case number.
    controller : str
        Controller name.
    status, message : str
        The trajectory's outcome (``"ok"`` or ``"diverged"``) and its message.
    diverged : bool
        Whether the run diverged (then all metrics are ``None``).
    rms_error_m, max_abs_error_m : float or None
        RMS and maximum of ``|x_e - x_ed|`` over the metric window [m].
    peak_voltage_V : float or None
        ``max |u|`` of the commanded voltage over the whole run [V].
    peak_current_A, peak_pressure_Pa : float or None
        ``max |i_e|`` [A] and ``max |P_e|`` [Pa] over the whole run.
    window_start_s : float
        Start of the metric window [s].
    estimates : mapping
        Final value of every logged ``*_hat`` column (empty when there are none or the
        run diverged).
    """

    case: int
    controller: str
    status: str
    message: str
    diverged: bool
    rms_error_m: float | None
    max_abs_error_m: float | None
    peak_voltage_V: float | None
    peak_current_A: float | None
    peak_pressure_Pa: float | None
    window_start_s: float
    estimates: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for name in METRIC_UNITS:
            value = _opt_float(name, getattr(self, name))
            if self.diverged and value is not None:
                raise ValueError(f"RunMetrics: {name} = {value!r} given for a diverged run")
            if not self.diverged and value is None:
                raise ValueError(f"RunMetrics: {name} is missing for a run that did not diverge")
            object.__setattr__(self, name, value)
        est = {k: _opt_float(f"estimates[{k!r}]", v) for k, v in dict(self.estimates).items()}
        object.__setattr__(self, "estimates", est)

    def to_dict(self) -> dict[str, Any]:
        """A JSON-ready dict (``None`` for missing metrics)."""
        d = asdict(self)
        d["estimates"] = dict(self.estimates)
        return d


#: A command counts as at the bus limit within this fraction of ``u_max``.
AT_LIMIT = 1e-3


def at_limit_fraction(u: np.ndarray, u_max: float) -> float:
    """Fraction of the commands ``u`` at the bus limit ``+-u_max`` (within :data:`AT_LIMIT`)."""
    return float(np.mean(np.abs(np.asarray(u, dtype=float)) >= u_max * (1 - AT_LIMIT)))


def compute_metrics(traj: "Trajectory", case: "Case", controller: str = "") -> RunMetrics:
    """The :class:`RunMetrics` of ``traj`` run on ``case``.

    Parameters
    ----------
    traj : Trajectory
        A closed-loop trajectory on ``case`` (same samples).
    case : Case
        Supplies the metric window.
    controller : str
        Controller name for the report.
    """
    if traj.t.shape != case.t.shape:
        raise ValueError(f"trajectory has {traj.t.size} samples, case {case.number} has {case.t.size}")
    common = dict(case=case.number, controller=controller, status=traj.status, message=traj.message,
                  window_start_s=float(case.window_start))
    if traj.diverged:
        return RunMetrics(diverged=True, rms_error_m=None, max_abs_error_m=None, peak_voltage_V=None,
                          peak_current_A=None, peak_pressure_Pa=None, **common)
    e = (traj.x[:, 0] - traj.x_ref)[case.window]
    estimates = {k: float(v[-1]) for k, v in traj.extra.items() if k.endswith(ESTIMATE_SUFFIX)}
    return RunMetrics(
        diverged=False,
        rms_error_m=float(np.sqrt(np.mean(e**2))),
        max_abs_error_m=float(np.max(np.abs(e))),
        peak_voltage_V=float(np.max(np.abs(traj.u))),
        peak_current_A=float(np.max(np.abs(traj.x[:, 4]))),
        peak_pressure_Pa=float(np.max(np.abs(traj.x[:, 2]))),
        estimates=estimates,
        **common,
    )

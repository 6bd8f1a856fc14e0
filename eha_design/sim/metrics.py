"""Metrics of a closed-loop run: tracking, effort and chatter in the case's window, peaks over the run.

A diverged run has ``diverged = True`` and every metric ``None`` (JSON ``null``), never
NaN: a number that is not a measurement must not look like one.

RMS tracking error alone rewards a controller that bangs the drive's rails, so every
run also reports, over the same window, how it gets there (:func:`effort_metrics`):
the share of samples with the voltage at the bus limit, the RMS sample-to-sample voltage
change, the RMS current (copper loss ~ R_e i^2) and the share of the voltage's power
above :data:`HF_CUTOFF_HZ`. A run that is not deployable is flagged in ``status``
(:func:`effort_flags`): ``saturating`` (at the limit more than :data:`AT_LIMIT_FLAG` of
the window), ``chattering`` (the voltage's content above the cutoff over :data:`HF_FLAG`
of ``u_max`` RMS) or
``oscillating`` (a sustained limit cycle: a line of the current's spectrum that the
reference does not have, above :data:`OSC_AMPLITUDE` of ``i_max`` in both halves of the
window); after those, ``not_tracking`` (the RMS error above :data:`TRACKING_FLAG` of the
reference's half range). Only ``ok`` is a clean run.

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
    from .trajectory import Trajectory

#: Suffix of logged columns that hold parameter estimates.
ESTIMATE_SUFFIX = "_hat"


def estimate_names(traj: "Trajectory") -> list[str]:
    """The logged columns that are parameter estimates (``*_hat``)."""
    return [k for k in traj.extra if k.endswith(ESTIMATE_SUFFIX)]

METRIC_UNITS = {
    "rms_error_m": "m",
    "max_abs_error_m": "m",
    "peak_voltage_V": "V",
    "peak_current_A": "A",
    "peak_pressure_Pa": "Pa",
    "at_limit_fraction": "1",
    "du_rms_V": "V",
    "i_rms_A": "A",
    "hf_share": "1",
    "hf_rms_V": "V",
    "error_hf_share": "1",
}
#: The voltage's power above this frequency counts as chatter: the references of the
#: cases have their content below ~50 Hz, the piston mode is at ~550 Hz.
HF_CUTOFF_HZ = 250.0
#: Flags (see the module docstring): at the limit more than 2 % of the window ...
AT_LIMIT_FLAG = 0.02
#: ... the voltage's content above the cutoff larger than 5 % of u_max RMS (13.5 V on a 270 V
#: bus; white sensor noise through a smooth controller stays at a few volts, a command that
#: bangs between the rails reaches ~u_max). An absolute measure: the *share* of the power
#: above the cutoff is near 1 for any controller holding still, whose command is noise alone.
HF_FLAG = 0.05
#: ... a spectral line of the current, absent from the reference, above 10 % of i_max.
OSC_AMPLITUDE = 0.10
#: A line counts as the reference's when the reference has at least this share of its peak
#: power within OSC_BINS bins of it.
OSC_REFERENCE_SHARE = 1e-3
OSC_BINS = 2
#: ... and the RMS error over the window above this share of the reference's half range: the
#: loop does not follow the reference at all (a plant whose motor never turned was "ok").
TRACKING_FLAG = 0.3
STATUSES = ("ok", "saturating", "chattering", "oscillating", "not_tracking", "diverged")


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
    at_limit_fraction : float or None
        Share of the window's commands at the bus voltage (:func:`at_limit_fraction`).
    du_rms_V : float or None
        RMS of the command's sample-to-sample change over the window [V].
    i_rms_A : float or None
        RMS motor current over the window [A].
    hf_share, hf_rms_V : float or None
        Share of the command's AC power above :data:`HF_CUTOFF_HZ`, and the RMS of that part [V].
    error_hf_share : float or None
        Share of the tracking error's power above :data:`HF_CUTOFF_HZ` (:func:`error_hf_share`):
        near 1 when the error is the piston mode ringing, near 0 when it follows the reference.
    flags : tuple of str
        What makes the run not clean (``status`` is the first, or ``ok``), in words.
    sensors : str
        The sensor profile of the run; ``seed``: its noise seed.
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
    at_limit_fraction: float | None = None
    du_rms_V: float | None = None
    i_rms_A: float | None = None
    hf_share: float | None = None
    hf_rms_V: float | None = None
    error_hf_share: float | None = None
    hf_cutoff_hz: float = HF_CUTOFF_HZ
    flags: tuple[str, ...] = ()
    sensors: str = "ideal"
    seed: int = 0
    estimates: Mapping[str, float] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if self.status not in STATUSES:
            raise ValueError(f"RunMetrics: status = {self.status!r} not in {STATUSES}")
        object.__setattr__(self, "flags", tuple(self.flags))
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
        d["flags"] = list(self.flags)
        return d

    @property
    def clean(self) -> bool:
        """Neither diverged nor flagged."""
        return self.status == "ok"


#: A command counts as at the bus limit within this fraction of ``u_max``.
AT_LIMIT = 1e-3


def at_limit_fraction(u: np.ndarray, u_max: float) -> float:
    """Fraction of the commands ``u`` at the bus limit ``+-u_max`` (within :data:`AT_LIMIT`)."""
    return float(np.mean(np.abs(np.asarray(u, dtype=float)) >= u_max * (1 - AT_LIMIT)))


def effort_metrics(traj: "Trajectory", case: "Case", u_max: float) -> dict[str, float]:
    """Effort and chatter of the commands over the case's metric window.

    ``at_limit_fraction``, ``du_rms_V`` (RMS of ``u[k+1] - u[k]``), ``i_rms_A``,
    ``hf_share``: the share of the mean-removed command's power (periodogram) above
    :data:`HF_CUTOFF_HZ` (0 for a constant command), and ``hf_rms_V``, the RMS of that part.
    """
    w = case.window
    u = np.asarray(traj.u, dtype=float)[w]
    i = np.asarray(traj.x, dtype=float)[w, 4]
    return {
        "at_limit_fraction": at_limit_fraction(u, u_max),
        "du_rms_V": float(np.sqrt(np.mean(np.diff(u) ** 2))) if u.size > 1 else 0.0,
        "i_rms_A": float(np.sqrt(np.mean(i**2))),
        **_power_above(u, case.Ts, HF_CUTOFF_HZ),
    }


def _power_above(u: np.ndarray, Ts: float, f_c: float) -> dict[str, float]:
    """Share and RMS of the part of ``u - mean(u)`` above ``f_c``."""
    ac = u - np.mean(u)
    share = _share_above(ac, Ts, f_c)
    return {"hf_share": share, "hf_rms_V": float(np.sqrt(share * np.mean(ac**2)))}


def _share_above(x: np.ndarray, Ts: float, f_c: float) -> float:
    """Share of the power of ``x`` above ``f_c`` (Parseval on the one-sided rfft spectrum:
    every bin twice but DC and, for an even length, Nyquist); 0 for a zero ``x``."""
    spec = np.abs(np.fft.rfft(x)) ** 2
    spec[1:(x.size + 1) // 2] *= 2.0
    total = float(np.sum(spec))
    if total <= 0.0:
        return 0.0
    return float(np.sum(spec[np.fft.rfftfreq(x.size, Ts) > f_c]) / total)


def error_hf_share(e: np.ndarray, Ts: float, f_c: float = HF_CUTOFF_HZ) -> float:
    """Share of the power of the tracking error ``e`` (its mean included: an offset is error
    too) above ``f_c``; 0 for a zero error.

    Why: the cases' references lie below ~50 Hz and the piston mode near 550 Hz, so this
    says which of the two an RMS error is made of. Measured on Case 1 with the shipped
    gains (typical sensors; ideal within 0.005): 0.965 of the VDC's 2.89 um, 0.884 of the
    PID's 2.94 um, 0.928 of the RSMC's 2.86 um, its spectrum peaking at 547-555 Hz in the
    bursts after each reversal: the friction-undamped piston mode, not the tracking of
    the 1 Hz sine, sets the three controllers' common floor."""
    return _share_above(np.asarray(e, dtype=float), Ts, f_c)


def oscillation(traj: "Trajectory", case: "Case", i_max: float) -> tuple[float, float] | None:
    """``(frequency [Hz], amplitude [A])`` of a sustained limit cycle of the current, or ``None``.

    A limit cycle is a spectral line of the motor current that is in both halves of the
    window, at the same frequency, above :data:`OSC_AMPLITUDE` ``i_max`` in amplitude, and
    that the reference's spectrum does not have (a current that follows the reference's
    own periodicity is tracking, not oscillating).
    """
    w = np.flatnonzero(case.window)
    if w.size < 64:
        return None
    halves = np.array_split(w, 2)
    n = min(h.size for h in halves)
    lines = []
    for h in halves:
        h = h[:n]
        i = np.asarray(traj.x, dtype=float)[h, 4]
        amp = 2.0 * np.abs(np.fft.rfft(i - np.mean(i))) / n
        r = np.asarray(traj.x_ref, dtype=float)[h]
        ref = np.abs(np.fft.rfft(r - np.mean(r))) ** 2
        amp[0] = 0.0
        k = int(np.argmax(amp))
        lo, hi = max(0, k - OSC_BINS), k + OSC_BINS + 1
        in_reference = ref.max() > 0 and ref[lo:hi].max() >= OSC_REFERENCE_SHARE * ref.max()
        lines.append((k, float(amp[k]), in_reference))
    (k1, a1, r1), (k2, a2, r2) = lines
    f = np.fft.rfftfreq(n, case.Ts)
    if abs(k1 - k2) <= OSC_BINS and min(a1, a2) > OSC_AMPLITUDE * i_max and not (r1 or r2):
        return float(f[k1]), float(min(a1, a2))
    return None


def effort_flags(effort: Mapping[str, float], osc: tuple[float, float] | None,
                 u_max: float, tracking: tuple[float, float] | None = None) -> list[tuple[str, str]]:
    """``(status, words)`` for each reason the run is not clean, the effort's first (most
    serious first), then ``tracking`` = ``(RMS error, the reference's half range)`` [m] when the
    error is above :data:`TRACKING_FLAG` of the range: a run flagged for its command keeps
    that status, and a quiet loop that does not move is no longer clean."""
    out = []
    if osc is not None:
        out.append(("oscillating", f"sustained oscillation of the current at {osc[0]:.4g} Hz, "
                                   f"{osc[1]:.3g} A amplitude"))
    if effort["hf_rms_V"] > HF_FLAG * u_max:
        out.append(("chattering", f"{effort['hf_rms_V']:.3g} V RMS of the voltage above {HF_CUTOFF_HZ:g} Hz "
                                  f"(more than {HF_FLAG * 100:g} % of u_max; RMS increment "
                                  f"{effort['du_rms_V']:.3g} V)"))
    if effort["at_limit_fraction"] > AT_LIMIT_FLAG:
        out.append(("saturating", f"voltage at its limit {effort['at_limit_fraction'] * 100:.1f} % of the "
                                  f"window (more than {AT_LIMIT_FLAG * 100:g} %)"))
    if tracking is not None and tracking[1] > 0 and tracking[0] > TRACKING_FLAG * tracking[1]:
        out.append(("not_tracking", f"RMS error {tracking[0] * 1e3:.3g} mm, {tracking[0] / tracking[1] * 100:.0f} % "
                                    f"of the reference's half range {tracking[1] * 1e3:.3g} mm (more than "
                                    f"{TRACKING_FLAG * 100:g} %)"))
    return out


def compute_metrics(traj: "Trajectory", case: "Case", controller: str = "",
                    plant: Any = None) -> RunMetrics:
    """The :class:`RunMetrics` of ``traj`` run on ``case``.

    Parameters
    ----------
    traj : Trajectory
        A closed-loop trajectory on ``case`` (same samples).
    case : Case
        Supplies the metric window.
    controller : str
        Controller name for the report.
    plant : PlantParams, optional
        Supplies the limits ``u_max`` and ``i_max`` of the effort flags; default the
        built-in plant's.
    """
    from ..plant.params import builtin_plant

    limits = plant if plant is not None else builtin_plant()
    if traj.t.shape != case.t.shape:
        raise ValueError(f"trajectory has {traj.t.size} samples, case {case.number} has {case.t.size}")
    common = dict(case=case.number, controller=controller, window_start_s=float(case.window_start),
                  sensors=traj.sensors, seed=traj.seed)
    if traj.diverged:
        return RunMetrics(status="diverged", message=traj.message, diverged=True, rms_error_m=None,
                          max_abs_error_m=None, peak_voltage_V=None, peak_current_A=None,
                          peak_pressure_Pa=None, **common)
    effort = effort_metrics(traj, case, limits.u_max)
    e = (traj.x[:, 0] - traj.x_ref)[case.window]
    rms = float(np.sqrt(np.mean(e**2)))
    flags = effort_flags(effort, oscillation(traj, case, limits.i_max), limits.u_max,
                         (rms, float(np.ptp(traj.x_ref)) / 2))
    status = flags[0][0] if flags else "ok"
    message = traj.message + "".join(f"; {words}" for _, words in flags)
    estimates = {k: float(traj.extra[k][-1]) for k in estimate_names(traj)}
    return RunMetrics(
        diverged=False,
        rms_error_m=rms,
        max_abs_error_m=float(np.max(np.abs(e))),
        peak_voltage_V=float(np.max(np.abs(traj.u))),
        peak_current_A=float(np.max(np.abs(traj.x[:, 4]))),
        peak_pressure_Pa=float(np.max(np.abs(traj.x[:, 2]))),
        estimates=estimates,
        status=status,
        message=message,
        flags=tuple(words for _, words in flags),
        error_hf_share=error_hf_share(e, case.Ts),
        **effort,
        **common,
    )

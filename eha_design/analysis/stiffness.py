"""Dynamic stiffness of a closed loop: how far a sinusoidal load force moves the piston.

The stiffness an aircraft actuator must hold against an oscillating load (flutter, gusts)
is a frequency response: the piston's displacement per newton of load, ``x(f) / F(f)``
(the compliance; its inverse is the dynamic stiffness). It tells what RMS errors on a
random load (Case 3) do not: at which frequencies a controller rejects the load and
where it amplifies it. Measured on li2018, the shipped gains, ``typical`` sensors
(``eha-design stiffness``): the VDC holds the piston 3.9x stiffer than the PID at 10 Hz
(0.56 against 2.18 um/kN; below that, 1 kN moves it less than the encoder's 1 um step), but
from 60 to 150 Hz its loop amplifies the load: 5.5 um/kN at 80 Hz, 1.95x
the locked pump's 2.8 um/kN, against the PID's 3.2, with 30 A of current per kN against
the PID's 4.0. That is the ring in its current on Case 3's random load (42 A RMS against
the PID's 25). Above their bandwidth all three controllers fall back to the locked pump
(3.9 um/kN at 300 Hz, and the piston mode's 15 um/kN at 500 Hz).

Measured by simulation, not by linearisation, so that the sensors, the estimators and the
controller's nonlinearity are those the loop runs: the reference is a ramp at a constant
piston speed (away from the friction's stick and Stribeck branch, so the operating point
holds still; the ramp runs from one end of the stroke towards the other, which bounds how
long a run can be and so the lowest frequency), once without load and once with
``F0 sin(2 pi f t)``, the same noise seed in both; the response is the difference of the
two runs, Fourier-projected at ``f`` over whole periods after the start-up has settled.
Beside it, the reference a controller is held against: the locked pump's compliance, the
cylinder's mass on its oil column with the motor still (the plant linearised at the ramp's
speed, :func:`locked_pump_compliance`). Above a loop's bandwidth the controller cannot act
and its compliance is the locked pump's; where it is larger, the loop amplifies the load.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ..errors import CaseError
from ..plant.drive import CURRENT_LIMIT_FRACTION, TS_DEFAULT
from ..plant.params import PlantParams

__all__ = ["StiffnessPoint", "StiffnessSweep", "dynamic_stiffness", "locked_pump_compliance", "FREQUENCIES_HZ",
           "AMPLITUDE_N", "VELOCITY_M_PER_S", "SETTLE_S"]

#: Load frequencies of the default sweep [Hz]: from the references' band to past the
#: piston mode (about 550 Hz on li2018).
FREQUENCIES_HZ = (2.0, 5.0, 10.0, 20.0, 40.0, 60.0, 80.0, 100.0, 150.0, 200.0, 300.0, 500.0)
#: Load amplitude [N]: small beside the friction (li2018: 1 kN Coulomb) and the pressure
#: limit, large beside the encoder's step (1 um at 3 um/kN).
AMPLITUDE_N = 1000.0
#: Piston speed of the ramp reference [m/s]: past the Stribeck branch of li2018 (it ends at
#: about 27 mm/s, :mod:`eha_design.analysis.piston_mode`).
VELOCITY_M_PER_S = 0.05
#: Start-up left out of the projection [s].
SETTLE_S = 0.3
#: At most this many periods, and this long [s], are projected at each frequency (fewer where
#: the stroke runs out first; at least one whole period).
MIN_PERIODS = 10
MIN_WINDOW_S = 0.2
#: Share of the stroke (``-stroke .. +stroke``) the ramp may cover.
TRAVEL_SHARE = 0.9


@dataclass(frozen=True)
class StiffnessPoint:
    """The response at one load frequency (``None``: a run diverged)."""

    f_hz: float
    compliance_m_per_N: float | None    # |x / F|
    phase_deg: float | None             # of x against F, unwrapped along the sweep
    current_A_per_N: float | None       # |i_e / F|
    locked_pump_m_per_N: float          # |x / F| with the motor held still (linearised)
    # the loaded run reached the bus voltage or the current limit while projected: the
    # response is then not the loop's small-signal one (a smaller amplitude reads it)
    limited: bool = False

    @property
    def amplification(self) -> float | None:
        """The compliance over the locked pump's: above 1, the loop amplifies the load."""
        c = self.compliance_m_per_N
        return None if c is None else c / self.locked_pump_m_per_N

    @property
    def stiffness_N_per_m(self) -> float | None:
        c = self.compliance_m_per_N
        return None if c is None or c == 0 else 1.0 / c


@dataclass(frozen=True)
class StiffnessSweep:
    controller: str
    plant: str
    sensors: str
    seed: int
    velocity_m_per_s: float
    amplitude_N: float
    points: tuple[StiffnessPoint, ...]
    position_quantum_m: float = 0.0  # the position sensor's step

    @property
    def limited(self) -> tuple[float, ...]:
        """The frequencies where the loaded run reached the bus voltage or the current limit."""
        return tuple(p.f_hz for p in self.points if p.limited)

    @property
    def unresolved(self) -> tuple[float, ...]:
        """The frequencies where the load moves the piston less than the position sensor's
        step: there the figure reads the sensor's resolution more than the loop's stiffness."""
        return tuple(p.f_hz for p in self.points if p.compliance_m_per_N is not None
                     and p.compliance_m_per_N * self.amplitude_N < self.position_quantum_m)

    @property
    def most_amplified(self) -> StiffnessPoint | None:
        """The frequency where the loop moves the piston most against the locked pump's."""
        finite = [p for p in self.points if p.compliance_m_per_N is not None]
        return max(finite, key=lambda p: p.amplification) if finite else None

    def summary(self) -> str:
        s = self.most_amplified
        if s is None:
            return f"{self.controller}: every run diverged"
        return (f"{self.controller}: the load moves the piston most against the locked pump at {s.f_hz:g} Hz: "
                f"{s.compliance_m_per_N * 1e9:.3g} um/kN ({s.stiffness_N_per_m / 1e6:.3g} N/um), "
                f"{s.amplification:.2f}x the locked pump's {s.locked_pump_m_per_N * 1e9:.3g} um/kN, with "
                f"{s.current_A_per_N * 1e3:.3g} A/kN of current")


def available_s(plant: PlantParams, velocity: float) -> float:
    """How long [s] the ramp may run after the start-up, within the stroke."""
    if velocity == 0:
        return math.inf
    return 2 * TRAVEL_SHARE * plant.stroke / abs(velocity) - SETTLE_S


def periods_at(f: float, plant: PlantParams, velocity: float) -> int:
    """Whole periods projected at ``f``: :data:`MIN_PERIODS` (or :data:`MIN_WINDOW_S`), fewer
    where the stroke runs out first."""
    want = max(MIN_PERIODS, math.ceil(MIN_WINDOW_S * f))
    return min(want, math.floor(available_s(plant, velocity) * f + 1e-9)) if velocity else want


def check_sweep(frequencies: Sequence[float], amplitude: float, velocity: float, Ts: float = TS_DEFAULT,
                plant: PlantParams | None = None, unit: str = "N") -> tuple[float, ...]:
    """The frequencies as floats, or :class:`CaseError` for a sweep that cannot be run (with
    ``plant``: a frequency whose one period does not fit in the stroke at ``velocity``);
    ``unit``: the amplitude's, for the message."""
    fs = tuple(float(f) for f in frequencies)
    if not fs:
        raise CaseError("frequencies: at least one is needed")
    nyquist = 0.5 / Ts
    for f in fs:
        if not (math.isfinite(f) and 0 < f <= 0.25 * nyquist):
            raise CaseError(f"frequency {f!r} Hz must be positive and at most a quarter of the "
                            f"sampling's Nyquist frequency ({0.25 * nyquist:g} Hz)")
    if not (math.isfinite(amplitude) and amplitude > 0):
        raise CaseError(f"amplitude = {amplitude!r} {unit} must be a positive number")
    if not math.isfinite(velocity):
        raise CaseError(f"velocity = {velocity!r} m/s must be a finite number")
    if plant is not None and unit == "N" and amplitude > plant.P_max * plant.A_e:
        # (seen: 1e6 N, five times what the cylinder holds, rated stiffer than the locked oil)
        raise CaseError(f"amplitude = {amplitude!r} N is more than the cylinder of plant {plant.source} holds, "
                        f"P_max A_e = {plant.P_max * plant.A_e:.4g} N")
    if plant is not None:
        room = available_s(plant, velocity)
        if room <= 0:
            raise CaseError(f"velocity = {velocity!r} m/s crosses the {2 * plant.stroke:g} m stroke of plant "
                            f"{plant.source} before the {SETTLE_S:g} s start-up has settled")
        for f in fs:
            if periods_at(f, plant, velocity) < 1:
                raise CaseError(f"frequency {f!r} Hz: one period takes {1 / f:.3g} s, but at {velocity:g} m/s the "
                                f"ramp crosses the stroke of plant {plant.source} in {room:.3g} s after the start-up "
                                f"(lower the speed or raise the frequency)")
    return fs


def ramp_case(plant: PlantParams, velocity: float, duration: float, load: Callable[[np.ndarray], np.ndarray],
              Ts: float, wobble: tuple[float, float] | None = None):
    """A :class:`~eha_design.sim.cases.Case` that starts at rest near one end of the stroke
    and tracks ``x_d = x_0 + velocity t`` towards the other under ``load(t)``, scored after
    :data:`SETTLE_S`; with ``wobble = (A, f)`` the reference adds ``A sin(2 pi f t)`` (with
    its derivatives: the reference's columns are ``x_d`` and its first five rates)."""
    from ..sim.cases import Case

    N = int(math.ceil(duration / Ts - 1e-9))
    t = np.arange(N + 1) * Ts
    x_start = -math.copysign(TRAVEL_SHARE * plant.stroke, velocity) if velocity else 0.0
    ref = np.zeros((N + 1, 6))
    ref[:, 0] = x_start + velocity * t
    ref[:, 1] = velocity
    if wobble is not None:
        A, f = wobble
        w = 2 * np.pi * f
        for k in range(6):  # d^k/dt^k A sin(w t) = A w^k sin(w t + k pi/2)
            ref[:, k] += A * w**k * np.sin(w * t + k * np.pi / 2)
    return Case(number=0, title=f"ramp at {velocity:g} m/s", Ts=Ts, reference=ref,
                F_load=np.asarray(load(t), dtype=float), window_start=SETTLE_S,
                x0=np.array([x_start, 0.0, 0.0, 0.0, 0.0]))


def limited(u: np.ndarray, i: np.ndarray, plant: PlantParams) -> np.ndarray:
    """Per sample, whether the command ``u`` is at the bus voltage or the current ``i`` at the
    drive's current protection (which acts from
    :data:`~eha_design.plant.drive.CURRENT_LIMIT_FRACTION` of ``i_max`` on): a response there
    is not the loop's small-signal one."""
    return (np.abs(u) >= plant.u_max * (1 - 1e-9)) | (np.abs(i) >= CURRENT_LIMIT_FRACTION * plant.i_max)


def at_limits(run, window: np.ndarray, plant: PlantParams) -> bool:
    """Whether ``run`` reached the drive's limits (:func:`limited`) within ``window``."""
    return bool(np.any(limited(run.u[window], run.x[window, 4], plant)))


def locked_pump_compliance(plant: PlantParams, f: float, velocity: float = VELOCITY_M_PER_S) -> float:
    """``|x/F|`` [m/N] at ``f`` [Hz] of the cylinder with the motor held still: the plant
    linearised at piston speed ``velocity`` (its friction slope there), reduced to
    ``(x_e, v_e, P_e)``."""
    from ..numeric.functions import linearize_plant

    A, _, E = linearize_plant(plant, x0=[0.0, velocity, 0.0, 0.0, 0.0])
    z = np.linalg.solve(2j * np.pi * f * np.eye(3) - A[:3, :3], E[:3, 0])[0]
    return float(abs(z))


def unwrapped(points: Sequence) -> tuple:
    """``points`` (dataclasses with ``f_hz`` and ``phase_deg``, frequency ascending) with their
    phases unwrapped along the sweep: a lag that grows past 180 degrees reads as such, not as
    a lead. Points without a phase (diverged) are skipped; an unordered sweep is left as it is."""
    import dataclasses

    fs = [p.f_hz for p in points]
    have = [k for k, p in enumerate(points) if p.phase_deg is not None]
    if len(have) < 2 or any(b <= a for a, b in zip(fs, fs[1:])):
        return tuple(points)
    phases = np.degrees(np.unwrap(np.radians([points[k].phase_deg for k in have])))
    out = list(points)
    for k, ph in zip(have, phases):
        out[k] = dataclasses.replace(out[k], phase_deg=float(ph))
    return tuple(out)


def projection(y: np.ndarray, t: np.ndarray, f: float) -> complex:
    """The complex amplitude of ``y``'s component at ``f`` (``y ~ Re(z exp(j 2 pi f t))``)."""
    return complex(2.0 * np.mean(y * np.exp(-2j * np.pi * f * t)))


#: The signals a sine test projects: name -> the trajectory's column.
SIGNALS = {"x": lambda r: r.x[:, 0], "i": lambda r: r.x[:, 4], "F": lambda r: r.F_load, "x_ref": lambda r: r.x_ref}


def sine_test(controller, gains, plant: PlantParams, f: float, velocity: float, profile, seed: int, Ts: float,
              load: float = 0.0, wobble: float = 0.0) -> tuple[dict[str, complex], bool] | None:
    """The ramp at ``velocity`` run twice, plain and driven at ``f`` (a load ``load sin(2 pi f t)``
    [N], or ``wobble sin(2 pi f t)`` [m] added to the reference), with the same noise seed:
    ``(z, limited)``, ``z`` the complex amplitude at ``f`` of the driven run less the plain
    one for each of :data:`SIGNALS`, over whole periods after the start-up, and ``limited``
    whether the driven run reached the drive's limits there (:func:`at_limits`); ``None``
    when a run diverged."""
    from ..sim.simulation import simulate_closed_loop

    periods = periods_at(f, plant, velocity)
    duration = SETTLE_S + periods / f
    driven_load = (lambda t: load * np.sin(2 * np.pi * f * t)) if load else np.zeros_like
    cases = [ramp_case(plant, velocity, duration, np.zeros_like, Ts),
             ramp_case(plant, velocity, duration, driven_load, Ts, (wobble, f) if wobble else None)]
    base, driven = [simulate_closed_loop(controller, plant, c, gains, sensors=profile, seed=seed) for c in cases]
    if base.diverged or driven.diverged:
        return None
    t = base.t
    w = t >= t[-1] - periods / f + 0.5 * Ts  # whole periods (to the sample), counted back from the end
    z = {name: projection(col(driven)[w] - col(base)[w], t[w], f) for name, col in SIGNALS.items()}
    return z, at_limits(driven, w, plant)


def dynamic_stiffness(controller, gains, plant: PlantParams, frequencies: Sequence[float] = FREQUENCIES_HZ,
                      amplitude: float = AMPLITUDE_N, velocity: float = VELOCITY_M_PER_S,
                      sensors=None, seed: int = 0, Ts: float = TS_DEFAULT) -> StiffnessSweep:
    """The compliance ``|x/F|``, its phase and the current ``|i_e/F|`` of ``controller`` with
    ``gains`` (a vector in ``controller.gain_names`` order) on ``plant`` at each frequency
    (see the module docstring); a diverged run gives a point of ``None``, not an error."""
    from ..controllers.sensors import load_sensors

    fs = check_sweep(frequencies, amplitude, velocity, Ts, plant)
    profile = load_sensors(sensors) if sensors is not None else controller.sensors
    points = []
    for f in fs:
        passive = locked_pump_compliance(plant, f, velocity)
        test = sine_test(controller, gains, plant, f, velocity, profile, seed, Ts, load=amplitude)
        if test is None:
            points.append(StiffnessPoint(f, None, None, None, passive))
            continue
        z, limited = test
        zx, zi = z["x"] / z["F"], z["i"] / z["F"]  # against the load's own amplitude and phase
        points.append(StiffnessPoint(f, abs(zx), math.degrees(np.angle(zx)), abs(zi), passive, limited))
    return StiffnessSweep(controller.name, plant.source, profile.name, int(seed), float(velocity),
                          float(amplitude), unwrapped(points), float(profile.signals["x_e"].quantum))

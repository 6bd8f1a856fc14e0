"""Tracking frequency response of a closed loop: its bandwidth and phase lag.

The first figures an engineer reads off a position servo are its closed-loop bandwidth
(where ``|x/x_d|`` falls to -3 dB), its phase lag, and any resonance peak. Measured here as
:mod:`eha_design.analysis.stiffness` measures the load's response, by simulation with the
controller's sensors, estimators and nonlinearity: the reference is the same ramp across
the stroke (so the piston keeps sliding past the friction's Stribeck branch), once plain
and once with a small sinusoid ``A sin(2 pi f t)`` added; the response is the difference of
the two runs' piston positions, Fourier-projected at ``f``, over the sinusoid. ``A`` shrinks
at high frequency so that the sinusoid's velocity stays within :data:`VELOCITY_SHARE` of the
ramp's speed: the piston then never reverses, and the loop keeps one operating point.

The motor must accelerate the pump for every oscillation of the piston, so the current grows
with ``f^2 A`` (:func:`inertia_current_per_m`). ``A`` also shrinks so that this current stays
within :data:`CURRENT_SHARE` of ``i_max``: the figure is then the loop's small-signal response,
not the drive's authority. Measured on li2018 (shipped gains, ``typical`` sensors): the VDC's
loop peaks at +6.7 dB at 100 Hz (no -3 dB point up to 200 Hz), the PID's at +4.7 dB at 150 Hz, and
the RSMC stays within 1 dB up to 200 Hz. The VDC's peak is the resonance that
:mod:`eha_design.analysis.stiffness` finds against a load; at it, the piston moves 2.2x the
planned amplitude, within the drive's current protection. (Held at 0.1 mm whatever the
current, all three reached the protection from 30-60 Hz on and fell to -3 dB at 41-47 Hz: the
drive's authority, not the loops'.) A point at the drive's limits is flagged
(:func:`eha_design.analysis.stiffness.at_limits`), as is one whose sinusoid is smaller than the
position sensor's step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Callable, Sequence

import numpy as np

from ..errors import CaseError
from ..plant.drive import TS_DEFAULT
from ..plant.params import PlantParams
from .stiffness import VELOCITY_M_PER_S, check_sweep, sine_test, unwrapped

__all__ = ["BandwidthPoint", "BandwidthSweep", "tracking_response", "check_amplitude", "inertia_current_per_m",
           "FREQUENCIES_HZ", "AMPLITUDE_M"]

#: Reference frequencies of the default sweep [Hz]: the cases' band (1 Hz) to past the
#: loops' bandwidths.
FREQUENCIES_HZ = (1.0, 2.0, 5.0, 10.0, 20.0, 30.0, 40.0, 60.0, 80.0, 100.0, 150.0, 200.0)
#: Largest sinusoid amplitude [m]: a hundred steps of a 1 um encoder.
AMPLITUDE_M = 1e-4
#: The sinusoid's velocity amplitude ``2 pi f A`` stays within this share of the ramp's speed.
VELOCITY_SHARE = 0.5
#: ... and the current it takes to accelerate the motor and the piston within this share of i_max.
CURRENT_SHARE = 0.3
#: The -3 dB gain.
HALF_POWER = 10 ** (-3 / 20)


@dataclass(frozen=True)
class BandwidthPoint:
    """The response at one frequency (``None``: a run diverged)."""

    f_hz: float
    amplitude_m: float            # of the reference's sinusoid
    gain: float | None            # |x / x_d|
    phase_deg: float | None       # of x against x_d (negative: x lags), unwrapped along the sweep
    current_A_per_mm: float | None
    limited: bool = False         # the run reached the drive's limits (see stiffness.at_limits)

    @property
    def gain_db(self) -> float | None:
        return None if self.gain is None or self.gain <= 0 else 20 * math.log10(self.gain)


@dataclass(frozen=True)
class BandwidthSweep:
    controller: str
    plant: str
    sensors: str
    seed: int
    velocity_m_per_s: float
    points: tuple[BandwidthPoint, ...]
    position_quantum_m: float = 0.0  # the position sensor's step

    @property
    def unresolved(self) -> tuple[float, ...]:
        """The frequencies whose sinusoid is smaller than the position sensor's step."""
        return tuple(p.f_hz for p in self.points if p.amplitude_m < self.position_quantum_m)

    def _crossing(self, value: Callable[[BandwidthPoint], float], level: float) -> float | None:
        """The first frequency where ``value`` falls below ``level``, interpolated linearly in
        ``log f`` between the two points around it (``None``: it does not in the sweep)."""
        pts = [p for p in self.points if p.gain is not None]
        for a, b in zip(pts, pts[1:]):
            va, vb = value(a), value(b)
            if va >= level > vb:
                s = (va - level) / (va - vb)
                return float(math.exp(math.log(a.f_hz) + s * (math.log(b.f_hz) - math.log(a.f_hz))))
        return None

    @property
    def bandwidth_hz(self) -> float | None:
        """Where ``|x/x_d|`` first falls below -3 dB."""
        return self._crossing(lambda p: p.gain, HALF_POWER)

    @property
    def lag90_hz(self) -> float | None:
        """Where ``x`` first lags ``x_d`` by 90 degrees."""
        return self._crossing(lambda p: p.phase_deg, -90.0)

    @property
    def peak(self) -> BandwidthPoint | None:
        pts = [p for p in self.points if p.gain is not None]
        return max(pts, key=lambda p: p.gain) if pts else None

    def summary(self) -> str:
        p = self.peak
        if p is None:
            return f"{self.controller}: every run diverged"

        top = self.points[-1].f_hz
        first = next(q for q in self.points if q.gain is not None)

        def at(v, what: str, past: bool) -> str:
            if v is not None:
                return f"{what} at {v:.3g} Hz"
            # (a sweep that starts past the level has no crossing in it: "not reached" was false)
            return (f"{what} below the sweep's first frequency, {first.f_hz:g} Hz" if past
                    else f"{what} not reached up to {top:g} Hz")

        past_3db = first.gain < HALF_POWER
        past_90 = first.phase_deg is not None and first.phase_deg < -90.0

        limited = [q.f_hz for q in self.points if q.limited]
        return (f"{self.controller}: {at(self.bandwidth_hz, '-3 dB', past_3db)}, "
                f"{at(self.lag90_hz, '90 deg of lag', past_90)}, "
                f"peak {p.gain_db:+.2g} dB at {p.f_hz:g} Hz"
                + (f"; at the drive's limits from {limited[0]:g} Hz (there the figure is the drive's "
                   "authority at this amplitude, not the loop's small-signal response)" if limited else ""))


def check_amplitude(amplitude: float, plant: PlantParams) -> None:
    """:class:`CaseError` unless the sinusoid fits well inside the stroke (a tenth of it)."""
    if amplitude > 0.1 * plant.stroke:
        raise CaseError(f"amplitude = {amplitude!r} m is more than a tenth of the {plant.stroke:g} m half stroke "
                        f"of plant {plant.source}: the ramp must keep its room")


def inertia_current_per_m(plant: PlantParams, f: float) -> float:
    """The current amplitude [A] per metre of a piston sinusoid at ``f``: the motor turns the
    pump by ``A_e x / V_p`` and holds ``m_e``'s pressure, ``(J_m A_e/V_p + V_p m_e/A_e) w^2 / K_m``
    (friction and the oil's compressibility left out: 0.13 % at 5 Hz, 0.9 % at 20 Hz on li2018)."""
    return (plant.J_m * plant.A_e / plant.V_p + plant.V_p * plant.m_e / plant.A_e) * (2 * np.pi * f) ** 2 / plant.K_m


def amplitude_at(f: float, amplitude: float, velocity: float, plant: PlantParams) -> float:
    """The sinusoid's amplitude at ``f``: ``amplitude``, or less, so that its velocity stays
    within :data:`VELOCITY_SHARE` of the ramp's speed and its current within
    :data:`CURRENT_SHARE` of ``i_max``."""
    by_current = CURRENT_SHARE * plant.i_max / inertia_current_per_m(plant, f)
    if velocity == 0:
        return min(amplitude, by_current)
    return min(amplitude, VELOCITY_SHARE * abs(velocity) / (2 * np.pi * f), by_current)


def tracking_response(controller, gains, plant: PlantParams, frequencies: Sequence[float] = FREQUENCIES_HZ,
                      amplitude: float = AMPLITUDE_M, velocity: float = VELOCITY_M_PER_S,
                      sensors=None, seed: int = 0, Ts: float = TS_DEFAULT) -> BandwidthSweep:
    """``x/x_d`` (gain and phase) and the current per mm of ``controller`` with ``gains`` (a
    vector in ``controller.gain_names`` order) on ``plant`` at each frequency (see the
    module docstring); a diverged run gives a point of ``None``, not an error."""
    from ..controllers.sensors import load_sensors

    fs = check_sweep(frequencies, amplitude, velocity, Ts, plant, unit="m")
    check_amplitude(amplitude, plant)
    profile = load_sensors(sensors) if sensors is not None else controller.sensors
    points = []
    for f in fs:
        A = amplitude_at(f, amplitude, velocity, plant)
        test = sine_test(controller, gains, plant, f, velocity, profile, seed, Ts, wobble=A)
        if test is None:
            points.append(BandwidthPoint(f, A, None, None, None))
            continue
        z, limited = test
        zx, zi = z["x"] / z["x_ref"], z["i"] / z["x_ref"]  # against the sinusoid as commanded
        points.append(BandwidthPoint(f, A, abs(zx), math.degrees(np.angle(zx)), abs(zi) * 1e-3, limited))
    return BandwidthSweep(controller.name, plant.source, profile.name, int(seed), float(velocity),
                          unwrapped(points), float(profile.signals["x_e"].quantum))

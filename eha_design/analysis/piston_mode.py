"""The piston mode against velocity: where the friction's falling Stribeck branch undamps it.

The load mass on the oil spring of the cylinder is the plant's piston mode (about 550 Hz on
li2018). Its damping is the slope of the friction law, ``dF_f/dv``, plus ``B_e``. That
slope is negative on the Stribeck branch, between the tanh smoothing velocity ``beta``
and a few ``alpha``, and it can outweigh every other damping term. Then the open-loop
mode grows while the piston passes the branch, after every velocity reversal; a
controller's error shows it as a burst at the mode frequency when the controller does
not act on it while it is still small.

The controller can act on the mode only through the motor and the pump, whose flow at
the mode frequency is small. This module measures both facts from the linearised plant
(:func:`eha_design.numeric.functions.linearize_plant`):

* the growth rate of the fastest plant mode at each piston velocity;
* the band of velocities where it grows;
* what damping it costs: the friction's most negative slope ``c`` takes a damping force
  ``|c| omega X`` on an oscillation of amplitude ``X``, that is a pressure
  ``|c| omega X / A_e``; the drive builds pressure at the mode frequency through the
  motor and pump alone (the piston held), at ``|P_e / u_e|`` pascal per volt.

The cost is linear in the amplitude: an oscillation that has grown to a micrometre takes
hundreds of volts to damp (more than the bus on li2018), one of a nanometre a fraction of a
volt. So the burst is not a floor of the drive's authority: a command that acts on the mode
early keeps it from growing. Measured on li2018, Case 1:

* the preview optimum (:mod:`eha_design.analysis.bound`, ``eha-design bound --case 1
  --duration 0.5 --window-start 0.2``, through the reversal at 0.25 s) tracks to 0.0005 um
  RMS, never at the bus voltage, with 10.5 V RMS of its command above
  :data:`~eha_design.sim.metrics.HF_CUTOFF_HZ` (under the 13.5 V chatter flag);
* the causal LQ tracker (``eha-design causal --case 1``), which knows the plant but not the
  future, reaches 0.77 um with every state measured exactly (``--sensors ideal``) and 1.88 um
  with the ``typical`` sensors only by chattering: its best settings rated ok reach 2.72 and
  2.83 um, as the shipped controllers do (2.86-2.95 um).

So a causal controller meets the burst with a high-frequency command; within the chatter
flag it tracks, with ideal sensors or typical ones, about as the shipped controllers do. A
user reads from this module how large an oscillation the bus voltage can still damp once
grown, and can compare another actuator.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ..errors import ParameterError
from ..plant.params import PlantParams

__all__ = ["PistonModePoint", "PistonModeSweep", "piston_mode_sweep", "DEFAULT_VELOCITIES"]

#: Piston velocities of the sweep [m/s]: from well inside the tanh smoothing to beyond the
#: Stribeck branch of li2018 (beta = 1 mm/s, alpha = 10 mm/s), log-spaced.
DEFAULT_VELOCITIES = tuple(float(v) for v in np.logspace(-4, np.log10(0.3), 61))


@dataclass(frozen=True)
class PistonModePoint:
    """The plant linearised at piston velocity ``v`` [m/s]."""

    v: float
    friction_slope: float  # dF_f/dv [N s/m]
    growth_rate: float     # largest real part of the modes other than the position integrator [1/s]
    frequency_hz: float    # that mode's frequency [Hz] (0 for a real mode)


@dataclass(frozen=True)
class PistonModeSweep:
    """A velocity sweep of the plant's fastest mode (:func:`piston_mode_sweep`)."""

    plant: str
    points: tuple[PistonModePoint, ...]
    A_e: float                # piston area [m^2]
    u_max: float              # bus voltage [V]
    pressure_per_volt: float  # |P_e / u_e| at the fastest mode's frequency, piston held [Pa/V]
    #: ``(v_low, v_high)`` [m/s]: where the growth rate crosses 0 below the first growing
    #: point and above the last (bisected between them and their neighbours; a growing end
    #: of the sweep is its own edge), or ``None`` when no point grows.
    band: tuple[float, float] | None = None

    @property
    def growing(self) -> tuple[PistonModePoint, ...]:
        """The points where a mode grows (growth rate > 0)."""
        return tuple(p for p in self.points if p.growth_rate > 0)

    @property
    def fastest(self) -> PistonModePoint:
        """The point of largest growth rate."""
        return max(self.points, key=lambda p: p.growth_rate)

    @property
    def steepest_fall(self) -> PistonModePoint:
        """The point of most negative friction slope."""
        return min(self.points, key=lambda p: p.friction_slope)

    @property
    def pressure_per_um(self) -> float:
        """Pressure amplitude [Pa] that damps 1 um of oscillation at the fastest mode's
        frequency against the steepest friction fall, ``|c| omega 1e-6 / A_e``."""
        c = min(self.steepest_fall.friction_slope, 0.0)
        return abs(c) * 2 * np.pi * self.fastest.frequency_hz * 1e-6 / self.A_e

    @property
    def volts_per_um(self) -> float | None:
        """Command amplitude [V] at the mode frequency that builds :attr:`pressure_per_um`;
        ``None`` when the drive's pressure authority is not a positive finite number."""
        ppv = self.pressure_per_volt
        if not (math.isfinite(ppv) and ppv > 0):
            return None
        return self.pressure_per_um / ppv

    @property
    def damped_at_most_m(self) -> float | None:
        """The largest oscillation amplitude [m] the bus voltage can damp, ``u_max`` over
        :attr:`volts_per_um` (per micrometre); ``None`` when damping costs nothing (no
        falling friction slope, or a real mode that does not oscillate) or the cost is
        undefined: there is no bound to give."""
        vpu = self.volts_per_um
        if vpu is None or not vpu > 0:
            return None
        bound = 1e-6 * self.u_max / vpu
        return bound if math.isfinite(bound) else None

    def summary(self) -> str:
        """One sentence: the band, the fastest growth and what damping a micrometre costs."""
        if self.band is None:
            return (f"no mode grows at any swept velocity "
                    f"({self.points[0].v:g} to {self.points[-1].v:g} m/s)")
        lo, hi = self.band
        f = self.fastest
        head = (f"a mode grows for piston speeds {lo * 1e3:.3g} to {hi * 1e3:.3g} mm/s "
                f"(the friction's falling branch); fastest at {f.v * 1e3:.3g} mm/s, growth rate "
                f"{f.growth_rate:.3g} 1/s")
        if self.damped_at_most_m is None:
            # A real mode (frequency 0: a mass of 1e300 kg) or no falling slope: the cost of
            # damping an oscillation, linear in its frequency, gives no bound.
            return (f"{head} at {f.frequency_hz:.0f} Hz; no damping cost follows from the "
                    f"linearised plant (the mode does not oscillate, or no friction slope falls)")
        return (f"{head} at {f.frequency_hz:.0f} Hz; damping 1 um of it takes "
                f"{self.pressure_per_um / 1e3:.3g} kPa of pressure, about {self.volts_per_um:.0f} V "
                f"of command at that frequency; within the {self.u_max:g} V bus the drive damps at most "
                f"about {self.damped_at_most_m * 1e6:.2g} um of it once grown (less costs "
                f"proportionally less: a controller that acts early keeps it small)")

    def to_dict(self) -> dict:
        """The sweep as strict JSON data (``eha-design piston-mode --json``): ``grows`` says
        whether any mode grows; an undefined quantity (:attr:`damped_at_most_m` when damping
        costs nothing) is ``None``, never NaN or infinity."""
        from dataclasses import asdict

        from ..io import strict_json_data

        return strict_json_data({
            "plant": self.plant, "grows": self.band is not None,
            "band_m_per_s": None if self.band is None else list(self.band), "fastest": asdict(self.fastest),
            "pressure_per_volt_Pa_per_V": self.pressure_per_volt, "pressure_per_um_Pa": self.pressure_per_um,
            "volts_per_um": self.volts_per_um, "damped_at_most_m": self.damped_at_most_m,
            "summary": self.summary(), "points": [asdict(q) for q in self.points]})


def piston_mode_sweep(plant: PlantParams, velocities=DEFAULT_VELOCITIES) -> PistonModeSweep:
    """The plant's fastest mode at each piston velocity in ``velocities`` [m/s].

    The plant is linearised at rest pressure, speed and current, at velocity ``v``, with a
    command beyond the dead zone (where its slope is ``m_p``). The position is a pure
    integrator of the velocity. Its zero eigenvalue says nothing of the damping, so the
    modes are those of the velocity, pressure, speed and current block.
    """
    from ..numeric.functions import linearize_plant

    v = np.asarray(velocities, dtype=float)
    if v.ndim != 1 or v.size == 0 or not np.all(np.isfinite(v)) or np.any(v < 0):
        raise ValueError("velocities must be a non-empty list of finite speeds >= 0 [m/s]")
    u_op = float(plant.b_p) + 1.0  # 1 V beyond the positive break point

    def point(vk: float) -> tuple[PistonModePoint, np.ndarray, np.ndarray]:
        A, B, _ = linearize_plant(plant, x0=[0.0, vk, 0.0, 0.0, 0.0], u0=u_op)
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(B))):
            # (m_e = 1e-320 overflowed the Jacobian and numpy raised LinAlgError)
            raise ParameterError(f"{plant.source}: the plant linearised at v = {vk:g} m/s is not "
                                 f"finite: a parameter is out of any meaningful range (the load "
                                 f"mass divides it: m_e = {plant.m_e!r})")
        ev = np.linalg.eigvals(A[1:, 1:])
        lam = ev[np.argmax(ev.real)]
        return PistonModePoint(
            v=float(vk),
            friction_slope=float(-A[1, 1] * plant.m_e - plant.B_e),  # m dv/dt = ... - B_e v - F_f(v)
            growth_rate=float(lam.real),
            frequency_hz=float(abs(lam.imag) / (2 * np.pi)),
        ), A, B

    def crossing(a: float, b: float) -> float:
        """Where the growth rate changes sign between the speeds ``a`` and ``b`` (bisection)."""
        grows_at_a = point(a)[0].growth_rate > 0
        for _ in range(40):
            m = 0.5 * (a + b)
            if (point(m)[0].growth_rate > 0) == grows_at_a:
                a = m
            else:
                b = m
        return 0.5 * (a + b)

    points = [point(float(vk))[0] for vk in np.sort(v)]
    grows = [p.growth_rate > 0 for p in points]
    band = None
    if any(grows):
        # (the grid's own first and last growing speeds were printed as the band: "grows from
        # 2.81 to 27.2 mm/s" beside a growing row at 30 mm/s)
        i, j = grows.index(True), len(grows) - 1 - grows[::-1].index(True)
        band = (points[i].v if i == 0 else crossing(points[i - 1].v, points[i].v),
                points[j].v if j == len(points) - 1 else crossing(points[j].v, points[j + 1].v))
    fastest = max(points, key=lambda p: p.growth_rate)
    A, B = point(fastest.v)[1:]
    # The drive's own pressure authority: the (P_e, w_e, i_e) block with the piston held.
    w = 2 * np.pi * fastest.frequency_hz
    try:
        ppv = float(abs(np.linalg.solve(1j * w * np.eye(3) - A[2:, 2:], B[2:])[0, 0]))
    except np.linalg.LinAlgError:  # a singular drive block at w = 0: no authority to state
        ppv = math.nan
    return PistonModeSweep(plant.source, tuple(points), float(plant.A_e), float(plant.u_max), ppv, band)

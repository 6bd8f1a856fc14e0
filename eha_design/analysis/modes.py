"""Closed-loop modes of a sampled loop: its poles, their damping, and which states take part.

A controller that rings under a load is a lightly damped closed-loop mode, and a random
load excites it wherever it lies. A control engineer reads that off the loop's poles. This
module computes them for the loop as it runs: the plant, the sensors' low-pass filters,
the drive's delay line, the estimators and the controller. It linearises the closed-loop
step (:func:`eha_design.sim.simulation.closed_loop_step_function`) with CasADi's exact
Jacobian, ``z_next ~ A z``, at the operating point of the dynamic-stiffness test
(:mod:`eha_design.analysis.stiffness`): a ramp at a constant piston speed, past the
friction's Stribeck branch, once the start-up has settled. Each eigenvalue ``lambda`` of
``A`` gives ``s = ln(lambda) / Ts``, a frequency ``|Im s| / 2 pi`` and a damping ratio
``-Re s / |s|``. Its participation factors (``|l_k r_k|`` of the left and right
eigenvectors, normalised to sum to 1) say which states make the mode up.

Two things cannot be linearised and are left out:

* quantisation and noise. A quantiser's slope is 0 between steps and infinite at them.
  Its mean slope is 1, so the readings pass through exactly; biases, low-pass filters and
  the delay stay.
* adaptation. The estimates and the composite update's states (the VDC's ``theta_hat``
  and ``composite_*`` blocks, :func:`eha_design.numeric.vdc_step.vdc_layouts`) are held
  at their values at the operating point. They move over seconds to minutes, while the
  modes of interest ring at tens to hundreds of hertz. Unfrozen, they are 69 eigenvalues
  at or next to 1 (the VDC's) that hide nothing but clutter the table: the least-squares gain's forgetting makes
  ``|lambda|`` 1.0001, and its trace cap bounds it.

Measured on li2018, ``typical`` sensors (``eha-design modes``), the VDC shipped before the flat
rates (``tests/data/vdc_ringing_79hz.json``): its least damped mode of the loop (not one of the
plant's own) is at 79 Hz with a damping ratio of 0.34. It is the motor speed and current
(participations 0.28 and 0.19, the piston position 0.16, the required current's filter 0.09).
That is the ring of its dynamic stiffness at 80 Hz (``eha-design stiffness``) and of its current
on Case 3's random load (62.5 A RMS, 59 % of its power in 50-100 Hz, against the PID's 25.5 A).
The shipped VDC's least damped mode is at 74 Hz, damping 0.57 (Case 3 at 42.2 A; README,
"Damping floor"). The plant's piston
mode (553 Hz, damping 0.01) is the cylinder's mass on its oil column. The controller
takes no part in it: the motor cannot move the pump at that frequency.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np

from ..errors import ControllerError
from ..plant.params import PlantParams
from ..plant.signals import STATE_NAMES
from .stiffness import SETTLE_S, VELOCITY_M_PER_S

__all__ = ["Mode", "ModeAnalysis", "closed_loop_modes", "check_ramp", "linearisation_profile", "frozen_states",
           "LIGHT_DAMPING", "OWN_TOL"]

#: Damping ratio below which a mode is called lightly damped (a resonance peak of more
#: than ~1.15x in the loop's response).
LIGHT_DAMPING = 0.5
#: A closed-loop pole within this share of ``|s|`` of a pole of the plant alone (its command
#: held) is the plant's own: the loop leaves it where it is (the piston mode: 0.03 %). The
#: participation of the controller's states cannot tell it: a static controller (the VDC
#: with exact rates) has none, yet moves every mode it acts on.
OWN_TOL = 0.01
#: ``|lambda|`` below this is a pure delay (a state the next sample overwrites, or all but:
#: 1e-6 a sample is gone in one): not a mode.
DEADBEAT = 1e-6
#: A pole with ``|Im s|`` below this share of ``|s|`` is real: a repeated real eigenvalue
#: splits into a pair off the axis by rounding, the more so the slower it is (``ln lambda``
#: small), measured up to ~1e-5 here; a pair 0.1 % off the axis (damping 0.9999995) rings at
#: no frequency one could see.
REAL_TOL = 1e-3
#: ``|lambda|`` up to ``1 + MARGIN`` counts as not growing (an integrator the loop does not
#: close, at 1 up to rounding, is marginal, not unstable).
MARGIN = 1e-9
#: The end of the settling run [s] in which the command must stay off the drive's limits for
#: the operating point to be a small-signal one.
LIMIT_CHECK_S = 0.1
#: The states named in a mode's line: the largest participations, at most this many.
TOP_STATES = 4


@dataclass(frozen=True)
class Mode:
    """One pole of the sampled loop (a complex pair counted once)."""

    f_hz: float              # |Im s| / (2 pi); 0 for a real mode; Nyquist for a negative real lambda
    damping: float           # -Re s / |s|: 1 a real decaying mode, < 0 a growing one
    magnitude: float         # |lambda|: < 1 decays from one sample to the next
    controller_share: float  # its participation in the controller's and sensors' states (0..1)
    states: tuple[tuple[str, float], ...]  # the states taking most part, with their participation
    plant_own: bool = False  # a pole of the plant alone, where the loop leaves it (OWN_TOL)
    nyquist: bool = False    # a negative real lambda: its sign flips every sample (f_hz = 1 / (2 Ts))

    @property
    def where(self) -> str:
        """The mode's frequency in words."""
        if self.nyquist:
            return f"{self.f_hz:.0f} Hz (Nyquist: its sign flips every sample)"
        return f"{self.f_hz:.1f} Hz" if self.oscillatory else "0 Hz (a real mode)"

    @property
    def oscillatory(self) -> bool:
        return self.f_hz > 0

    def line(self) -> str:
        parts = ", ".join(f"{n} {p:.2f}" for n, p in self.states)
        kind = ("Nyquist    " if self.nyquist else f"{self.f_hz:8.1f} Hz") if self.oscillatory else "    real   "
        own = "  the plant's own" if self.plant_own else ""
        return (f"{kind}  damping {self.damping:6.3f}  |lambda| {self.magnitude:.5f}  controller "
                f"{self.controller_share:4.2f}  ({parts}){own}")


@dataclass(frozen=True)
class ModeAnalysis:
    """The modes of one controller's loop at one operating point."""

    controller: str
    plant: str
    sensors: str
    velocity_m_per_s: float
    operating_point: str          # where it was linearised
    modes: tuple[Mode, ...]       # by frequency (real modes first, slowest first)
    frozen: tuple[str, ...]       # the adaptation states held at their values
    deadbeat: int                 # eigenvalues at 0 (pure delays), not listed
    settled: bool = True          # the loop settled on the ramp off the drive's limits
    limited_share: float = 0.0    # of the settling run's last LIMIT_CHECK_S at the drive's limits
    # the command's and the current's RMS about their trends over that stretch: a limit cycle's size;
    # infinite when the settling run diverged (null in to_dict and the JSON: no size to give)
    ripple_V: float = 0.0
    ripple_A: float = 0.0

    @property
    def growing(self) -> Mode | None:
        """The fastest-growing mode (``|lambda| > 1 +`` :data:`MARGIN`), if any."""
        worst = max(self.modes, key=lambda m: m.magnitude, default=None)
        return worst if worst is not None and worst.magnitude > 1.0 + MARGIN else None

    @property
    def stable(self) -> bool:
        """The loop settled on the ramp off the drive's limits and no mode grows there,
        estimates frozen."""
        return self.settled and self.growing is None

    @property
    def least_damped(self) -> Mode | None:
        """The least damped oscillatory mode of the loop (not the plant's own, :data:`OWN_TOL`)."""
        loop = [m for m in self.modes if m.oscillatory and not m.plant_own]
        return min(loop, key=lambda m: m.damping) if loop else None

    def summary(self) -> str:
        head = f"{self.controller}: "
        worst = self.growing
        if worst is not None:
            where = f"at {worst.where}"
            held = (f"; the loop's nonlinearity holds it to a limit cycle (over the ramp's last {LIMIT_CHECK_S:g} s "
                    f"{self.ripple_V:.3g} V and {self.ripple_A:.3g} A RMS about their trends)" if self.settled else "")
            return head + (f"UNSTABLE: linearised at {self.operating_point}, a mode {where} grows by a factor "
                           f"{worst.magnitude:.6g} a sample ({', '.join(n for n, _ in worst.states)}){held}")
        if not self.settled:
            return head + (f"NOT SETTLED: the loop reached the drive's limits ({100 * self.limited_share:.0f} % of the "
                           f"settling ramp's last {LIMIT_CHECK_S:g} s) or diverged, and no mode grows at "
                           f"{self.operating_point}: a large-signal limit cycle, not a small-signal loop")
        m = self.least_damped
        if m is None:
            return head + "stable; no oscillatory mode but the plant's own"
        word = "lightly damped" if m.damping < LIGHT_DAMPING else "damped"
        return head + (f"stable; its least damped mode is at {m.where}, damping {m.damping:.3f} ({word}; "
                       f"{', '.join(n for n, _ in m.states)})")

    def to_dict(self) -> dict:
        """The analysis as strict JSON data (:func:`eha_design.io.strict_json_data`): ``ripple_V`` and
        ``ripple_A`` are ``None`` when the settling run diverged."""
        from dataclasses import asdict

        from ..io import strict_json_data

        data = {"controller": self.controller, "plant": self.plant, "sensors": self.sensors,
                "velocity_m_per_s": self.velocity_m_per_s, "operating_point": self.operating_point,
                "stable": self.stable, "settled": self.settled,
                "limited_share": self.limited_share, "ripple_V": self.ripple_V, "ripple_A": self.ripple_A,
                "frozen": list(self.frozen), "deadbeat": self.deadbeat,
                "least_damped": None if self.least_damped is None else asdict(self.least_damped),
                "modes": [asdict(m) for m in self.modes]}
        return strict_json_data(data)


def linearisation_profile(profile):
    """``profile`` without quantisation and noise (see the module docstring); what is measured,
    biases, low-pass filters and the delay are kept."""
    from ..controllers.sensors import SensorProfile

    return SensorProfile(f"{profile.name}, linearised", {n: replace(s, quantum=0.0, noise=0.0)
                                                          for n, s in profile.signals.items()},
                         profile.delay, profile.description, profile.origin)


def frozen_states(controller) -> tuple[int, ...]:
    """The indices in the controller's state of its adaptation: the blocks ``theta_hat`` and
    ``composite_*`` of its layout (the VDC's), none for a controller without one."""
    layout = controller.aux.get("layouts", {}).get("c")
    if layout is None:
        return ()
    return tuple(layout.index(n) for block, names in layout.blocks
                 if block == "theta_hat" or block.startswith("composite_") for n in names)


def loop_state_names(controller, profile) -> tuple[str, ...]:
    """The names of the loop state ``z`` (:func:`~eha_design.sim.simulation.closed_loop_step_function`)."""
    return (STATE_NAMES + tuple(controller.state_names) + tuple(f"lowpass_{n}" for n in profile.lowpass_signals)
            + tuple(f"u_delay_{k}" for k in range(profile.delay)))


def check_ramp(plant: PlantParams, velocity: float) -> None:
    """:class:`~eha_design.errors.CaseError` unless a ramp at ``velocity`` [m/s] settles within
    the stroke of ``plant``."""
    from ..errors import CaseError
    from .stiffness import available_s

    if not math.isfinite(velocity):
        raise CaseError(f"velocity = {velocity!r} m/s must be a finite number")
    if available_s(plant, velocity) <= 0:
        raise CaseError(f"velocity = {velocity!r} m/s crosses the {2 * plant.stroke:g} m stroke of plant "
                        f"{plant.source} before the {SETTLE_S:g} s start-up has settled")


def closed_loop_modes(controller, gains, plant: PlantParams, profile=None,
                      velocity: float = VELOCITY_M_PER_S) -> ModeAnalysis:
    """The modes of ``controller``'s loop on ``plant`` (nominal and true alike) under ``profile``
    (default the controller's own), linearised on a ramp at ``velocity`` [m/s] after
    :data:`~eha_design.analysis.stiffness.SETTLE_S` (see the module docstring).

    When the loop does not settle off the drive's limits (or diverges), it is linearised at the
    last sample it spent off them, and the operating point says so (:attr:`ModeAnalysis.settled`).
    """
    _check_arguments("closed_loop_modes", controller, plant, profile)
    return _modes(controller, gains, plant, profile, velocity, False)[0]


def _check_arguments(caller: str, controller, plant, profile) -> None:
    """The project's own error, naming the argument, for a wrong one (before any work)."""
    from ..controllers.base import SampledController
    from ..controllers.sensors import check_sensor_spec
    from ..plant.params import check_plant

    if not isinstance(controller, SampledController):
        raise ControllerError(f"{caller}: controller = {controller!r} is not a SampledController "
                              "(get_controller(...))")
    check_plant(plant, f"{caller}: plant")
    check_sensor_spec(profile, f"{caller}: profile")


def damping_sensitivity(controller, gains, plant: PlantParams, profile=None,
                        velocity: float = VELOCITY_M_PER_S, compiled: bool = False) -> tuple[ModeAnalysis, "np.ndarray | None"]:
    """:func:`closed_loop_modes` and the gradient of its least damped loop mode's damping ratio
    with respect to the gain vector (``controller.gain_names`` order; ``None`` when the loop
    has no such mode): the first-order change of the eigenvalue, ``d lambda = l^H dA r / (l^H r)``
    (``l``, ``r`` its left and right eigenvectors, ``dA`` the change of the loop's Jacobian:
    CasADi's exact second derivatives), carried to ``s = ln(lambda) / Ts`` and ``-Re s / |s|``.
    The operating point is held: measured on the shipped VDC (``lambda``, ``k4``, ``k6``,
    ``omega_f``), the gradient equals central differences with the ramp re-run to 5 digits.
    What the tuner's damping floor differentiates (``TuningConfig.min_damping``); ``compiled``:
    run the settling ramp compiled by the C compiler (cached on disk), as the tuner does."""
    _check_arguments("damping_sensitivity", controller, plant, profile)
    return _modes(controller, gains, plant, profile, velocity, True, compiled)


#: The loop Jacobian's functions by (step, kept states): its value, and the gradient of a bilinear
#: form of it in the gains (the sensitivities), built once per loop.
_JACOBIANS: dict = {}


def _jacobians(step, keep: list[int], q: np.ndarray, p: np.ndarray):
    import casadi as ca

    from ..controllers.sensors import NOISE_ROWS

    key = (id(step), tuple(keep), q.tobytes(), p.tobytes())
    hit = _JACOBIANS.get(key)
    if hit is None or hit[0] is not step:
        sym = ca.SX if step.is_a("SXFunction") else ca.MX
        zs, rs, gs = sym.sym("z", step.size1_in(0)), sym.sym("r", step.size1_in(1)), sym.sym("g", step.size1_in(5))
        jac = ca.jacobian(step(zs, rs, 0.0, 0.0, np.zeros(NOISE_ROWS), gs, q, p)[0], zs)
        a, b = sym.sym("a", len(keep)), sym.sym("b", len(keep))
        kept = jac[keep, keep]
        hit = _JACOBIANS[key] = (step, ca.Function("loop_jacobian", [zs, rs, gs], [jac]),
                                 ca.Function("loop_jacobian_sensitivity", [zs, rs, gs, a, b],
                                             [ca.gradient(ca.mtimes([a.T, kept, b]), gs)]))
    return hit[1], hit[2]


#: The loop step under a linearisation profile, by (controller, profile): built once (its
#: Jacobian functions, :func:`_jacobians`, are keyed by it).
_STEPS: dict = {}


def _modes(controller, gains, plant: PlantParams, profile, velocity: float, sensitivity: bool,
           compiled: bool = False):
    import casadi as ca
    import scipy.linalg as sl

    from ..controllers.sensors import NOISE_ROWS, load_sensors
    from ..sim.simulation import (N_SUB_DEFAULT, closed_loop_step_function, compiled_loop_step, divergence_check,
                                  gain_vector, initial_loop_state, plant_sample_function, run_chunked)
    from .stiffness import limited, ramp_case

    profile = load_sensors(profile if profile is not None else (controller.sensors or "ideal"))
    check_ramp(plant, velocity)
    lin = linearisation_profile(profile)
    g = gain_vector(controller, gains)
    q = p = np.asarray(plant.as_vector(), dtype=float)
    case = ramp_case(plant, velocity, 2 * SETTLE_S, lambda t: 0.0 * t, controller.Ts)  # (its scored window unused)
    N = int(round(SETTLE_S / controller.Ts))
    R = case.reference
    zero = np.zeros((1, N))
    key = (id(controller.step), repr(lin.to_dict()))
    hit = _STEPS.get(key)
    if hit is None or hit[0] is not controller.step:
        hit = _STEPS[key] = (controller.step, closed_loop_step_function(controller, sensors=lin))
    step = hit[1]
    z0 = initial_loop_state(controller, lin, case.x0, 0.0, R[0], g, q)
    # the ramp in compiled code when asked (the tuner's floor, at every point IPOPT tries: the
    # same arithmetic); the Jacobian needs the symbolic step either way
    ramp = compiled_loop_step(controller, N_SUB_DEFAULT, lin) if compiled else step
    Z, U = run_chunked(ramp, z0, R[:N].T, zero, zero, np.zeros((NOISE_ROWS, N)), g, q, p)[:2]
    x = np.vstack([case.x0, Z[:5].T])
    u_run = U.ravel()
    off = ~limited(u_run, np.concatenate([[case.x0[4]], Z[4, :-1]]), plant)  # (the current at each command)
    finite = bool(np.all(np.isfinite(Z[:, -1]))) and not divergence_check(x, plant)
    tail = slice(N - int(round(LIMIT_CHECK_S / controller.Ts)), N)
    limited_share = float(np.mean(~off[tail])) if finite else 1.0
    settled = finite and limited_share == 0.0
    ripple = [_about_trend(v[tail]) if finite else math.inf for v in (u_run, Z[4])]
    if settled:
        z_op, r_op, where = Z[:, -1], R[N], f"the ramp at {velocity:g} m/s after {SETTLE_S:g} s"
    else:
        # At the limits the command no longer depends on the state, and a linearisation there
        # sees the limit: take the last sample the loop spent off them (of a limit cycle, one
        # between the rails), where the loop acts as it does in the small.
        ok = np.flatnonzero(off & np.concatenate([[True], np.all(np.isfinite(Z[:, :-1]), axis=0)]))
        j = int(ok[-1]) if ok.size else 0
        z_op, r_op = (z0 if j == 0 else Z[:, j - 1]), R[j]
        where = f"t = {j * controller.Ts:.4g} s of the ramp, the last sample it spent off the drive's limits"
    sym = ca.SX if step.is_a("SXFunction") else ca.MX
    frozen = {5 + k for k in frozen_states(controller)}
    keep = [k for k in range(z_op.size) if k not in frozen]
    jac, jac_sensitivity = _jacobians(step, keep, q, p)
    A = np.asarray(jac(z_op, r_op, g), dtype=float)
    names = loop_state_names(controller, lin)
    if len(names) != z_op.size:
        raise RuntimeError(f"loop state has {z_op.size} entries, its names {len(names)}")
    # The plant alone, its command held, at the same state: the poles the loop leaves where they are.
    xs = sym.sym("x", 5)
    u_op = float(z_op[-profile.delay]) if profile.delay else float(
        step(z_op, r_op, 0.0, 0.0, np.zeros(NOISE_ROWS), g, q, p)[1])
    plant_step = plant_sample_function(controller.Ts)
    A_own = np.asarray(ca.Function("plant_jacobian", [xs], [ca.jacobian(plant_step(xs, u_op, 0.0, p), xs)])(z_op[:5]))
    s_own = [np.log(complex(v)) / controller.Ts for v in np.linalg.eigvals(A_own) if abs(v) >= DEADBEAT]

    lam, left, right = sl.eig(A[np.ix_(keep, keep)], left=True, right=True)
    modes, deadbeat, index = [], 0, {}
    for k, lk in enumerate(lam):
        if abs(lk) < DEADBEAT:
            deadbeat += 1
            continue
        s = np.log(complex(lk)) / controller.Ts
        oscillatory = abs(s.imag) > REAL_TOL * abs(s)
        if oscillatory and lk.imag < 0:  # its conjugate stands for the pair
            continue
        part = np.abs(left[:, k].conj() * right[:, k])
        part = part / part.sum() if part.sum() > 0 else part
        top = np.argsort(-part)[:TOP_STATES]
        index[len(modes)] = k
        modes.append(Mode(
            f_hz=float(abs(s.imag) / (2 * math.pi)) if oscillatory else 0.0,
            damping=float(-s.real / abs(s)) if abs(s) > 0 else 0.0,
            magnitude=float(abs(lk)),
            controller_share=float(sum(part[j] for j, kk in enumerate(keep) if kk >= 5)),
            states=tuple((names[keep[j]], float(part[j])) for j in top if part[j] > 0),
            nyquist=bool(lk.real < 0 and abs(lk.imag) <= 1e-12 * abs(lk)),
            plant_own=any(abs(s - so) <= OWN_TOL * abs(s) or abs(s - so.conjugate()) <= OWN_TOL * abs(s)
                          for so in s_own),
        ))
    eig_of = {id(m): index[j] for j, m in enumerate(modes)}
    modes.sort(key=lambda m: (m.f_hz, m.magnitude))
    analysis = ModeAnalysis(controller.name, plant.source, profile.name, float(velocity), where, tuple(modes),
                            tuple(names[k] for k in sorted(frozen)), deadbeat, settled, limited_share, *ripple)
    m = analysis.least_damped
    if not sensitivity or m is None:
        return analysis, None
    k = eig_of[id(m)]
    lk, l, r = lam[k], left[:, k], right[:, k]

    def bilinear(x, y) -> np.ndarray:  # x^T dA/dg y, for real x, y
        return np.asarray(jac_sensitivity(z_op, r_op, g, x, y), dtype=float).ravel()

    # l^H dA r, split into real parts (l^H = (l_re - i l_im)^T)
    d_num = (bilinear(l.real, r.real) + bilinear(l.imag, r.imag)) + 1j * (bilinear(l.real, r.imag) - bilinear(l.imag, r.real))
    d_lam = d_num / (np.conj(l) @ r)
    s = np.log(complex(lk)) / controller.Ts
    d_s = d_lam / (lk * controller.Ts)
    d_abs = (s.real * d_s.real + s.imag * d_s.imag) / abs(s)
    return analysis, -(d_s.real * abs(s) - s.real * d_abs) / abs(s) ** 2


def _about_trend(y: np.ndarray) -> float:
    """The RMS of ``y`` about its straight-line fit (a settled ramp's signals drift slowly)."""
    k = np.arange(y.size)
    return float(np.sqrt(np.mean((y - np.polyval(np.polyfit(k, y, 1), k)) ** 2)))

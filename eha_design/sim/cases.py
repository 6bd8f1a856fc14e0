r"""The simulation cases of the seed (Section V), as data.

A :class:`Case` holds everything a closed-loop run needs besides the controller and the
plant: the reference ``x_ed`` with its first five time derivatives at every sample (the
VDC chain needs up to ``d^5 x_ed/dt^5`` through ``i_ed``'s derivative), the true load
force per sample, the sample period, the metric window and, for Case 5, how the true
plant differs from the controller's nominal one.

=====  =====================================================================  ========  ===========
case   reference ``x_ed`` [m] / load                                          duration  window
=====  =====================================================================  ========  ===========
1      ``0.02 sin(2 pi 1 t)``, no load                                        2 s       t >= 0.2 s
2      10 mm step at t = 0.1 s through a 6th-order prefilter (6 poles at       1 s       t >= 0.2 s
       ``-omega_f``, ``omega_f = 40 rad/s``)
3      Case 1 plus a random load (white noise, 2nd-order Butterworth 20 Hz,    2 s       t >= 0.2 s
       scaled to 10 kN sample standard deviation, ``default_rng(0)``)
4      ``0.01 sin(2 pi 2 t)``, no load                                        2 s       t >= 0.2 s
5      ``0.01 sin(2 pi 0.5 t) + 0.005 sin(2 pi 1.3 t) + 0.002 sin(2 pi 3.1 t)``  4 s       t >= 2 s
       with a perturbed true plant (:data:`CASE5_TRUE_PLANT_FACTORS`)
=====  =====================================================================  ========  ===========

Why the window starts at 0.2 s: the sinusoids start with a non-zero desired velocity
(``2 pi A f``) while the plant rests, so every controller has a start-up transient of a
few tens of milliseconds; 0.2 s excludes it for every case (Case 5 uses its last 2 s,
after the adaptation of an adaptive controller had time to act).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Mapping

import numpy as np

from ..errors import CaseError
from ..plant.drive import TS_DEFAULT
from ..plant.params import PARAMETER_NAMES, PlantParams

#: Bandwidth of the Case 2 prefilter: six real poles at ``-OMEGA_PREFILTER`` [rad/s].
#: Its mean delay is ``6/omega_f = 0.15 s``, the peak desired velocity 0.07 m/s for the
#: 10 mm step; the -3 dB bandwidth is ``omega_f sqrt(2^(1/6) - 1) = 14 rad/s``.
OMEGA_PREFILTER = 40.0
#: Case 3 random load: standard deviation [N], low-pass corner [Hz], filter order, seed.
CASE3_LOAD_STD = 10e3
CASE3_LOAD_CUTOFF_HZ = 20.0
CASE3_LOAD_ORDER = 2
CASE3_SEED = 0
#: Case 5: the true plant's parameters are the nominal ones multiplied by these factors.
CASE5_TRUE_PLANT_FACTORS: dict[str, float] = {
    "E_e": 0.6, "C_el": 2.0, "B_e": 2.0, "J_m": 1.2, "B_m": 1.5, "m_e": 1.3,
    "F_c": 1.5, "F_s": 1.5, "K_vis": 1.5, "R_e": 1.2,
}
#: Parameters that move together by one factor: the friction law's three forces (a worn or
#: cold seal changes them at once).
FRICTION_GROUP: tuple[str, ...] = ("F_c", "F_s", "K_vis")
#: Relative ranges (factor low, high) of an uncertain plant: the parametric uncertainty of
#: Case 5 made symmetric in the log; "F_c" stands for the whole :data:`FRICTION_GROUP`.
#: Robust tuning draws from it (log-uniform), and so does a Monte-Carlo campaign by default.
ROBUST_RANGES: dict[str, tuple[float, float]] = {
    name: (min(f, 1 / f), max(f, 1 / f)) for name, f in CASE5_TRUE_PLANT_FACTORS.items()
    if name not in FRICTION_GROUP[1:]
}
#: Start of the metric window of cases 1-4 [s] (see the module docstring).
WINDOW_START_DEFAULT = 0.2

CASE_NUMBERS = (1, 2, 3, 4, 5)


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class Case:
    """One simulation case (see the module docstring for the table).

    Attributes
    ----------
    number : int
        Case number, 1..5.
    title : str
        One-line description.
    Ts : float
        Sample period [s].
    reference : ndarray, shape (N+1, 6)
        ``x_ed [m]`` and its derivatives ``d^k x_ed/dt^k [m/s^k]``, k = 1..5, at ``t_k = k Ts``.
    F_load : ndarray, shape (N+1,)
        True load force ``F_e`` [N] at each sample (held over the sample period).
    window_start : float
        Metrics (RMS and max error) use the samples with ``t >= window_start`` [s].
    true_plant_factors : mapping
        Multiplicative changes of the true plant against the nominal one (Case 5).
    x0 : ndarray, shape (5,)
        Initial plant state (at rest).
    """

    number: int
    title: str
    Ts: float
    reference: np.ndarray
    F_load: np.ndarray
    window_start: float
    true_plant_factors: Mapping[str, float] = field(default_factory=dict)
    x0: np.ndarray = field(default_factory=lambda: np.zeros(5))

    def __post_init__(self) -> None:
        if not (math.isfinite(self.Ts) and self.Ts > 0):
            raise CaseError(f"case {self.number}: Ts = {self.Ts!r} must be positive [s]")
        ref = _frozen(self.reference)
        if ref.ndim != 2 or ref.shape[1] != 6 or ref.shape[0] < 2:
            raise CaseError(f"case {self.number}: reference has shape {ref.shape}, expected (N+1, 6)")
        if not np.all(np.isfinite(ref)):
            raise CaseError(f"case {self.number}: reference is not finite")
        F = _frozen(self.F_load)
        if F.shape != (ref.shape[0],) or not np.all(np.isfinite(F)):
            raise CaseError(f"case {self.number}: F_load has shape {F.shape}, expected ({ref.shape[0]},)")
        x0 = _frozen(self.x0)
        if x0.shape != (5,) or not np.all(np.isfinite(x0)):
            raise CaseError(f"case {self.number}: x0 = {self.x0!r} must be 5 finite numbers")
        for k, v in self.true_plant_factors.items():
            if k not in PARAMETER_NAMES:
                raise CaseError(f"case {self.number}: unknown plant parameter {k!r} in true_plant_factors")
            if not (math.isfinite(v) and v > 0):
                raise CaseError(f"case {self.number}: true_plant_factors[{k!r}] = {v!r} must be positive")
        if not (0.0 <= self.window_start < self.duration):
            raise CaseError(f"case {self.number}: window_start = {self.window_start!r} outside [0, {self.duration})")
        object.__setattr__(self, "reference", ref)
        object.__setattr__(self, "F_load", F)
        object.__setattr__(self, "x0", x0)
        object.__setattr__(self, "true_plant_factors", dict(self.true_plant_factors))

    @property
    def n_samples(self) -> int:
        """Number of sample periods ``N`` (the arrays have ``N+1`` rows)."""
        return self.reference.shape[0] - 1

    @property
    def duration(self) -> float:
        """Simulated time ``N Ts`` [s]."""
        return (self.reference.shape[0] - 1) * self.Ts

    @property
    def t(self) -> np.ndarray:
        """Sample instants ``k Ts`` [s], shape (N+1,)."""
        return np.arange(self.reference.shape[0]) * self.Ts

    @property
    def window(self) -> np.ndarray:
        """Boolean mask of the samples in the metric window."""
        # Half a sample of slack so that 0.2 s counts although 2000 * 1e-4 rounds.
        return self.t >= self.window_start - 0.5 * self.Ts

    def true_plant(self, nominal: PlantParams) -> PlantParams:
        """The true plant of this case for a nominal one (``nominal`` itself for cases 1-4)."""
        if not self.true_plant_factors:
            return nominal
        changes = {k: getattr(nominal, k) * f for k, f in self.true_plant_factors.items()}
        return nominal.replace(**changes, source=f"{nominal.source} (case {self.number} true plant)")

    def truncated(self, duration: float) -> "Case":
        """The same case cut to its first ``duration`` seconds (for short tests).

        The metric window keeps its start if it still fits; else it starts after the
        start-up transient (:data:`WINDOW_START_DEFAULT`, as for cases 1-4) if that fits, else
        at 0. (Case 5 cut to the tuner's 0.6 s horizon scored from 0 was its start-up alone:
        ~1 mm of error at the voltage limit in the first 0.1 s, the same for any gains, where
        the chatter and the tracking of 0.2-0.6 s are what the gains decide.)
        """
        n = int(round(duration / self.Ts))
        if not (1 <= n <= self.n_samples):
            raise CaseError(f"case {self.number}: duration = {duration!r} must be in (0, {self.duration}] s")
        ws = next(w for w in (self.window_start, WINDOW_START_DEFAULT, 0.0) if w < n * self.Ts)
        return Case(self.number, self.title + f" (first {n * self.Ts:g} s)", self.Ts,
                    self.reference[: n + 1], self.F_load[: n + 1], ws,
                    self.true_plant_factors, self.x0)


# --- references ---------------------------------------------------------------------------
def sinusoid_reference(t: np.ndarray, terms: list[tuple[float, float]]) -> np.ndarray:
    """``sum A sin(2 pi f t)`` and its first five derivatives, analytically; shape (len(t), 6).

    Parameters
    ----------
    t : ndarray
        Time [s].
    terms : list of (A [m], f [Hz])
        Amplitudes and frequencies.
    """
    out = np.zeros((len(t), 6))
    for A, f in terms:
        w = 2 * math.pi * f
        ph = w * t
        # d^k/dt^k sin(w t) = w^k sin(w t + k pi/2)
        for k in range(6):
            out[:, k] += A * w**k * np.sin(ph + k * math.pi / 2)
    return out


def prefiltered_step(t: np.ndarray, height: float, t_step: float, omega: float) -> np.ndarray:
    r"""A step through ``(omega/(s+omega))^6`` and its first five derivatives, closed form.

    With ``a = omega (t - t_step)`` the step response is
    ``y = height (1 - e^{-a} sum_{k=0}^{5} a^k/k!)`` and its derivative the Erlang density
    ``dy/dt = height omega a^5 e^{-a}/5!``; higher derivatives follow from Leibniz' rule on
    ``a^5 e^{-a}``. Relative degree six makes ``y`` and five derivatives continuous at the
    step (the fifth has a kink); shape (len(t), 6).
    """
    tau = np.maximum(t - t_step, 0.0)
    a = omega * tau
    ea = np.exp(-a)
    out = np.zeros((len(t), 6))
    out[:, 0] = 1.0 - ea * sum(a**k / math.factorial(k) for k in range(6))
    # d^m/da^m [a^5 e^{-a}] = e^{-a} sum_j C(m, j) (5!/(5-j)!) a^{5-j} (-1)^{m-j}
    for n in range(1, 6):
        m = n - 1
        poly = sum(math.comb(m, j) * math.perm(5, j) * a ** (5 - j) * (-1) ** (m - j)
                   for j in range(m + 1))
        out[:, n] = omega**n * ea * poly / math.factorial(5)
    out[t < t_step] = 0.0
    return height * out


def random_load(n: int, Ts: float, std: float = CASE3_LOAD_STD,
                cutoff_hz: float = CASE3_LOAD_CUTOFF_HZ, order: int = CASE3_LOAD_ORDER,
                seed: int = CASE3_SEED) -> np.ndarray:
    """Band-limited random load force, shape (n,) [N].

    Construction: ``numpy.random.default_rng(seed).standard_normal(n + n_burn)`` white
    noise, filtered by a Butterworth low-pass of ``order`` with corner ``cutoff_hz``
    (``scipy.signal.butter``, discrete-time at ``1/Ts``, ``lfilter``); the first
    ``n_burn`` = 1 s of samples are dropped so the filter is stationary at ``t = 0``; the
    result is scaled so that its sample standard deviation over the ``n`` samples is
    exactly ``std`` (its sample mean is left as drawn).

    The realisation is kept in the on-disk cache (:func:`eha_design.numeric.cache.stored`,
    keyed by the arguments and NumPy's and SciPy's versions): importing ``scipy.signal``
    alone took 1.2 s, paid by every ``tune`` (its cases are checked first) and every run of
    Case 3. The cached numbers are the computed ones to the bit (JSON keeps a float's
    shortest exact repr).
    """
    args = (int(n), float(Ts), float(std), float(cutoff_hz), int(order), int(seed))
    return _stored_load(args).copy()


@lru_cache(maxsize=8)
def _stored_load(args: tuple) -> np.ndarray:
    """:func:`random_load`'s realisation from the on-disk cache, read once a process (a
    ``tune`` asks for Case 3 four times; each read and checksum took ~25 ms), read-only."""
    from importlib.metadata import version

    from ..numeric.cache import stored

    key = [repr(args), np.__version__, version("scipy")]
    F = np.array(stored("random_load", key, lambda: {"F": _filtered_noise(*args).tolist()})["F"])
    F.flags.writeable = False
    return F


def _filtered_noise(n: int, Ts: float, std: float, cutoff_hz: float, order: int, seed: int) -> np.ndarray:
    """:func:`random_load`'s computation."""
    from scipy import signal

    n_burn = int(round(1.0 / Ts))
    w = np.random.default_rng(seed).standard_normal(n + n_burn)
    b, a = signal.butter(order, cutoff_hz, btype="low", fs=1.0 / Ts)
    y = signal.lfilter(b, a, w)[n_burn:]
    return y * (std / np.std(y))


# --- the cases ------------------------------------------------------------------------------
def _case1() -> Case:
    t = np.arange(int(round(2.0 / TS_DEFAULT)) + 1) * TS_DEFAULT
    return Case(1, "x_ed = 0.02 sin(2 pi t) m, no load, 2 s", TS_DEFAULT,
                sinusoid_reference(t, [(0.02, 1.0)]), np.zeros(len(t)), WINDOW_START_DEFAULT)


def _case2() -> Case:
    t = np.arange(int(round(1.0 / TS_DEFAULT)) + 1) * TS_DEFAULT
    return Case(2, f"10 mm step at 0.1 s through 6 poles at -{OMEGA_PREFILTER:g} rad/s, 1 s",
                TS_DEFAULT, prefiltered_step(t, 0.01, 0.1, OMEGA_PREFILTER), np.zeros(len(t)),
                WINDOW_START_DEFAULT)


def _case3() -> Case:
    c1 = _case1()
    F = random_load(c1.n_samples + 1, TS_DEFAULT)
    return Case(3, "case 1 with a random load (10 kN std, 20 Hz low-pass, seed 0), 2 s", TS_DEFAULT,
                c1.reference, F, WINDOW_START_DEFAULT)


def _case4() -> Case:
    t = np.arange(int(round(2.0 / TS_DEFAULT)) + 1) * TS_DEFAULT
    return Case(4, "x_ed = 0.01 sin(4 pi t) m, no load, 2 s", TS_DEFAULT,
                sinusoid_reference(t, [(0.01, 2.0)]), np.zeros(len(t)), WINDOW_START_DEFAULT)


def _case5() -> Case:
    t = np.arange(int(round(4.0 / TS_DEFAULT)) + 1) * TS_DEFAULT
    ref = sinusoid_reference(t, [(0.01, 0.5), (0.005, 1.3), (0.002, 3.1)])
    return Case(5, "three sinusoids, perturbed true plant (E_e x0.6, C_el x2, ...), 4 s", TS_DEFAULT,
                ref, np.zeros(len(t)), 2.0, CASE5_TRUE_PLANT_FACTORS)


_BUILDERS = {1: _case1, 2: _case2, 3: _case3, 4: _case4, 5: _case5}


def get_case(n: int | str) -> Case:
    """The seed's simulation case ``n`` (1..5) as a :class:`Case`.

    Raises
    ------
    CaseError
        ``n`` is not a known case.
    """
    try:
        key = int(n)
    except (TypeError, ValueError):
        key = None
    if key not in _BUILDERS or (isinstance(n, float) and n != key):
        raise CaseError(f"unknown case {n!r} (known: {', '.join(map(str, CASE_NUMBERS))})")
    return _BUILDERS[key]()

"""Sensor and drive models: what the controller reads, and when its command is applied.

A :class:`SensorProfile` says, per measured signal (:data:`SIGNALS`, the controller's
``y``): whether it is measured, the quantisation step, the standard deviation of white
noise, a constant bias, and an optional first-order anti-alias low-pass; and, for the
whole loop, the computation delay in samples between the measurement and the voltage
the drive applies. Profiles are TOML files (``data/sensors_<name>.toml`` for the
built-in ``ideal`` and ``typical``)::

    delay = 1                     # samples between measurement and applied voltage
    [x_e]
    quantum = 1e-6                # m
    [v_e]
    measured = false
    [P_e]
    noise = 3e4                   # Pa (standard deviation)
    lowpass_hz = 3000

A reading is formed in the order a real sensor chain forms it: the true signal passes
the low-pass (the transducer's and the anti-alias filter's bandwidth), then noise and
bias are added (so ``noise`` *is* the standard deviation of the sampled reading, as a
datasheet states it), then the ADC or the encoder quantises it. An unmeasured signal
reads 0: a controller that needs it must estimate it (:mod:`eha_design.controllers.estimator`).

Noise is an input of the simulation, not a random call inside it: :func:`noise_inputs`
draws ``NOISE_ROWS x N`` numbers from ``numpy.random.default_rng(seed)``, so a seed gives
the same run, and the tuner differentiates through a loop whose noise is just data.
Quantisation has no useful derivative (zero almost everywhere); the tuning surrogate
(``smooth=True``) replaces it by its additive-noise model, a uniform error of one step's
width (variance ``q^2 / 12``) drawn from the second block of noise rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

import casadi as ca
import numpy as np

from .base import MEASUREMENT_NAMES
from ..errors import EHAInputError, parse_input_text, read_input_text
from ..profiles import BUILTIN_PROFILES, DEFAULT_PROFILE

SIGNALS = MEASUREMENT_NAMES
#: Unit of each signal (and of its quantum, noise and bias).
SIGNAL_UNITS = {"x_e": "m", "v_e": "m/s", "P_e": "Pa", "w_e": "rad/s", "i_e": "A", "F_e": "N"}
#: Rows of the noise input per sample: standard normal for each signal, then uniform on
#: [-1/2, 1/2] for each signal (the quantisation surrogate of the tuner).
NOISE_ROWS = 2 * len(SIGNALS)
#: Upper bound of the computation delay [samples]: beyond it no sampled loop of this plant
#: is worth simulating (10 samples = 1 ms at 10 kHz, a quarter period of the piston mode).
MAX_DELAY = 10
_FIELDS = ("measured", "quantum", "noise", "bias", "lowpass_hz")
_TOP_KEYS = ("description", "delay")


class SensorError(EHAInputError, ValueError):
    """A sensor profile (or profile file) is malformed or out of range."""


@dataclass(frozen=True)
class SignalSensor:
    """The sensor of one signal.

    Attributes
    ----------
    measured : bool
        Whether the controller receives this signal at all.
    quantum : float
        Quantisation step (encoder resolution, ADC LSB) in the signal's unit; 0: none.
    noise : float
        Standard deviation of white noise on the sampled reading; 0: none.
    bias : float
        Constant offset of the reading.
    lowpass_hz : float
        Corner of a first-order low-pass before sampling [Hz]; 0: none.
    """

    measured: bool = True
    quantum: float = 0.0
    noise: float = 0.0
    bias: float = 0.0
    lowpass_hz: float = 0.0

    @property
    def ideal(self) -> bool:
        return self.measured and not (self.quantum or self.noise or self.bias or self.lowpass_hz)

    @property
    def variance(self) -> float:
        """The variance of the reading's error: the noise's, and the quantiser's as a uniform
        error one step wide (``q^2 / 12``, the tuner's model of it); 0 for an exact reading."""
        return self.noise**2 + self.quantum**2 / 12


@dataclass(frozen=True)
class SensorProfile:
    """Sensors of every signal and the computation delay (see the module docstring)."""

    name: str
    signals: Mapping[str, SignalSensor]
    delay: int = 0
    description: str = ""
    origin: str = field(default="<python>", compare=False)

    def __post_init__(self) -> None:
        where = self.origin
        sig = dict(self.signals)
        for key in sig:
            if key not in SIGNALS:
                raise SensorError(f"{where}: unknown signal [{key}] (signals: {', '.join(SIGNALS)})")
        full = {}
        for name in SIGNALS:
            s = sig.get(name, SignalSensor())
            if not isinstance(s, SignalSensor):
                raise SensorError(f"{where}: [{name}] = {s!r} is not a SignalSensor")
            if not isinstance(s.measured, bool):
                raise SensorError(f"{where}: {name}.measured = {s.measured!r} must be true or false")
            for f in _FIELDS[1:]:
                v = getattr(s, f)
                if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
                    raise SensorError(f"{where}: {name}.{f} = {v!r} is not a finite number")
                if f != "bias" and v < 0:
                    raise SensorError(f"{where}: {name}.{f} = {v!r} must be >= 0 [{_unit(name, f)}]")
            full[name] = s
        if isinstance(self.delay, bool) or not isinstance(self.delay, int):
            raise SensorError(f"{where}: delay = {self.delay!r} must be a whole number of samples")
        if not 0 <= self.delay <= MAX_DELAY:
            raise SensorError(f"{where}: delay = {self.delay!r} must be within 0..{MAX_DELAY} samples")
        if not isinstance(self.description, str):
            raise SensorError(f"{where}: description = {self.description!r} must be a string")
        object.__setattr__(self, "signals", full)

    # --- what it is --------------------------------------------------------------------
    @property
    def measured(self) -> tuple[str, ...]:
        """The signals the controller receives."""
        return tuple(n for n in SIGNALS if self.signals[n].measured)

    @property
    def unmeasured(self) -> tuple[str, ...]:
        return tuple(n for n in SIGNALS if not self.signals[n].measured)

    @property
    def ideal(self) -> bool:
        """Every signal measured exactly, no delay: the loop of the proof."""
        return self.delay == 0 and all(s.ideal for s in self.signals.values())

    @property
    def lowpass_signals(self) -> tuple[str, ...]:
        return tuple(n for n in self.measured if self.signals[n].lowpass_hz > 0)

    @property
    def n_states(self) -> int:
        """States the profile adds to the loop: one per low-pass, one per sample of delay."""
        return len(self.lowpass_signals) + self.delay

    def scaled(self, noise: float = 1.0, delay: int | None = None, name: str | None = None) -> "SensorProfile":
        """A copy with every noise level multiplied by ``noise`` and the delay replaced
        (the robustness variants of a profile)."""
        sig = {n: replace(s, noise=s.noise * noise) for n, s in self.signals.items()}
        d = self.delay if delay is None else delay
        label = name or f"{self.name} (noise x{noise:g}, delay {d})"
        return SensorProfile(label, sig, d, self.description, self.origin)

    def summary(self) -> str:
        """One line: what is measured, and how."""
        parts = []
        for n in SIGNALS:
            s = self.signals[n]
            if not s.measured:
                parts.append(f"{n} not measured")
                continue
            bits = [f"q {s.quantum:g}" if s.quantum else "", f"sd {s.noise:g}" if s.noise else "",
                    f"bias {s.bias:g}" if s.bias else "", f"lp {s.lowpass_hz:g} Hz" if s.lowpass_hz else ""]
            bits = [b for b in bits if b]
            parts.append(f"{n} {' '.join(bits) + ' ' + SIGNAL_UNITS[n] if bits else 'exact'}")
        return f"{self.name}: " + "; ".join(parts) + f"; delay {self.delay} sample(s)"

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready description (for ``metrics.json`` and reports)."""
        return {"name": self.name, "delay": self.delay,
                "signals": {n: {f: getattr(s, f) for f in _FIELDS} for n, s in self.signals.items()}}

    # --- files ----------------------------------------------------------------------------
    def to_toml(self) -> str:
        """TOML text that :func:`load_sensors` reads back to an equal profile."""
        lines = [f"# sensor profile {_toml_str(self.name)[1:-1]}"]  # escaped: a newline would end the comment
        if self.description:
            lines.append(f"description = {_toml_str(self.description)}")
        lines.append(f"delay = {self.delay}  # samples between measurement and applied voltage")
        for n in SIGNALS:
            s = self.signals[n]
            lines += ["", f"[{n}]", f"measured = {'true' if s.measured else 'false'}"]
            lines += [f"{f} = {getattr(s, f)!r}  # [{_unit(n, f)}]" for f in _FIELDS[1:]]
        return "\n".join(lines) + "\n"

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], name: str, origin: str) -> "SensorProfile":
        signals = {}
        for key, value in data.items():
            if key in _TOP_KEYS:
                continue
            if key not in SIGNALS:
                raise SensorError(f"{origin}: unknown key {key!r} (top-level keys: {', '.join(_TOP_KEYS)}; "
                                  f"signal tables: {', '.join(SIGNALS)})")
            if not isinstance(value, dict):
                raise SensorError(f"{origin}: {key} = {value!r} must be a table [{key}]")
            for f in value:
                if f not in _FIELDS:
                    raise SensorError(f"{origin}: unknown key {key}.{f} (keys: {', '.join(_FIELDS)})")
            signals[key] = SignalSensor(**value)
        return cls(name, signals, data.get("delay", 0), data.get("description", ""), origin)


def _unit(signal: str, f: str) -> str:
    return "Hz" if f == "lowpass_hz" else SIGNAL_UNITS[signal]


def _toml_str(s: str) -> str:
    """``s`` as a TOML basic string: quote and backslash escaped, and the control
    characters, which TOML does not allow unescaped in a string (a newline ends it)."""
    s = s.replace("\\", "\\\\").replace('"', '\\"')
    return '"' + "".join(f"\\u{ord(ch):04x}" if ord(ch) < 0x20 or ord(ch) == 0x7F else ch for ch in s) + '"'


def _parse(text: str, name: str, origin: str) -> SensorProfile:
    data = parse_input_text(text, origin, "sensor profile", SensorError)
    if not data:  # (every key has a default, the exact reading: an empty file would be `ideal`)
        raise SensorError(f"{origin}: the sensor profile is empty; give its signals and delay "
                          f"(as eha_design/data/sensors_typical.toml does), or --sensors ideal for exact readings")
    return SensorProfile.from_mapping(data, name, origin)


def check_sensor_spec(value: Any, where: str) -> None:
    """:class:`SensorError` naming ``where`` unless ``value`` is what :func:`load_sensors`
    takes: a built-in name, a file path, a :class:`SensorProfile` or ``None``."""
    import os

    if value is not None and not isinstance(value, (str, os.PathLike, SensorProfile)):
        raise SensorError(f"{where} = {value!r} is not a sensor profile (a name: {', '.join(BUILTIN_PROFILES)}; "
                          "a file path; a SensorProfile; or None)")


def load_sensors(spec: "str | Path | SensorProfile | None" = None) -> SensorProfile:
    """A profile from a built-in name (``ideal``, ``typical``), a TOML path, or a profile.

    ``None`` gives :data:`DEFAULT_PROFILE`.
    """
    if isinstance(spec, SensorProfile):
        return spec
    spec = DEFAULT_PROFILE if spec is None else spec
    if str(spec) in BUILTIN_PROFILES:
        fname = f"sensors_{spec}.toml"
        text = resources.files("eha_design").joinpath("data", fname).read_text(encoding="utf-8")
        return _parse(text, str(spec), f"eha_design/data/{fname}")
    path = Path(spec)
    if not path.suffix and not path.exists():
        raise SensorError(f"--sensors {spec}: not a built-in profile ({', '.join(BUILTIN_PROFILES)}) "
                          "nor an existing file")
    return _parse(read_input_text(path, "sensor profile", SensorError), path.stem, str(path))


# --- numbers ----------------------------------------------------------------------------
def noise_inputs(n: int, seed: int) -> np.ndarray:
    """``NOISE_ROWS x n`` noise samples of run ``seed``: standard normal rows, then uniform
    on [-1/2, 1/2]. The profile scales them; the same seed gives the same numbers whatever
    the profile, so a run under ``typical`` and one under its doubled noise share a draw."""
    if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
        raise SensorError(f"seed = {seed!r} must be a whole number >= 0")
    rng = np.random.default_rng(int(seed))
    half = len(SIGNALS)
    out = np.empty((2 * half, n))
    # drawn in place, the same numbers as standard_normal((half, n)) then uniform(-0.5, 0.5,
    # (half, n)) (uniform is low + (high - low) * random(): r - 0.5 exactly), without the copy
    rng.standard_normal(out=out[:half])
    rng.random(out=out[half:])
    out[half:] -= 0.5
    return out


def lowpass_coefficient(f_hz: float, Ts: float) -> float:
    """The per-sample coefficient ``a`` of ``y_f += a (y - y_f)`` for a corner ``f_hz``
    (the exact discretisation of a first-order lag sampled at ``Ts``)."""
    return 1.0 - math.exp(-2.0 * math.pi * f_hz * Ts)


def measure(profile: SensorProfile, y_true, s, w, Ts: float, smooth: bool = False):
    """The readings of one sample, symbolically: ``(y_meas[6], s_next)``.

    ``y_true``: the true signals (:data:`SIGNALS`); ``s``: the low-pass states (the previous
    filtered values of :attr:`SensorProfile.lowpass_signals`, in that order); ``w``: this
    sample's column of :func:`noise_inputs`. Exact signals pass through untouched, so the
    ``ideal`` profile adds no operation to the loop.
    """
    half = len(SIGNALS)
    out, s_next = [], []
    k_lp = 0
    for k, name in enumerate(SIGNALS):
        sen = profile.signals[name]
        if not sen.measured:
            out.append(0 * y_true[k])
            continue
        y = y_true[k]
        if sen.lowpass_hz > 0:
            a = lowpass_coefficient(sen.lowpass_hz, Ts)
            y = s[k_lp] + a * (y - s[k_lp])
            s_next.append(y)
            k_lp += 1
        if sen.noise:
            y = y + sen.noise * w[k]
        if sen.bias:
            y = y + sen.bias
        if sen.quantum:
            q = sen.quantum
            y = y + q * w[half + k] if smooth else q * ca.floor(y / q + 0.5)
        out.append(y)
    return ca.vertcat(*out), (ca.vertcat(*s_next) if s_next else None)


def initial_sensor_state(profile: SensorProfile, y0: np.ndarray) -> np.ndarray:
    """Low-pass states at ``t = 0``: settled on the true initial signals."""
    idx = [SIGNALS.index(n) for n in profile.lowpass_signals]
    return np.asarray(y0, dtype=float)[idx]

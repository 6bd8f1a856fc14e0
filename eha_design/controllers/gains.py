"""Gain sets and gains files (JSON), checked against each controller's gain specification.

A gains file is one JSON object::

    {
      "controller": "pid",
      "source": "how the numbers were obtained",
      "gains": {"Kp_x": 95.3, "Ki_x": 2380.0, ...},
      "cases": [1, 3], "plant": "li2018", "seed": 0, "cost": 1.2e-5,
      "status": "converged", "options": {"derivatives": "filter"}
    }

``controller`` and ``gains`` are required; the other keys (:data:`METADATA_KEYS`) are
optional; any other key is an error. The gain names are the controller's symbols
(``lambda, k1..k7`` for VDC), exactly, no more and no less.

Which names a controller has, and which of them must be positive, is a
:class:`GainSpec`, registered once per controller by :func:`register_gain_spec`
(the controllers in :mod:`eha_design.controllers` register theirs when imported).
"""

from __future__ import annotations

import json
import math
import os
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, Mapping, Sequence

from ..errors import GainsError, OutputError, parse_input_text, read_input_text
from ..io import atomic_write_text, check_output_file
from ..plant.signals import MEASUREMENT_NAMES

#: Optional top-level keys of a gains file and the JSON types they accept.
METADATA_KEYS: dict[str, tuple[type, ...]] = {
    "source": (str,),
    "cases": (list,),
    "plant": (str,),
    "seed": (int,),
    "cost": (int, float, type(None)),
    "status": (str,),
    "options": (dict,),
}
_REQUIRED_KEYS = ("controller", "gains")
#: Gains of the estimators any controller may be wrapped with (:mod:`eha_design.controllers.estimator`),
#: name -> (default, unit): every controller's gains file may give them, none must.
ESTIMATOR_GAINS: dict[str, tuple[float, str]] = {"omega_v": (1000.0, "rad/s")}
#: The model observer's gain (:mod:`eha_design.controllers.model_observer`): ``L_<estimate>_<reading>``
#: for the measured signals, every one in every spec, default 0 (all 0: designed for the plant and
#: sensors of the run, :func:`~eha_design.controllers.model_observer.observer_gain`), of any sign.
OBSERVER_GAIN_NAMES: tuple[str, ...] = tuple(f"L_{e}_{m}" for e in MEASUREMENT_NAMES for m in MEASUREMENT_NAMES)
#: The observers a controller may read through (a gains file's ``options.observer``, any controller).
OBSERVERS: tuple[str, ...] = ("model",)
#: The VDC's build options a gains file records in ``options`` because its gains were made for
#: the loop they build (:func:`eha_design.controllers.vdc.vdc_controller`); every command that
#: runs a file builds the controller with them (:func:`build_options`).
BUILD_OPTIONS: tuple[str, ...] = ("derivatives", "flat_rates")
#: What else a gains file's ``options`` may hold: how its gains were made, as the tuner records
#: it (:func:`eha_design.tuning.tuner`'s metadata). Any other key is refused: a misspelt build
#: option (``derivative``) would otherwise be ignored and change the run unseen.
RECORD_OPTIONS: tuple[str, ...] = ("robust", "max_iter", "iterations", "cost_start", "sensors", "noise_seeds",
                                   "increment_weight", "current_weight", "validation_seeds", "min_damping",
                                   "hf_weight", "hf_max", "at_limit_max", "wall_time_s")
#: Every key a gains file's ``options`` may hold (``observer``: :data:`OBSERVERS`).
OPTION_KEYS: tuple[str, ...] = (*BUILD_OPTIONS, "observer", *RECORD_OPTIONS)


def is_flat_share(k: Any) -> bool:
    """Whether ``k`` is a share of the flat rates (``flat_rates``): a number in [0, 1]."""
    return not isinstance(k, bool) and isinstance(k, (int, float)) and 0 <= k <= 1


def build_options(gains: "GainSet", derivatives: str | None = None) -> dict[str, Any]:
    """The controller options ``gains``' file records (:data:`BUILD_OPTIONS`), for
    :func:`eha_design.controllers.get_controller`: ``{}`` for a controller other than the VDC.
    ``derivatives`` overrides the file's mode; the flat rates feed the command filters, so
    they go with the filter mode only (exact rates need none)."""
    if gains.controller != "vdc":
        return {}
    recorded = gains.metadata.get("options", {})
    opts = {k: recorded[k] for k in BUILD_OPTIONS if k in recorded}
    # (derivatives is checked on loading, GainSpec.options; the share here, where the file is known)
    k = opts.get("flat_rates", 0.0)
    if not is_flat_share(k):
        raise GainsError(f"{gains.origin}: options.flat_rates = {k!r} must be a number in [0, 1]")
    if derivatives is not None:
        opts["derivatives"] = derivatives
    if opts.get("derivatives", "filter") != "filter":
        opts.pop("flat_rates", None)
    return opts


def needs_observer_gain(values: Mapping[str, float]) -> bool:
    """Whether gain values leave the model observer's gain to be designed: every entry 0 (the
    default; an observer with no correction would be the model run open loop)."""
    return all(float(values.get(n, 0.0)) == 0.0 for n in OBSERVER_GAIN_NAMES)
_RULES = ("pos", "nonneg", "real", "share")


@dataclass(frozen=True)
class GainSpec:
    """The gains a controller takes.

    Attributes
    ----------
    controller : str
        Controller name (``"pid"``, ``"rsmc"``, ``"vdc"``).
    names : tuple of str
        Gain symbols, in the order of the controller's gain vector ``g``.
    rules : mapping
        ``name -> "pos" | "nonneg" | "real" | "share"`` (> 0, >= 0, any finite, in [0, 1]);
        default ``"pos"``.
    units : mapping
        ``name -> unit`` for messages and reports (optional).
    default_file : str or None
        File name in ``eha_design/data`` holding the default gains.
    defaults : mapping
        ``name -> value`` for gains a file may omit (e.g. VDC's adaptation constants,
        which default to the design file's); all other gains are required.
    below : tuple of (str, str)
        Pairs ``(lo, hi)`` of gains where ``lo < hi`` must hold (VDC: the projection bounds
        ``a_<p> < b_<p>`` of Definition 1); the exported code checks them too.
    options : mapping
        ``key -> allowed values`` of the gains file's ``options`` that choose how the
        controller is built (VDC: ``derivatives``); other option keys are records only.
    """

    controller: str
    names: tuple[str, ...]
    rules: Mapping[str, str] = field(default_factory=dict)
    units: Mapping[str, str] = field(default_factory=dict)
    default_file: str | None = None
    defaults: Mapping[str, float] = field(default_factory=dict)
    below: tuple[tuple[str, str], ...] = ()
    options: Mapping[str, tuple] = field(default_factory=dict)

    def __post_init__(self) -> None:
        if not self.controller or not isinstance(self.controller, str):
            raise GainsError(f"GainSpec: controller = {self.controller!r} must be a non-empty string")
        names = tuple(self.names)
        if len(set(names)) != len(names) or not names:
            raise GainsError(f"GainSpec {self.controller}: names = {names!r} must be distinct and non-empty")
        # Every controller may be wrapped with the estimators, so every spec has their gains,
        # with defaults: no gains file has to name them.
        names += tuple(n for n in ESTIMATOR_GAINS if n not in names)
        names += tuple(n for n in OBSERVER_GAIN_NAMES if n not in names)
        object.__setattr__(self, "units", {**{n: u for n, (_, u) in ESTIMATOR_GAINS.items()}, **dict(self.units)})
        object.__setattr__(self, "defaults", {**{n: v for n, (v, _) in ESTIMATOR_GAINS.items()},
                                              **{n: 0.0 for n in OBSERVER_GAIN_NAMES}, **dict(self.defaults)})
        object.__setattr__(self, "rules", {**{n: "real" for n in OBSERVER_GAIN_NAMES}, **dict(self.rules)})
        object.__setattr__(self, "options", {"observer": OBSERVERS, **dict(self.options)})
        for k, rule in self.rules.items():
            if k not in names:
                raise GainsError(f"GainSpec {self.controller}: rule for unknown gain {k!r}")
            if rule not in _RULES:
                raise GainsError(f"GainSpec {self.controller}: rules[{k!r}] = {rule!r} not in {_RULES}")
        object.__setattr__(self, "names", names)
        object.__setattr__(self, "rules", {n: self.rules.get(n, "pos") for n in names})
        object.__setattr__(self, "units", dict(self.units))
        for k in self.defaults:
            if k not in names:
                raise GainsError(f"GainSpec {self.controller}: default for unknown gain {k!r}")
        object.__setattr__(self, "defaults", dict(self.defaults))
        below = tuple((str(lo), str(hi)) for lo, hi in self.below)
        for pair in below:
            for k in pair:
                if k not in names or self.rules[k] != "real":
                    raise GainsError(f"GainSpec {self.controller}: below pair {pair!r}: {k!r} is not a "
                                     "gain of rule 'real'")
        object.__setattr__(self, "below", below)
        object.__setattr__(self, "options", {k: tuple(v) for k, v in self.options.items()})

    def check_set(self, origin: str, values: Mapping[str, float], options: Mapping[str, Any]) -> None:
        """:class:`GainsError` unless the checked ``values`` keep every :attr:`below` pair in
        order and ``options`` (a gains file's) hold allowed values of :attr:`options`."""
        for lo, hi in self.below:
            if not values[lo] < values[hi]:
                raise GainsError(f"{origin}: gains.{lo} = {values[lo]!r} must be below gains.{hi} = "
                                 f"{values[hi]!r} (bounds need {lo} < {hi})")
        for key, allowed in self.options.items():
            if key in options and options[key] not in allowed:
                raise GainsError(f"{origin}: options.{key} = {options[key]!r} must be one of "
                                 f"{', '.join(map(str, allowed))}")

    def check(self, origin: str, key: str, value: Any) -> float:
        """``value`` as a float if it is a valid value of gain ``key``, else :class:`GainsError`."""
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise GainsError(f"{origin}: gains.{key} = {value!r} is not a number")
        # messages show the value as written (a NumPy scalar as the float it is)
        raw, value = (value if type(value) in (int, float) else float(value)), float(value)
        if not math.isfinite(value):
            raise GainsError(f"{origin}: gains.{key} = {raw!r} is not a finite number")
        rule = self.rules[key]
        unit = f" [{self.units[key]}]" if key in self.units else ""
        if rule == "pos" and value <= 0:
            raise GainsError(f"{origin}: gains.{key} = {raw!r} must be positive{unit}")
        if rule == "nonneg" and value < 0:
            raise GainsError(f"{origin}: gains.{key} = {raw!r} must be >= 0{unit}")
        if rule == "share" and not 0 <= value <= 1:
            raise GainsError(f"{origin}: gains.{key} = {raw!r} must be in [0, 1]")
        return value


_SPECS: dict[str, GainSpec] = {}


def register_gain_spec(spec: GainSpec, replace: bool = False) -> None:
    """Make ``spec`` the gain specification of ``spec.controller``.

    Registering a different spec under a taken name needs ``replace=True`` (so that two
    modules cannot silently disagree about a controller's gains).
    """
    old = _SPECS.get(spec.controller)
    if old is not None and old != spec and not replace:
        raise GainsError(f"gain spec for controller {spec.controller!r} is already registered")
    _SPECS[spec.controller] = spec


def gain_spec(controller: str, origin: str = "<python>") -> GainSpec:
    """The registered :class:`GainSpec` of ``controller`` (loading its module if needed)."""
    if controller in _SPECS:
        return _SPECS[controller]
    # A registered controller's spec (a plug-in such as vdc is imported on the way).
    from .registry import available_controllers, registered_gain_spec

    spec = registered_gain_spec(controller)
    if spec is None:
        known = ", ".join(sorted(set(_SPECS) | set(available_controllers()))) or "none"
        raise GainsError(f"{origin}: controller = {controller!r} is not a known controller "
                         f"(known: {known})")
    return spec


@dataclass(frozen=True)
class GainSet:
    """A validated set of gains for one controller.

    Parameters
    ----------
    controller : str
        Controller name; its :class:`GainSpec` decides the valid names and signs.
    values : mapping
        ``gain name -> value`` (SI units of the controller's gains).
    metadata : mapping
        Optional keys of :data:`METADATA_KEYS` (``source``, ``cases``, ``plant``, ...).
    origin : str
        Where the set came from (a file path), used in error messages; not compared.
    """

    controller: str
    values: Mapping[str, float]
    metadata: Mapping[str, Any] = field(default_factory=dict)
    origin: str = field(default="<python>", compare=False)

    def __post_init__(self) -> None:
        if not isinstance(self.controller, str):
            raise GainsError(f"{self.origin}: controller = {self.controller!r} is not a string")
        spec = gain_spec(self.controller, self.origin)
        if not isinstance(self.values, Mapping):
            raise GainsError(f"{self.origin}: gains = {self.values!r} is not an object of name: value")
        for key in self.values:
            if key not in spec.names:
                raise GainsError(f"{self.origin}: gains.{key} is not a gain of controller "
                                 f"{self.controller!r} (its gains: "
                                 f"{', '.join(n for n in spec.names if n not in OBSERVER_GAIN_NAMES)}, and the "
                                 f"observer's L_<estimate>_<reading>)")
        missing = [k for k in spec.names if k not in self.values and k not in spec.defaults]
        if len(missing) == 1:
            raise GainsError(f"{self.origin}: gains.{missing[0]} is missing (controller "
                             f"{self.controller!r} needs {', '.join(n for n in spec.names if n not in OBSERVER_GAIN_NAMES)})")
        if missing:  # name what is missing, not all that is needed
            raise GainsError(f"{self.origin}: {len(missing)} gains of controller {self.controller!r} are missing: "
                             f"{', '.join(missing)} (the shipped file, or one written by `eha-design tune`, has them all)")
        values = {k: spec.check(self.origin, k, self.values[k] if k in self.values else spec.defaults[k])
                  for k in spec.names}
        meta = dict(self.metadata)
        for key, value in meta.items():
            if key not in METADATA_KEYS:
                raise GainsError(f"{self.origin}: unknown key {key!r} (allowed: controller, gains, "
                                 f"{', '.join(METADATA_KEYS)})")
            types = METADATA_KEYS[key]
            if isinstance(value, bool) or not isinstance(value, types):
                raise GainsError(f"{self.origin}: {key} = {value!r} has the wrong type "
                                 f"(expected {' or '.join(t.__name__ for t in types)})")
        if "cases" in meta and not all(isinstance(c, int) and not isinstance(c, bool) for c in meta["cases"]):
            raise GainsError(f"{self.origin}: cases = {meta['cases']!r} must be a list of case numbers")
        if isinstance(meta.get("cost"), float) and not math.isfinite(meta["cost"]):
            raise GainsError(f"{self.origin}: cost = {meta['cost']!r} is not finite (use null)")
        for key in meta.get("options", {}):
            if key not in OPTION_KEYS:
                import difflib

                near = difflib.get_close_matches(key, OPTION_KEYS, n=1)
                raise GainsError(f"{self.origin}: unknown key options.{key}"
                                 + (f" (did you mean options.{near[0]}?)" if near else
                                    f" (allowed: {', '.join(OPTION_KEYS)})"))
        spec.check_set(self.origin, values, meta.get("options", {}))
        object.__setattr__(self, "values", values)
        object.__setattr__(self, "metadata", meta)

    @property
    def spec(self) -> GainSpec:
        """The controller's :class:`GainSpec`."""
        return gain_spec(self.controller)

    def vector(self, names: Sequence[str] | None = None) -> list[float]:
        """The values in the order of ``names`` (default: the spec's order without the
        estimators' and the observer's gains, i.e. the ``g`` of the controller built without estimators; a
        controller's own order is ``controller.gain_names``)."""
        if names is None:
            names = [n for n in self.spec.names if n not in ESTIMATOR_GAINS and n not in OBSERVER_GAIN_NAMES]
        missing = [n for n in names if n not in self.values]
        if missing:
            raise GainsError(f"{self.origin}: no gain {missing[0]!r} in this {self.controller} gain set")
        return [self.values[n] for n in names]

    def replace(self, **values: float) -> "GainSet":
        """A copy with some gains changed (validated again)."""
        return GainSet(self.controller, {**self.values, **values}, self.metadata, self.origin)

    def with_metadata(self, **metadata: Any) -> "GainSet":
        """A copy with metadata keys added or changed."""
        return GainSet(self.controller, self.values, {**self.metadata, **metadata}, self.origin)

    def to_dict(self) -> dict[str, Any]:
        """The JSON object of a gains file."""
        out: dict[str, Any] = {"controller": self.controller}
        if "source" in self.metadata:
            out["source"] = self.metadata["source"]
        # the observer's gain only when it has one (all 0: designed when run; no file then lists 36 zeros)
        none = needs_observer_gain(self.values)
        out["gains"] = {k: v for k, v in self.values.items() if not (none and k in OBSERVER_GAIN_NAMES)}
        out.update({k: v for k, v in self.metadata.items() if k != "source"})
        return out

    def to_json(self) -> str:
        """Gains-file text that :func:`load_gains` reads back to an equal object."""
        return json.dumps(self.to_dict(), indent=2) + "\n"

    def write(self, path: str | Path) -> Path:
        """Write :meth:`to_json` to ``path`` atomically (:class:`~eha_design.errors.OutputError`,
        before writing, when ``path`` is a folder or cannot be written)."""
        if not isinstance(path, (str, os.PathLike)):
            raise OutputError(f"GainSet.write: path = {path!r} is not a file name")
        check_output_file(path, f"GainSet.write: path = {str(path)!r}")
        return atomic_write_text(path, self.to_json())

    @classmethod
    def from_dict(cls, data: Any, origin: str = "<mapping>") -> "GainSet":
        """Build from a gains-file object (checks required and unknown top-level keys)."""
        if not isinstance(data, dict):
            raise GainsError(f"{origin}: a gains file must hold one JSON object, got {type(data).__name__}")
        for key in _REQUIRED_KEYS:
            if key not in data:
                raise GainsError(f"{origin}: missing key {key!r}")
        for key in data:
            if key not in _REQUIRED_KEYS and key not in METADATA_KEYS:
                raise GainsError(f"{origin}: unknown key {key!r} (allowed: controller, gains, "
                                 f"{', '.join(METADATA_KEYS)})")
        if not isinstance(data["gains"], dict):
            raise GainsError(f"{origin}: gains = {data['gains']!r} is not an object of name: value")
        meta = {k: v for k, v in data.items() if k not in _REQUIRED_KEYS}
        return cls(data["controller"], data["gains"], meta, origin)


def load_gains(path: str | Path) -> GainSet:
    """Read and validate a gains file.

    Raises
    ------
    GainsError
        The file cannot be read, is not JSON, or has a bad key or value (the message
        names the file, the key and the value).
    """
    path = Path(path)
    data = parse_input_text(read_input_text(path, "gains file", GainsError), path, "gains file", GainsError, "json")
    return GainSet.from_dict(data, origin=str(path))


def builtin_gains(file_name: str) -> GainSet:
    """A gains file shipped in ``eha_design/data`` by file name (e.g. ``"pid_default.json"``)."""
    try:
        text = resources.files("eha_design").joinpath("data", file_name).read_text(encoding="utf-8")
    except (FileNotFoundError, OSError):
        raise GainsError(f"no built-in gains file {file_name!r}") from None
    return GainSet.from_dict(json.loads(text), origin=f"eha_design/data/{file_name}")


def default_gains(controller: str) -> GainSet:
    """The default gains of ``controller`` (its spec's ``default_file``)."""
    spec = gain_spec(controller)
    if spec.default_file is None:
        raise GainsError(f"controller {controller!r} has no default gains file")
    return builtin_gains(spec.default_file)

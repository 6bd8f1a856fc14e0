"""Plant parameter sets: the frozen :class:`PlantParams`, built-in sets and TOML files.

Keys are the paper's symbol names (seed eq. (1)-(4)); units are SI and listed in
:data:`PARAMETER_INFO`. Validation happens when the object is made, never later.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from dataclasses import dataclass, fields
from importlib import resources
from pathlib import Path
from typing import Any, Mapping

from ..errors import ParameterError, parse_input_text, read_input_text

#: name -> (sign rule, unit, description). Sign rules: "pos" (> 0), "nonneg" (>= 0),
#: "real" (any finite number; checked by a relation, e.g. b_n < b_p).
PARAMETER_INFO: dict[str, tuple[str, str, str]] = {
    "R_e": ("pos", "Ohm", "armature resistance"),
    "L_e": ("pos", "H", "armature inductance"),
    "K_e": ("pos", "V*s/rad", "back-EMF coefficient"),
    "K_m": ("pos", "N*m/A", "torque constant"),
    "J_m": ("pos", "kg*m^2", "moment of inertia of motor and pump"),
    "B_m": ("nonneg", "N*m*s/rad", "viscous damping of motor and pump"),
    "V_p": ("pos", "m^3/rad", "pump displacement per radian"),
    "A_e": ("pos", "m^2", "effective piston area"),
    "V_e": ("pos", "m^3", "total oil volume"),
    "E_e": ("pos", "Pa", "effective bulk modulus"),
    "C_el": ("nonneg", "m^3/(s*Pa)", "total leakage coefficient"),
    "m_e": ("pos", "kg", "load mass"),
    "B_e": ("nonneg", "N*s/m", "load viscous damping"),
    "F_c": ("nonneg", "N", "Coulomb friction"),
    "F_s": ("nonneg", "N", "maximum static friction"),
    "K_vis": ("nonneg", "N*s/m", "viscous friction coefficient"),
    "alpha": ("pos", "m/s", "Stribeck velocity"),
    "beta": ("pos", "m/s", "tanh smoothing velocity of the friction"),
    "m_p": ("pos", "-", "dead-zone slope, positive side"),
    "m_n": ("pos", "-", "dead-zone slope, negative side"),
    "b_p": ("real", "V", "dead-zone positive break point"),
    "b_n": ("real", "V", "dead-zone negative break point"),
    "u_max": ("pos", "V", "voltage saturation"),
    "i_max": ("pos", "A", "current limit"),
    "P_max": ("pos", "Pa", "pressure limit"),
    "stroke": ("pos", "m", "half stroke"),
}

PARAMETER_NAMES: tuple[str, ...] = tuple(PARAMETER_INFO)


def check_plant(value: Any, where: str, optional: bool = False) -> None:
    """:class:`~eha_design.errors.ParameterError` naming ``where`` (``"tune: plant"``) unless
    ``value`` is a :class:`PlantParams` (or, ``optional``, ``None``): a public function's
    argument checked before any work, not an AttributeError from deep inside."""
    if not (isinstance(value, PlantParams) or (optional and value is None)):
        raise ParameterError(f"{where} = {value!r} is not a PlantParams (load_plant(...), builtin_plant()"
                             + (" or None)" if optional else ")"))


def _check_number(source: str, name: str, value: Any) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ParameterError(f"{source}: {name} = {value!r} is not a number")
    value = float(value)
    if not math.isfinite(value):
        raise ParameterError(f"{source}: {name} = {value!r} is not a finite number")
    why = outside_domain(name, value)
    if why is not None:
        raise ParameterError(f"{source}: {name} = {value!r} {why}")
    return value


def outside_domain(name: str, value: float) -> str | None:
    """Why ``value`` breaks parameter ``name``'s sign rule (:data:`PARAMETER_INFO`), or ``None``."""
    rule, unit, what = PARAMETER_INFO[name]
    if rule == "pos" and not value > 0.0:
        return f"must be positive ({what}, {unit})"
    if rule == "nonneg" and not value >= 0.0:
        return f"must be >= 0 ({what}, {unit})"
    return None


@dataclass(frozen=True)
class PlantParams:
    """Parameters of the fifth-order EHA plant, SI units (see :data:`PARAMETER_INFO`).

    Parameters
    ----------
    R_e, L_e, K_e, K_m : float
        Armature resistance [Ohm], inductance [H], back-EMF coefficient [V s/rad],
        torque constant [N m/A].
    J_m, B_m, V_p : float
        Rotor inertia [kg m^2], rotor damping [N m s/rad], pump displacement per
        radian [m^3/rad].
    A_e, V_e, E_e, C_el : float
        Piston area [m^2], total oil volume [m^3], bulk modulus [Pa], leakage
        coefficient [m^3/(s Pa)].
    m_e, B_e : float
        Load mass [kg] and viscous damping [N s/m].
    F_c, F_s, K_vis, alpha, beta : float
        Stribeck friction (4): Coulomb [N], static [N], viscous [N s/m], Stribeck
        velocity [m/s], tanh velocity [m/s].
    m_p, m_n, b_p, b_n : float
        Dead zone (2) slopes [-] and break points [V]; ``b_n < b_p``.
    u_max, i_max, P_max, stroke : float
        Limits: voltage [V], current [A], pressure [Pa], half stroke [m].
    source : str
        Where the set came from (file path or built-in name); not a parameter.
    """

    R_e: float
    L_e: float
    K_e: float
    K_m: float
    J_m: float
    B_m: float
    V_p: float
    A_e: float
    V_e: float
    E_e: float
    C_el: float
    m_e: float
    B_e: float
    F_c: float
    F_s: float
    K_vis: float
    alpha: float
    beta: float
    m_p: float
    m_n: float
    b_p: float
    b_n: float
    u_max: float
    i_max: float
    P_max: float
    stroke: float
    source: str = dataclasses.field(default="<python>", compare=False)

    def __post_init__(self) -> None:
        for name in PARAMETER_NAMES:
            object.__setattr__(self, name, _check_number(self.source, name, getattr(self, name)))
        if not self.b_n < self.b_p:
            raise ParameterError(
                f"{self.source}: dead zone needs b_n < b_p, got b_n = {self.b_n!r}, b_p = {self.b_p!r}"
            )
        # (a break point beyond the bus: no voltage the drive can apply turns the motor that way)
        if not (-self.u_max < self.b_n and self.b_p < self.u_max):
            raise ParameterError(
                f"{self.source}: the dead zone must lie within the bus voltage, -u_max < b_n < b_p < u_max; "
                f"got b_n = {self.b_n!r}, b_p = {self.b_p!r}, u_max = {self.u_max!r}"
            )

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any], source: str = "<mapping>") -> "PlantParams":
        """Build from a mapping whose keys are exactly :data:`PARAMETER_NAMES`."""
        unknown = sorted(set(data) - set(PARAMETER_NAMES))
        if unknown:
            raise ParameterError(f"{source}: unknown parameter key {unknown[0]!r}")
        missing = [n for n in PARAMETER_NAMES if n not in data]
        if missing:
            raise ParameterError(f"{source}: missing parameter key {missing[0]!r}")
        return cls(**{n: data[n] for n in PARAMETER_NAMES}, source=source)

    @classmethod
    def from_toml(cls, path: str | Path) -> "PlantParams":
        """Read a plant TOML file (keys = symbol names, values in SI units)."""
        path = Path(path)
        data = parse_input_text(read_input_text(path, "plant file", ParameterError), path, "plant file",
                                ParameterError)
        return cls.from_mapping(data, source=str(path))

    def as_dict(self) -> dict[str, float]:
        """The parameters by symbol name (without ``source``)."""
        return {n: getattr(self, n) for n in PARAMETER_NAMES}

    def as_vector(self) -> list[float]:
        """The parameters in the order of :data:`PARAMETER_NAMES` (numeric functions' ``p``)."""
        return [getattr(self, n) for n in PARAMETER_NAMES]

    def replace(self, **changes: float) -> "PlantParams":
        """A copy with some parameters changed (validated again)."""
        unknown = sorted(set(changes) - set(PARAMETER_NAMES) - {"source"})
        if unknown:
            raise ParameterError(f"{self.source}: unknown parameter key {unknown[0]!r}")
        return dataclasses.replace(self, **changes)

    def to_toml(self) -> str:
        """TOML text that :meth:`from_toml` reads back to an equal object."""
        # The source is a comment: a control character (a newline above all) would end it
        # and put the rest of the name into the TOML, so those are written escaped.
        source = "".join(f"\\x{ord(ch):02x}" if ord(ch) < 0x20 or ord(ch) == 0x7F else ch for ch in self.source)
        lines = [f"# EHA plant parameters ({source}), SI units"]
        for n in PARAMETER_NAMES:
            _, unit, what = PARAMETER_INFO[n]
            lines.append(f"{n} = {getattr(self, n)!r}  # {what} [{unit}]")
        return "\n".join(lines) + "\n"


BUILTIN_PLANTS = ("li2018",)


# The dataclass restates PARAMETER_INFO's names as typed fields (for readers, IDEs and type
# checkers); the two lists must agree, in order, or nothing may run.
if tuple(f.name for f in fields(PlantParams) if f.name != "source") != PARAMETER_NAMES:
    raise RuntimeError("PlantParams' fields differ from PARAMETER_INFO's names")


def builtin_plant(name: str = "li2018") -> PlantParams:
    """A built-in parameter set by name (default ``li2018``)."""
    if name not in BUILTIN_PLANTS:
        raise ParameterError(f"unknown built-in plant {name!r} (known: {', '.join(BUILTIN_PLANTS)})")
    text = resources.files("eha_design").joinpath("data", f"{name}.toml").read_text(encoding="utf-8")
    return PlantParams.from_mapping(tomllib.loads(text), source=name)


def load_plant(spec: str | Path | None) -> PlantParams:
    """A plant from a built-in name, a TOML path, or ``None`` (the default ``li2018``)."""
    if spec is None:
        return builtin_plant()
    if str(spec) in BUILTIN_PLANTS:
        return builtin_plant(str(spec))
    return PlantParams.from_toml(spec)

"""What an export is asked to produce: :class:`ExportSpec`, validated when it is made.

Everything a user can get wrong (the gains file is for another controller, an unknown
target, a case that does not exist, a derivative mode that contradicts the one the gains
were tuned for) is rejected here, before any simulation runs or any file is written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Mapping

from ..errors import EHAInputError
from ..controllers.gains import BUILD_OPTIONS, GainSet, build_options
from ..plant.params import PlantParams

#: Export targets: a C99 library or one standalone NumPy module.
TARGETS = ("c", "python")
#: The only controller the export knows how to wrap.
CONTROLLER = "vdc"
#: Prefix of every exported symbol, file and macro (``eha_vdc_step``, ``EHA_VDC_NC``...).
PREFIX = "eha_vdc"
#: Cases whose closed loops are recorded as test vectors by default.
DEFAULT_CASES = (1, 3)
#: Largest accepted deviation of the exported controller from the simulated one (module
#: :mod:`eha_design.export.vectors` defines the measure).
TOLERANCE = 1e-9
#: Controller options the export takes from a gains file's ``options`` (the rest of that
#: object describes how the gains were tuned and does not change the controller).
_CONTROLLER_OPTION_KEYS = BUILD_OPTIONS + ("dead_zone_compensation", "friction_velocity", "Ts", "design", "observer")


class ExportError(EHAInputError, ValueError):
    """A bad export request (gains for another controller, unknown target, ...)."""


@dataclass(frozen=True)
class ExportSpec:
    """One export request.

    Parameters
    ----------
    gains : GainSet
        Gains of the VDC controller (``controller = "vdc"``).
    plant : PlantParams
        The nominal plant: the controller's ``q`` and the plant of the recorded loops.
    target : {"c", "python"}
        What to generate.
    derivatives : {"filter", "exact"} or None
        How the controller forms the rates of its required values; ``None`` takes the
        gains file's ``options.derivatives`` if it has one, else ``"filter"``. A value that
        contradicts the gains file's is an error (gains are tuned for one mode).
    cases : tuple of int
        Cases whose simulated closed loops become the test vectors.
    duration : float or None
        Cut every case to its first ``duration`` seconds (short vectors for tests);
        ``None`` records the full cases.
    sensors : str, Path or SensorProfile
        The sensors the controller is built for (:mod:`eha_design.controllers.sensors`): the exported
        step contains the estimators the profile needs (velocity observer, the drive's
        delay line), and the test vectors record the profile's readings. Default
        ``typical``: the controller as it will run on the actuator.
    seed : int
        Noise seed of the recorded loops.
    """

    gains: GainSet
    plant: PlantParams
    target: str = "c"
    derivatives: str | None = None
    cases: tuple[int, ...] = DEFAULT_CASES
    duration: float | None = None
    sensors: Any = "typical"
    seed: int = 0
    controller_options: Mapping[str, Any] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        from ..sim.cases import CASE_NUMBERS
        from ..controllers.vdc import DERIVATIVE_MODES

        if not isinstance(self.gains, GainSet):
            raise ExportError(f"gains = {self.gains!r} is not a GainSet (load it with eha_design.controllers.gains.load_gains)")
        if self.gains.controller != CONTROLLER:
            raise ExportError(f"{self.gains.origin}: controller = {self.gains.controller!r}; the export "
                              f"generates the {CONTROLLER!r} controller only (give a gains file for {CONTROLLER!r})")
        if not isinstance(self.plant, PlantParams):
            raise ExportError(f"plant = {self.plant!r} is not a PlantParams")
        if self.target not in TARGETS:
            raise ExportError(f"target = {self.target!r} is not a known target (known: {', '.join(TARGETS)})")
        file_opts = self.gains.metadata.get("options", {})
        build_options(self.gains)  # its build options checked, a bad one named with the file
        opts = {k: file_opts[k] for k in _CONTROLLER_OPTION_KEYS if k in file_opts}
        if self.derivatives is not None:
            if self.derivatives not in DERIVATIVE_MODES:
                raise ExportError(f"derivatives = {self.derivatives!r} must be one of {', '.join(DERIVATIVE_MODES)}")
            if "derivatives" in opts and opts["derivatives"] != self.derivatives:
                raise ExportError(f"derivatives = {self.derivatives!r} contradicts {self.gains.origin}, whose "
                                  f"gains were made for derivatives = {opts['derivatives']!r}")
            opts["derivatives"] = self.derivatives
        opts.setdefault("derivatives", "filter")  # a gains file's own value is checked by its GainSet
        cases = tuple(self.cases)
        if not cases:
            raise ExportError("cases = () must name at least one case")
        for c in cases:
            if isinstance(c, bool) or not isinstance(c, int) or c not in CASE_NUMBERS:
                raise ExportError(f"cases: {c!r} is not a case number (known: {', '.join(map(str, CASE_NUMBERS))})")
        if len(set(cases)) != len(cases):
            raise ExportError(f"cases = {cases!r} names a case twice")
        if self.duration is not None:
            if isinstance(self.duration, bool) or not isinstance(self.duration, (int, float)) or not (
                    math.isfinite(self.duration) and self.duration > 0):
                raise ExportError(f"duration = {self.duration!r} must be a positive number of seconds or None")
        object.__setattr__(self, "cases", cases)
        object.__setattr__(self, "controller_options", dict(opts))
        from ..controllers.sensors import load_sensors, noise_inputs

        object.__setattr__(self, "sensors", load_sensors(self.sensors))
        noise_inputs(0, self.seed)  # validates the seed

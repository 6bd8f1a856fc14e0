"""The registry entry of a controller (kept apart so controller modules can import it)."""

from __future__ import annotations

import inspect
from dataclasses import dataclass
from typing import Callable

from .base import SampledController
from ..errors import ControllerError
from .gains import GainSet, GainSpec
from ..plant.params import PlantParams


@dataclass(frozen=True)
class ControllerEntry:
    """One registered controller.

    Attributes
    ----------
    name : str
        Registry name (also ``SampledController.name`` and the gains files' ``controller``).
    factory : callable
        ``factory(**options) -> SampledController``; its keyword parameters are the
        options the controller accepts (unknown options are errors).
    gain_spec : GainSpec
        The controller's gain names and sign rules (registered with :mod:`eha_design.controllers.gains`).
    design_gains : callable, optional
        ``design_gains(plant) -> GainSet``: the documented rule that makes starting
        gains for any plant. Without it, the default gains file serves every plant.
    description : str
        One line for ``--help`` and reports.
    """

    name: str
    factory: Callable[..., SampledController]
    gain_spec: GainSpec
    design_gains: Callable[[PlantParams], GainSet] | None = None
    description: str = ""

    def __post_init__(self) -> None:
        if self.gain_spec.controller != self.name:
            raise ControllerError(f"controller entry {self.name!r}: gain spec is for {self.gain_spec.controller!r}")

    @property
    def option_names(self) -> tuple[str, ...]:
        """Keyword options the factory accepts."""
        sig = inspect.signature(self.factory)
        return tuple(n for n, p in sig.parameters.items()
                     if p.kind in (p.KEYWORD_ONLY, p.POSITIONAL_OR_KEYWORD))

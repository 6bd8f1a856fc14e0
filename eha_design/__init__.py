"""eha_design: adaptive Virtual Decomposition Control (VDC) of electro-hydrostatic actuators.

The pipeline (see the README): symbolic model (:mod:`eha_design.model`) -> VDC design
and laws -> machine-checked proof; numeric bridge (:mod:`eha_design.bridge`, the only
SymPy->CasADi crossing) -> simulation -> tuning; export of generated controller code.
"""

from .errors import CaseError, DesignError, EHAInputError, GainsError, ParameterError
from .params import PARAMETER_NAMES, PlantParams, builtin_plant, load_plant

__all__ = [
    "CaseError",
    "DesignError",
    "EHAInputError",
    "GainsError",
    "ParameterError",
    "PARAMETER_NAMES",
    "PlantParams",
    "builtin_plant",
    "load_plant",
]
__version__ = "0.1.0"

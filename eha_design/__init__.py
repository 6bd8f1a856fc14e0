"""eha_design: adaptive Virtual Decomposition Control (VDC) of electro-hydrostatic actuators.

The pipeline, one subpackage per stage (each package imports only those before it; the
layering test holds it):

=============== =====================================================================
``plant/``      parameter sets and the fifth-order EHA model, stated once in SymPy
``vdc/``        the design file, derived laws, P-function, filters, the proof, errata,
                the derivation documents
``numeric/``    the one SymPy -> CasADi bridge, the plant's generated functions, the
                VDC step generated from the derived laws
``controllers/`` the controller interface, registry, gains, vdc, pid, rsmc, open loop,
                sensors and the estimators a real actuator needs
``sim/``        the cases, the sampled-data closed loop, the metrics of a run
``tuning/``     gain tuning with IPOPT through the simulation
``analysis/``   preview-optimal bound, causal LQ reference, excitation, stiffness, bandwidth,
                closed-loop modes, python-control
``export/``     standalone C and NumPy controller code with test vectors
``report/``     the main job's report and figures
``bench/``      timings (assert nothing)
``cli/``        the ``eha-design`` command (nothing imports it)
=============== =====================================================================

The names below are the public API; each is imported on first use, so ``import
eha_design`` stays cheap (SymPy and CasADi load only when a name that needs them is used).
"""

from __future__ import annotations

import importlib

from .errors import CaseError, ControllerError, DesignError, EHAInputError, GainsError, ParameterError

#: public name -> the module that defines it (imported on first access); ``export_controller``
#: is :func:`eha_design.export.export` (the name ``eha_design.export`` is the subpackage)
_LAZY = {
    # lazy too (NumPy): the command's own interrupt handling is in place ~0.1 s sooner
    **dict.fromkeys(("PARAMETER_NAMES", "PlantParams", "builtin_plant", "load_plant"), "plant.params"),
    "load_design": "vdc.design", "derive": "vdc.design", "verify": "vdc.verification",
    "get_controller": "controllers", "shipped_gains": "controllers", "starting_gains": "controllers",
    "available_controllers": "controllers", "load_gains": "controllers.gains", "GainSet": "controllers.gains",
    "build_options": "controllers.gains",
    "load_sensors": "controllers.sensors",
    "get_case": "sim.cases", "simulate_closed_loop": "sim.simulation", "simulate_open_loop": "sim.simulation",
    "compute_metrics": "sim.metrics",
    "TuningConfig": "tuning.tuner", "tune": "tuning.tuner",
    "tracking_bound": "analysis.bound", "causal_reference": "analysis.causal",
    "dynamic_stiffness": "analysis.stiffness", "tracking_response": "analysis.bandwidth",
    "closed_loop_modes": "analysis.modes",
    "ExportSpec": "export", "export_controller": ("export", "export"),
    "write_report": "report.writer",
}

__all__ = [
    "CaseError", "ControllerError", "DesignError", "EHAInputError", "GainsError", "ParameterError",
    *_LAZY,
]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name in _LAZY:
        module, attr = _LAZY[name] if isinstance(_LAZY[name], tuple) else (_LAZY[name], name)
        value = getattr(importlib.import_module(f".{module}", __name__), attr)
        globals()[name] = value
        return value
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__():
    return sorted(set(globals()) | set(_LAZY))

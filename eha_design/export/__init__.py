"""Export of the VDC controller as standalone code (C99 library, NumPy module), proven equal
to the simulated controller by replaying its recorded closed loops.

    from eha_design.export import ExportSpec, export
    from eha_design.controllers.gains import load_gains
    from eha_design.plant.params import builtin_plant
    result = export(ExportSpec(load_gains("eha_design/data/vdc_default.json"), builtin_plant(),
                               target="c"), "out/vdc_c", check=True)
    result.status, result.message

Stages (:mod:`eha_design.export.pipeline`): make consistent
(:mod:`~eha_design.export.consistent`) -> generate functions (CasADi's C code generator,
:mod:`~eha_design.export.c`; the SX printer, :mod:`~eha_design.export.pyprinter`) -> JSON
description -> render (:mod:`~eha_design.export.c`, :mod:`~eha_design.export.python`) ->
write atomically -> optionally build and check. Test vectors: :mod:`~eha_design.export.vectors`.
Benchmark: :func:`eha_design.bench.export_step.bench_export`.
"""

from .spec import DEFAULT_CASES, PREFIX, TARGETS, TOLERANCE, ExportError, ExportSpec
from .pipeline import ExportResult, describe, export, render_files, write_tree

__all__ = [
    "DEFAULT_CASES",
    "PREFIX",
    "TARGETS",
    "TOLERANCE",
    "ExportError",
    "ExportResult",
    "ExportSpec",
    "describe",
    "export",
    "render_files",
    "write_tree",
]

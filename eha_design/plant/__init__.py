"""The plant: parameter sets (:mod:`.params`) and the fifth-order EHA model in SymPy (:mod:`.model`).

Layering: imports nothing of the package but :mod:`eha_design.errors`; never CasADi."""

"""Closed-loop simulation: the cases as data (:mod:`.cases`), the sampled-data engine
(:mod:`.simulation`) and the metrics of a run (:mod:`.metrics`).

Layering: imports :mod:`eha_design.plant`, :mod:`eha_design.numeric` and
:mod:`eha_design.controllers`; never SymPy."""

"""Closed-loop simulation: the cases as data (:mod:`.cases`), the sampled-data engine
(:mod:`.simulation`), the metrics of a run (:mod:`.metrics`), many runs as one vectorised
evaluation (:mod:`.batch`) and Monte-Carlo campaigns over a plant spread on Dask
(:mod:`.montecarlo`).

Layering: imports :mod:`eha_design.plant`, :mod:`eha_design.numeric` and
:mod:`eha_design.controllers`; never SymPy."""

"""Gain tuning with IPOPT through the sampled-data simulation (:mod:`.tuner`).

Layering: imports :mod:`eha_design.sim`, :mod:`eha_design.analysis` (the loop's modes, for the
damping floor) and everything below them; never SymPy."""

"""Gain tuning with IPOPT through the sampled-data simulation (:mod:`.tuner`).

Layering: imports :mod:`eha_design.sim` and everything below it; never SymPy."""

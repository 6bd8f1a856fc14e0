"""Where SymPy becomes CasADi: the one bridge (:mod:`.bridge`) and the plant's generated
functions, linearisation and JIT compilation (:mod:`.functions`).

Layering: imports :mod:`eha_design.plant` and :mod:`eha_design.vdc`; the only package whose
modules import both SymPy and CasADi (besides the VDC step builder, which turns the
derived laws into the controller)."""

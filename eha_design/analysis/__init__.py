"""Analyses beside the controllers: the preview-optimal bound (:mod:`.bound`), the causal
LQ reference (:mod:`.causal`), excitation of the estimates (:mod:`.excitation`), the
friction-undamped piston mode (:mod:`.piston_mode`), the dynamic stiffness and tracking
frequency response on a ramp (:mod:`.stiffness`, :mod:`.bandwidth`), the closed loop's modes
(:mod:`.modes`) and python-control interoperability (:mod:`.interop`).

Layering: imports :mod:`eha_design.sim` and everything below it; not tuning, export or report."""

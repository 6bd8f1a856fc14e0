"""Stage 1 of the export, *make consistent*: the one controller, its numbers, its functions.

The controller is built exactly as the simulation builds it
(:func:`eha_design.controllers.get_controller`), and the exported step function is that
controller's own ``step``: the same CasADi instruction list under a systematic name
(``eha_vdc_step_casadi`` in the Python target), checked instruction by instruction, so
nothing is retyped.

The C target runs that step in two parts (:func:`eha_design.numeric.hoist.split_parametric`):
``eha_vdc_prepare_casadi(g, q)``, the values that depend only on the gains and the nominal
plant (filter coefficients ``exp(-omega Ts)``, ``1/A_e``, ...), computed when the parameters are
loaded or changed, and ``eha_vdc_step_casadi``, the rest, every sample. The two hold the step's
operations and no others (:func:`check_split`: the same count of each operation, and the same
bits at test points), so a target's step still computes what the simulation computes.

The initial state (:meth:`SampledController.initial_state`) is NumPy code in
:mod:`eha_design.controllers.vdc`; to run on the target for any first measurement it is composed here,
once, as a CasADi function of the two functions that code calls (the nominal parameters
``theta(q)`` and the required-value chain), and checked against ``initial_state`` on the
recorded first samples and on random points before anything is written.
"""

from __future__ import annotations

from dataclasses import dataclass

import casadi as ca
import numpy as np

from ..controllers.base import SampledController
from ..numeric.hoist import Split, split_parametric
from ..plant.params import PARAMETER_INFO, PARAMETER_NAMES
from .spec import PREFIX, ExportError, ExportSpec

#: Tolerance of the check that the composed initial-state function equals
#: ``controller.initial_state`` (relative to each state's magnitude, floor 1); both evaluate
#: the same CasADi functions, so anything above rounding means the composition is wrong.
INIT_CHECK_RTOL = 1e-12


@dataclass(frozen=True)
class ControllerBundle:
    """The controller being exported and everything derived from it.

    Attributes
    ----------
    spec : ExportSpec
        The request.
    controller : SampledController
        The controller as the simulation builds it.
    g, q : ndarray
        Gain vector (``controller.gain_names`` order) and nominal plant vector.
    step : casadi.Function
        ``controller.step`` renamed ``<prefix>_step_casadi`` (same instructions).
    split : Split
        ``step`` as ``<prefix>_prepare_casadi(g, q) -> prepared`` and
        ``<prefix>_step_casadi(c, y, r, g, q, prepared)`` (the C target's two functions).
    initial_state : casadi.Function
        ``(y0, r0, g, q) -> c0``, equal to ``controller.initial_state``.
    gain_rules, plant_rules : dict
        ``name -> "pos" | "nonneg" | "share" | "real"``: the checks the target repeats at run time.
    """

    spec: ExportSpec
    controller: SampledController
    g: np.ndarray
    q: np.ndarray
    step: ca.Function
    initial_state: ca.Function
    gain_rules: dict
    plant_rules: dict
    split: Split

    def functions(self, target: str) -> dict[str, ca.Function]:
        """The functions ``target`` is generated from, by role: the C target's step in its two
        parts (a microcontroller pays most for the per-sample ``exp``: 21 of the filter-mode
        step's 25 depend on the parameters only); the Python target's whole."""
        if target == "c":
            return {"step": self.split.core, "prepare": self.split.prep, "initial_state": self.initial_state}
        return {"step": self.step, "initial_state": self.initial_state}


def _instructions(f: ca.Function) -> list[tuple]:
    out = []
    for k in range(f.n_instructions()):
        op = f.instruction_id(k)
        const = f.instruction_constant(k) if op == ca.OP_CONST else None
        out.append((op, tuple(f.instruction_input(k)), tuple(f.instruction_output(k)), const))
    return out


def renamed(f: ca.Function, name: str) -> ca.Function:
    """``f`` under ``name``, with the identical instruction list (:class:`ExportError` otherwise)."""
    if not f.is_a("SXFunction"):
        raise ExportError(f"{f.name()}: the export needs an SX function (got {f.class_name()})")
    sx_in = f.sx_in()
    g = ca.Function(name, sx_in, f.call(sx_in), f.name_in(), f.name_out())
    if _instructions(g) != _instructions(f):
        raise ExportError(f"{f.name()}: renaming changed the instruction list; refusing to export "
                          "a function that is not the simulated one")
    check_dense(g)
    return g


def _operation_counts(f: ca.Function) -> dict:
    """How often ``f`` performs each operation (its inputs, outputs and constants aside)."""
    from collections import Counter

    skip = {ca.OP_INPUT, ca.OP_OUTPUT, ca.OP_CONST}
    return dict(Counter(op for op in (f.instruction_id(k) for k in range(f.n_instructions())) if op not in skip))


def split_step(step: ca.Function, prefix: str) -> Split:
    """``step`` split at its parameters ``(g, q)`` (:func:`split_parametric`), the parts named
    ``<prefix>_step_casadi`` and ``<prefix>_prepare_casadi``."""
    s = split_parametric(step, 2, f"{prefix}_step_casadi", f"{prefix}_prepare_casadi")
    for f in (s.core, s.prep):
        check_dense(f)
    return s


def check_split(step: ca.Function, split: Split, points: list[tuple]) -> None:
    """:class:`ExportError` unless ``split`` performs ``step``'s operations, each as often, and
    gives ``step``'s outputs bit for bit at ``points`` (``(c, y, r, g, q)`` each)."""
    whole, parts = _operation_counts(step), _operation_counts(split.core)
    for op, n in _operation_counts(split.prep).items():
        parts[op] = parts.get(op, 0) + n
    if parts != whole:
        raise ExportError(f"{step.name()}: its split into prepare and step changed the operations performed; "
                          "refusing to export a function that is not the simulated one")
    for args in points:
        want = step(*args)
        got = split.core(*args, split.prep(*args[-split.n_par:]))
        for k, (a, b) in enumerate(zip(want, got)):
            a, b = np.asarray(a), np.asarray(b)
            if not np.array_equal(a, b, equal_nan=True):
                raise ExportError(f"{step.name()}: its split into prepare and step gives another output "
                                  f"{step.name_out(k)} (largest difference {float(np.nanmax(np.abs(a - b))):.3g})")


def check_dense(f: ca.Function) -> None:
    """:class:`ExportError` unless every input and output of ``f`` is a dense column.

    The generated code maps each argument to a plain array of its entries; a sparse one
    would silently shift entries.
    """
    for k in range(f.n_in()):
        if not f.sparsity_in(k).is_dense() or f.sparsity_in(k).size2() != 1:
            raise ExportError(f"{f.name()}: input {f.name_in(k)} is not a dense column")
    for k in range(f.n_out()):
        if not f.sparsity_out(k).is_dense() or f.sparsity_out(k).size2() != 1:
            raise ExportError(f"{f.name()}: output {f.name_out(k)} is not a dense column")


def initial_state_function(ctrl: SampledController, name: str) -> ca.Function:
    """``name(y0, r0, g, q) -> c0``: the function behind :meth:`ctrl.initial_state`, renamed.

    The controller generates it (``ctrl.aux["initial_state"]``); the export only renames
    it, so the exported initial state is the simulated one by construction.

    Parameters
    ----------
    ctrl : SampledController
        A VDC controller.
    name : str
        Name of the function.
    """
    f = ctrl.aux.get("initial_state")
    if f is None:
        raise ExportError(f"controller {ctrl.name!r} has no generated initial-state function to export")
    return ca.Function(name, f.sx_in(), f.call(f.sx_in()), ["y0", "r0", "g", "q"], ["c0"])


def check_initial_state(bundle: "ControllerBundle", points: list[tuple[np.ndarray, np.ndarray]]) -> float:
    """Largest deviation of the composed initial state from ``controller.initial_state``."""
    worst = 0.0
    for y0, r0 in points:
        want = np.asarray(bundle.controller.initial_state(bundle.q, bundle.g, y0, r0), dtype=float).ravel()
        if not np.all(np.isfinite(want)):  # (seen: k1 = 1e300, inf - inf; nothing to compare)
            bad = [n for n, v in zip(bundle.controller.state_names, want) if not np.isfinite(v)]
            raise ExportError(f"{bundle.spec.gains.origin}: the controller's initial state is not finite with "
                              f"these gains ({', '.join(bad[:4])}{', ...' if len(bad) > 4 else ''}): a gain "
                              f"far outside its range for the plant?")
        got = np.asarray(bundle.initial_state(y0, r0, bundle.g, bundle.q)).ravel()
        dev = float(np.max(np.abs(got - want) / np.maximum(np.abs(want), 1.0)))
        worst = max(worst, dev)
        if not dev <= INIT_CHECK_RTOL:
            raise ExportError(f"the exported initial state differs from controller.initial_state by {dev:.3g} "
                              f"at y0 = {list(y0)}, r0 = {list(r0)}")
    return worst


def make_consistent(spec: ExportSpec) -> ControllerBundle:
    """Build the controller of ``spec`` and the functions the targets are generated from.

    Raises
    ------
    ExportError
        The controller's functions cannot be exported as the simulated ones.
    """
    from ..controllers import get_controller

    ctrl = get_controller("vdc", sensors=spec.sensors, **spec.controller_options)
    gains = spec.gains
    if "observer" in spec.controller_options:  # its gain designed as every command designs it
        from ..controllers.model_observer import with_designed_gain

        gains = with_designed_gain(gains, spec.plant, ctrl)
    g = np.asarray(gains.vector(ctrl.gain_names), dtype=float)
    q = np.asarray(spec.plant.as_vector(), dtype=float)
    if ctrl.step.size1_in(4) != len(PARAMETER_NAMES):
        raise ExportError(f"controller q has {ctrl.step.size1_in(4)} entries, expected {len(PARAMETER_NAMES)}")
    for names in (ctrl.gain_names, ctrl.state_names, ctrl.log_names, PARAMETER_NAMES):
        for n in names:
            if not n.isidentifier() or not n.isascii():
                raise ExportError(f"signal name {n!r} is not a C identifier; cannot name its index macro")
    step = renamed(ctrl.step, f"{PREFIX}_step_casadi")
    init = initial_state_function(ctrl, f"{PREFIX}_initial_state_casadi")
    check_dense(init)
    spec_rules = spec.gains.spec.rules
    split = split_step(step, PREFIX)
    bundle = ControllerBundle(spec, ctrl, g, q, step, init, {n: spec_rules[n] for n in ctrl.gain_names},
                              {n: PARAMETER_INFO[n][0] for n in PARAMETER_NAMES}, split)
    rng = np.random.default_rng(0)
    pts = [(np.zeros(6), np.zeros(6))]
    for _ in range(5):  # moderate random operating points around the origin
        pts.append((rng.normal(size=6) * [0.01, 0.01, 1e6, 50, 5, 1e3],
                    rng.normal(size=6) * [0.01, 0.1, 1, 10, 100, 1e3]))
    check_initial_state(bundle, pts)
    # the split at the controller's own states from those points (the recorded runs'
    # replay then checks it on the target along whole closed loops)
    check_split(step, split, [(np.asarray(init(y0, r0, g, q)).ravel(), y0, r0, g, q) for y0, r0 in pts])
    return bundle

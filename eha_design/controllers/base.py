"""The interface every sampled controller of the toolkit implements.

A controller is a discrete-time CasADi ``Function`` executed once per sample period
``Ts`` (zero-order hold on its output), exactly as a motor drive executes it::

    step(c[nc], y[6], r[6], g[ng], q[26]) -> (u, c_next[nc], log[nl])

* ``c``: the controller's own state (parameter estimates, filters, integrators).
* ``y``: measurements ``(x_e, v_e, P_e, w_e, i_e, F_e)`` (:data:`MEASUREMENT_NAMES`).
* ``r``: reference ``(x_ed, dx_ed, ..., d^5 x_ed)`` at the sample (:data:`REFERENCE_NAMES`);
  a controller uses the derivatives it needs.
* ``g``: gains, ordered as ``gain_names`` (e.g. ``lambda, k1..k7`` for VDC).
* ``q``: the plant parameters the controller *believes* (its nominal model), ordered as
  :data:`eha_design.plant.params.PARAMETER_NAMES`; the true plant may differ.
* ``u``: commanded motor voltage [V]; ``log``: signals worth recording. Parameter
  estimates are logged as ``<name>_hat`` (reports pair them with the true values).

The simulation (:mod:`eha_design.sim.simulation`), the tuner and the code export all use
this one object, so the controller that is tuned is the one that is exported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Callable

import casadi as ca
import numpy as np

from ..plant.signals import MEASUREMENT_NAMES, REFERENCE_NAMES


@dataclass(frozen=True)
class SampledController:
    """A sampled-data controller: a CasADi step function plus its bookkeeping.

    Attributes
    ----------
    name : str
        Registry name (``"vdc"``, ``"pid"``, ``"rsmc"``).
    step : casadi.Function
        ``(c, y, r, g, q) -> (u, c_next, log)``, see the module docstring.
    gain_names : tuple of str
        Names of the entries of ``g`` (the symbols used in gains files).
    state_names : tuple of str
        Names of the entries of ``c``.
    log_names : tuple of str
        Names of the entries of ``log``.
    initial_state : callable
        ``initial_state(q, g, y0, r0) -> ndarray[nc]``: the state at ``t = 0``.
    Ts : float
        Sample period [s].
    options : dict
        Options the controller was built with (for reports and gains files).
    sensors : SensorProfile or None
        The sensor profile the controller was built for (:mod:`eha_design.controllers.sensors`):
        simulations run it by default; ``None`` is the ideal profile.
    aux : dict
        Further generated CasADi functions by name, for the export and the tests; VDC
        has ``"initial_state"`` ``(y0, r0, g, q) -> c0`` (what :attr:`initial_state`
        evaluates), ``"required_chain"`` ``(c, y, r, g, q) -> (required, rates)`` and
        ``"layouts"``: the :class:`~eha_design.numeric.layout.Layout` of ``"c"``, ``"log"``
        and ``"g"`` (their names are :attr:`state_names`, :attr:`log_names`,
        :attr:`gain_names`); a wrapper that adds entries appends a block
        (:mod:`eha_design.controllers.estimator`); ``"estimate_groups"``: ``(subsystem,
        estimate log names)`` pairs, the design's parameters by subsystem (the estimates
        figure's panels).
    """

    name: str
    step: ca.Function
    gain_names: tuple[str, ...]
    state_names: tuple[str, ...]
    log_names: tuple[str, ...]
    initial_state: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray]
    Ts: float
    options: dict = field(default_factory=dict)
    aux: dict = field(default_factory=dict)
    sensors: Any = None

    def __post_init__(self) -> None:
        nc, ng = len(self.state_names), len(self.gain_names)
        expect = [nc, len(MEASUREMENT_NAMES), len(REFERENCE_NAMES), ng, None]
        for k, n in enumerate(expect):
            if n is not None and self.step.size1_in(k) != n:
                raise ValueError(f"{self.name}: step input {k} has size {self.step.size1_in(k)}, expected {n}")
        if self.step.size1_out(1) != nc or self.step.size1_out(2) != len(self.log_names):
            raise ValueError(f"{self.name}: step outputs do not match state_names/log_names")


def sample_period(name: str, Ts: Any) -> float:
    """``Ts`` as a float, or :class:`~eha_design.errors.ControllerError` naming the controller
    ``name`` when it is not a positive, finite number of seconds."""
    from ..errors import ControllerError

    try:
        value = float(Ts)
    except (TypeError, ValueError):
        value = math.nan
    if isinstance(Ts, bool) or not (math.isfinite(value) and value > 0):
        raise ControllerError(f"{name}: Ts = {Ts!r} must be a positive sample period [s]")
    return value


def signals_read(controller: SampledController) -> tuple[str, ...]:
    """The measurements (:data:`MEASUREMENT_NAMES`) the controller's step depends on.

    Read off the expression graph, not declared: a controller cannot claim to do without
    a sensor it actually uses. A step that only evaluates as MX is taken to read all.
    """
    f = controller.step
    hit = _READ.get(id(f))
    if hit is not None and hit[0] is f:
        return hit[1]
    try:
        args = [ca.SX.sym(f"a{k}", f.sparsity_in(k)) for k in range(f.n_in())]
        out = ca.vertcat(*[ca.vec(o) for o in f.call(args)])
    except (RuntimeError, NotImplementedError):
        return MEASUREMENT_NAMES
    y = args[1]
    read = tuple(n for k, n in enumerate(MEASUREMENT_NAMES) if ca.depends_on(out, y[k]))
    _READ[id(f)] = (f, read)  # every run asks (its profile is checked): ~8 ms a time
    return read


_READ: dict = {}

"""A constant voltage as a :class:`SampledController`, so an open-loop run on a case goes
through the same engine, metrics and files as the closed-loop ones (not in the registry:
it has no gains to tune)."""

from __future__ import annotations

import math

import casadi as ca
import numpy as np

from .base import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController
from ..errors import ControllerError
from ..plant.drive import TS_DEFAULT
from ..plant.params import PARAMETER_NAMES


def open_loop_controller(voltage: float, Ts: float = TS_DEFAULT) -> SampledController:
    """``u = voltage`` at every sample [V], whatever the measurements."""
    if not math.isfinite(voltage):
        raise ControllerError(f"open-loop: voltage = {voltage!r} is not a finite number [V]")
    c = ca.SX.sym("c", 0)
    y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
    r = ca.SX.sym("r", len(REFERENCE_NAMES))
    g = ca.SX.sym("g", 0)
    q = ca.SX.sym("q", len(PARAMETER_NAMES))
    step = ca.Function("open_loop_step", [c, y, r, g, q], [ca.SX(float(voltage)), c, ca.SX(0, 1)],
                       ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])
    return SampledController(name="open-loop", step=step, gain_names=(), state_names=(), log_names=(),
                             initial_state=lambda q, g, y0, r0: np.zeros(0), Ts=float(Ts),
                             options={"voltage": float(voltage)})

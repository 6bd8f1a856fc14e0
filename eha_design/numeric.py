"""Numeric plant (and, later, controllers) generated from the SymPy model via the bridge.

This module is where SymPy stops: it hands the model's expressions to
:func:`eha_design.bridge.casadi_function` and returns CasADi ``Function`` objects.
Plant parameters are an *input* ``p`` (ordered as :data:`~eha_design.params.PARAMETER_NAMES`),
so one compiled function serves every parameter set (robust tuning, run-time retuning).
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca

from . import model
from .bridge import casadi_function


@lru_cache(maxsize=None)
def plant_function() -> ca.Function:
    """``eha_plant(x[5], u, F_e, p[26]) -> xdot[5]``: the full plant with dead zone and saturation.

    ``x = (x_e, v_e, P_e, w_e, i_e)``, ``u`` the commanded voltage [V], ``F_e`` the load
    force [N], ``p`` the plant parameters.
    """
    return casadi_function(
        "eha_plant",
        [("x", model.STATE), ("u", [model.u_e]), ("F_e", [model.F_e]), ("p", model.PARAMS)],
        [("xdot", list(model.plant_rhs()))],
    )


@lru_cache(maxsize=None)
def applied_voltage_function() -> ca.Function:
    """``eha_applied_voltage(u, p) -> u_a``: the armature voltage ``DZ(sat(u))``."""
    return casadi_function(
        "eha_applied_voltage",
        [("u", [model.u_e]), ("p", model.PARAMS)],
        [("u_a", [model.applied_voltage(model.u_e)])],
    )

"""The motor drive: its sample period, its current protection, and the headroom each
controller leaves below the plant's limits. Every module reads these facts from here.

The drive executes the controller once per sample period and applies its command with a
zero-order hold; its protection layer bounds the voltage so that the armature current
stays below a fraction of ``i_max`` (:func:`current_limit_voltages`, part of the plant every
controller runs behind). The controllers clamp their own required current (and the VDC its
required pressure) further below, so that their inner loops can overshoot a clamped
reference without reaching the protection.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

if TYPE_CHECKING:  # annotations only
    import sympy as sp


#: The sample period of the drive and of every case [s] (10 kHz).
TS_DEFAULT = 1e-4

#: The current limiter keeps |i_e| below this fraction of i_max ...
CURRENT_LIMIT_FRACTION = 0.95
#: ... reaching it no faster than in this many sample periods.
CURRENT_LIMIT_SAMPLES = 2


def current_limit_voltages(Ts: float, fraction: float = CURRENT_LIMIT_FRACTION,
                           tau: float | None = None) -> tuple[sp.Expr, sp.Expr]:
    """The voltage window that keeps the armature current within the drive's limit.

    The armature balance, solved for the voltage at which
    ``di_e/dt = (+-i_lim - i_e) / tau`` (``i_lim = CURRENT_LIMIT_FRACTION i_max``,
    ``tau = CURRENT_LIMIT_SAMPLES Ts``), bounds the command: the current approaches the
    limit at most exponentially and never crosses it in the nominal model (``fraction`` and
    ``tau`` default to the drive's; a controller's own limiter passes its own). This is the
    drive's protection layer, under every controller that uses it (the VDC, whose
    stabilizing term ``k7 e3`` would otherwise push the current past a clamped ``i_ed``
    when the motor speed lags far behind ``w_ed``; the LQ reference of
    :mod:`eha_design.analysis.causal`).
    """
    import sympy as sp  # here only: the drive's constants serve the numeric side without SymPy

    from .model import P, balance, i_e, solve_balance, u_e

    arm = balance(i_e)
    i_lim = fraction * P["i_max"]
    tau = CURRENT_LIMIT_SAMPLES * Ts if tau is None else tau
    # expanded: the generated code keeps the form (and the numbers) the limiter always had
    return tuple(sp.expand(solve_balance(arm, u_e, (s * i_lim - i_e) / tau)) for s in (-1, 1))


# --- the headroom the controllers leave (fractions of the plant's limits) ------------------------
#: The cascade PID and the RSMC clamp their required current to this fraction of ``i_max``:
#: the PI current loop overshoots its reference when the limit reverses within a few
#: milliseconds at start-up (measured: 147 A peak for a +-127.5 A reference on cases 4 and
#: 5 of the default plant).
BASELINE_CURRENT_FRACTION = 0.85
#: The VDC clamps its required current and pressure to these fractions of ``i_max`` and
#: ``P_max``: the headroom lets the inner loops overshoot their clamped reference (measured:
#: the current overshoots a clamped ``i_ed`` by 10-50 A at start-up) without crossing the limit.
VDC_CURRENT_FRACTION = 0.8
VDC_PRESSURE_FRACTION = 0.9

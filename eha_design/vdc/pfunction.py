"""The P-function of the seed's Definition 1: adaptation with projection bounds.

``dP/dt = k (s + c kappa)`` with ``kappa = a - P`` below ``a``, ``b - P`` above ``b``,
``0`` in between. Stated once here in SymPy; the verification uses its case structure
and the numeric controller is generated from :func:`rate` through the bridge.

Property (tested): with ``|s| <= S`` the estimate never goes further than ``S / c``
beyond a bound (once there, the correction ``k c kappa`` outweighs ``k s``), so the
estimates "respect their bounds up to the correction dynamics".
"""

from __future__ import annotations

import sympy as sp


def kappa(P: sp.Expr, a: sp.Expr, b: sp.Expr) -> sp.Expr:
    """The projection term of Definition 1."""
    return sp.Piecewise((a - P, P <= a), (b - P, P >= b), (0, True))


def rate(P: sp.Expr, s: sp.Expr, k: sp.Expr, a: sp.Expr, b: sp.Expr, c: sp.Expr) -> sp.Expr:
    """``dP/dt = k (s + c kappa(P))``."""
    return k * (s + c * kappa(P, a, b))


def discrete_step(P: sp.Expr, s: sp.Expr, k: sp.Expr, a: sp.Expr, b: sp.Expr, c: sp.Expr,
                  Ts: sp.Expr) -> sp.Expr:
    """One sample of the P-function: the update by forward Euler, the correction exactly.

    The correction ``dP/dt = k c (bound - P)`` is linear, so over a sample it is the
    exponential ``bound + (P - bound) exp(-k c Ts)``; integrating it exactly keeps the
    projection stable for any ``k c Ts`` (forward Euler would overshoot for ``k c Ts > 2``).
    With a constant ``s`` the discrete estimate settles at ``bound + Ts k s e/(1 - e)``,
    ``e = exp(-k c Ts)``, which tends to the continuous margin ``s / c`` as ``Ts -> 0``.
    """
    P1 = P + Ts * k * s
    decay = sp.exp(-k * c * Ts)
    return sp.Piecewise((b + (P1 - b) * decay, P1 > b), (a + (P1 - a) * decay, P1 < a), (P1, True))

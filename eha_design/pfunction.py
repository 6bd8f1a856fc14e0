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

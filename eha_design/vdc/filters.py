"""Command filter: a critically damped second-order filter, discretised exactly.

It supplies the rate of a required value (``dP_ed``, ``dw_ed``, ``di_ed``) without
differentiating the upstream laws: ``xi'' = omega^2 (r - xi) - 2 omega xi'``, with the
filtered rate ``xi'`` as the estimate of ``dr/dt``. The discrete map over one sample
(zero-order hold on ``r``) is the matrix exponential of the filter, computed here by
SymPy for a symbolic ``omega`` so that ``omega`` stays a run-time tunable number.
"""

from __future__ import annotations

from functools import lru_cache

import sympy as sp

omega, Ts = sp.symbols("omega_f T_s", positive=True)
xi, dxi, r_in = sp.symbols("xi dxi r", real=True)


@lru_cache(maxsize=None)
def _discrete_matrices() -> tuple[sp.Matrix, sp.Matrix]:
    A = sp.Matrix([[0, 1], [-omega**2, -2 * omega]])
    B = sp.Matrix([0, omega**2])
    Phi = sp.simplify((A * Ts).exp())
    tau = sp.Symbol("tau", positive=True)
    Gamma = sp.simplify(((A * tau).exp() * B).applyfunc(lambda e: sp.integrate(e, (tau, 0, Ts))))
    return Phi, Gamma


def filter_step(x: sp.Expr, dx: sp.Expr, r: sp.Expr, w: sp.Expr, T: sp.Expr) -> tuple[sp.Expr, sp.Expr]:
    """``(xi, dxi)`` one sample later for input ``r`` held over the sample."""
    Phi, Gamma = _discrete_matrices()
    nxt = (Phi * sp.Matrix([xi, dxi]) + Gamma * r_in).subs({xi: x, dxi: dx, r_in: r, omega: w, Ts: T})
    return nxt[0], nxt[1]

r"""The fifth-order EHA plant of seed eq. (1)-(4), stated once, in SymPy.

Everything numeric (simulation, tuning, exported C) is generated from the expressions
here through :mod:`eha_design.numeric.bridge`; no equation is typed twice.

States ``x_e, v_e (= dx_e/dt), P_e, w_e (= omega_e), i_e``; input ``u_e`` (commanded
motor voltage); disturbance ``F_e`` (load force).

Corrections of the seed (see ``derivations/model_notes.md``):

* Torque balance. The seed's second line reads ``K_m di_e/dt = J_m dw_e/dt + ...``;
  the motor's torque is ``K_m i_e``, so the physics is
  ``J_m dw_e/dt = K_m i_e - B_m w_e - T_e``.
* Pump torque. ``T_e`` is the load torque of the pump, ``T_e = V_p P_e``; this makes
  the pump a lossless transformer (``V_p w_e`` flow for ``V_p P_e`` torque), which the
  energy balance proves.
* Volumes. The seed uses ``V_p`` for both the pump displacement and the cylinder
  volume. Here ``V_p`` is the pump displacement per radian (``V/(2 pi)``) and
  ``V_e`` the total oil volume of the cylinder, so the fluid line is
  ``V_e/(4 E_e) dP_e/dt = V_p w_e - C_el P_e - A_e v_e``.
* Dead zone (2). The middle case is printed ``b_n < u_e < b_n`` (empty); it is
  ``b_n < u_e < b_p``. The dead zone acts on the voltage that reaches the motor,
  after the saturation at ``+-u_max`` of the DC bus: ``u_applied = DZ(sat(u_e))``.
"""

from __future__ import annotations

from dataclasses import dataclass

import sympy as sp

from .params import PARAMETER_INFO, PARAMETER_NAMES
from .signals import STATE_NAMES

t = sp.Symbol("t", real=True)

# --- states, input, disturbance -------------------------------------------------------
x_e, v_e, P_e, w_e, i_e = sp.symbols(" ".join(STATE_NAMES), real=True)
u_e, F_e = sp.symbols("u_e F_e", real=True)
STATE = (x_e, v_e, P_e, w_e, i_e)


def _param_symbol(name: str) -> sp.Symbol:
    rule = PARAMETER_INFO[name][0]
    if rule == "pos":
        return sp.Symbol(name, positive=True)
    if rule == "nonneg":
        return sp.Symbol(name, nonnegative=True)
    return sp.Symbol(name, real=True)


#: The plant parameters as SymPy symbols, by name (same order as ``PARAMETER_NAMES``).
P: dict[str, sp.Symbol] = {n: _param_symbol(n) for n in PARAMETER_NAMES}
PARAMS = tuple(P[n] for n in PARAMETER_NAMES)

R_e, L_e, K_e, K_m = P["R_e"], P["L_e"], P["K_e"], P["K_m"]
J_m, B_m, V_p = P["J_m"], P["B_m"], P["V_p"]
A_e, V_e, E_e, C_el = P["A_e"], P["V_e"], P["E_e"], P["C_el"]
m_e, B_e = P["m_e"], P["B_e"]
F_c, F_s, K_vis, alpha, beta = P["F_c"], P["F_s"], P["K_vis"], P["alpha"], P["beta"]
m_p, m_n, b_p, b_n = P["m_p"], P["m_n"], P["b_p"], P["b_n"]
u_max = P["u_max"]


# --- nonlinearities ---------------------------------------------------------------------
def friction(v: sp.Expr = v_e) -> sp.Expr:
    """Stribeck friction with tanh, seed eq. (4): ``F_f(v)`` [N]."""
    return (F_c + (F_s - F_c) * sp.exp(-sp.Abs(v) / alpha) + K_vis * sp.Abs(v)) * sp.tanh(v / beta)


def dead_zone(u: sp.Expr) -> sp.Expr:
    """Dead zone of the motor drive, seed eq. (2) with the middle case ``b_n < u < b_p``."""
    return sp.Piecewise((m_p * (u - b_p), u >= b_p), (m_n * (u - b_n), u <= b_n), (0, True))


def dead_zone_branch_inverses(u_d: sp.Expr) -> tuple[sp.Expr, sp.Expr]:
    """The inputs at which the positive and the negative branch of :func:`dead_zone` give ``u_d``."""
    if sp.sympify(u_d).has(u_e):
        raise ValueError(f"dead-zone inverse: the output {u_d} must not contain u_e (it is solved for u_e)")
    branches = [(expr, cond) for expr, cond in dead_zone(u_e).args if expr != 0]
    pos = next(e for e, c in branches if c.has(b_p))
    neg = next(e for e, c in branches if c.has(b_n))
    return sp.solve(sp.Eq(pos, u_d), u_e)[0], sp.solve(sp.Eq(neg, u_d), u_e)[0]


def dead_zone_inverse(u_d: sp.Expr) -> sp.Expr:
    """The exact right inverse of :func:`dead_zone`: ``DZ(inverse(u_d)) == u_d``; for
    ``u_d = 0`` the middle of the band ``(b_n + b_p)/2`` (``0`` for a band symmetric about
    0; a literal 0 missed the band when it does not contain 0, e.g. ``b_n = 1, b_p = 2``)."""
    inv_p, inv_n = dead_zone_branch_inverses(u_d)
    return sp.Piecewise((inv_p, u_d > 0), (inv_n, u_d < 0), ((b_p + b_n) / 2, True))


def saturation(u: sp.Expr) -> sp.Expr:
    """Voltage saturation of the DC bus at ``+-u_max``."""
    return sp.Min(sp.Max(u, -u_max), u_max)


def applied_voltage(u: sp.Expr = u_e) -> sp.Expr:
    """The voltage that reaches the armature for a commanded ``u``: ``DZ(sat(u))``."""
    return dead_zone(saturation(u))


# --- smooth surrogates (for gradient-based tuning only; validation uses the exact plant) ---
#: Widths of the smooth surrogates: velocity [m/s] for |v|, voltage [V] for the dead zone
#: and the saturation. Small against the signals (mm/s, volts), so the surrogate plant
#: tracks like the exact one, yet every function has a continuous derivative.
SMOOTH_V = 1e-4
SMOOTH_U_DZ = 0.05
SMOOTH_U_SAT = 1.0


def softplus(z: sp.Expr, w: float) -> sp.Expr:
    """``w log(1 + exp(z/w))`` in the overflow-free form ``max(z, 0) + w log(1 + exp(-|z|/w))``."""
    return sp.Max(z, 0) + w * sp.log(1 + sp.exp(-sp.Abs(z) / w))


def smooth_friction(v: sp.Expr = v_e) -> sp.Expr:
    """Eq. (4) with ``|v|`` replaced by ``sqrt(v^2 + SMOOTH_V^2)``."""
    return friction(v).subs(sp.Abs(v), sp.sqrt(v**2 + SMOOTH_V**2))


def smooth_applied_voltage(u: sp.Expr = u_e) -> sp.Expr:
    """``DZ(sat(u))`` with each kink rounded by a softplus of width ``SMOOTH_U_*``."""
    sat = u - softplus(u - u_max, SMOOTH_U_SAT) + softplus(-u - u_max, SMOOTH_U_SAT)
    return m_p * softplus(sat - b_p, SMOOTH_U_DZ) - m_n * softplus(b_n - sat, SMOOTH_U_DZ)


#: Pump load torque ``T_e = V_p P_e`` [N m].
T_e = V_p * P_e


@dataclass(frozen=True)
class Balance:
    """One line of eq. (1) in the form ``inertia * d(flow)/dt = rhs``."""

    name: str
    flow: sp.Symbol
    inertia: sp.Expr
    rhs: sp.Expr


def balances(u: sp.Expr = u_e, F_f: sp.Expr | None = None) -> tuple[Balance, ...]:
    """The four energy-storing balances of eq. (1), corrected, with armature voltage ``u``.

    Parameters
    ----------
    u : sympy.Expr
        Voltage across the armature (the output of dead zone and saturation in the
        full plant; a plain symbol for the energy balance and the VDC proof).
    F_f : sympy.Expr, optional
        Friction force; default :func:`friction` of ``v_e``.
    """
    if F_f is None:
        F_f = friction(v_e)
    return (
        Balance("load", v_e, m_e, A_e * P_e - B_e * v_e - F_e - F_f),
        Balance("fluid", P_e, V_e / (4 * E_e), V_p * w_e - C_el * P_e - A_e * v_e),
        Balance("rotor", w_e, J_m, K_m * i_e - B_m * w_e - T_e),
        Balance("armature", i_e, L_e, u - R_e * i_e - K_e * w_e),
    )


def state_derivative(u: sp.Expr = u_e, F_f: sp.Expr | None = None) -> sp.Matrix:
    """``d(x_e, v_e, P_e, w_e, i_e)/dt`` for armature voltage ``u`` (no dead zone applied)."""
    rates = {b.flow: b.rhs / b.inertia for b in balances(u, F_f)}
    return sp.Matrix([v_e, rates[v_e], rates[P_e], rates[w_e], rates[i_e]])


def plant_rhs(smooth: bool = False) -> sp.Matrix:
    """The full plant: ``dx/dt`` for the *commanded* voltage ``u_e`` through ``DZ(sat(.))``.

    ``smooth=True`` gives the surrogate used while tuning (:func:`smooth_friction`,
    :func:`smooth_applied_voltage`).
    """
    if smooth:
        return state_derivative(smooth_applied_voltage(u_e), smooth_friction(v_e))
    return state_derivative(applied_voltage(u_e))


def stored_energy() -> sp.Expr:
    """Energy stored in inductance, rotor, oil and load mass [J]."""
    return (
        L_e * i_e**2 / 2 + J_m * w_e**2 / 2 + V_e / (8 * E_e) * P_e**2 + m_e * v_e**2 / 2
    )


# --- the flat inverse -------------------------------------------------------------------------
def flat_inverse(y: tuple[sp.Symbol, ...], F: sp.Expr = F_e) -> tuple[tuple[sp.Expr, ...], sp.Expr]:
    """The states and the armature voltage that make the piston follow ``x_e(t)`` exactly.

    The EHA is flat with output ``x_e``: each balance of :func:`balances`, from the load
    to the armature, is solved for the flow of the next one (``P_e``, ``w_e``, ``i_e``,
    then the voltage), and the time derivative of a desired flow is its total derivative
    along ``y``. Friction is evaluated at the desired velocity ``y[1]``.

    Parameters
    ----------
    y : tuple of sympy.Symbol, length 6
        ``x_e`` and its first five time derivatives (the voltage needs the fifth).
    F : sympy.Expr
        The load force (a symbol, or 0 for the feedforward of the reference alone; its
        derivatives are taken as zero).

    Returns
    -------
    states : tuple of sympy.Expr
        ``(x_e, v_e, P_e, w_e, i_e)`` along ``y``.
    u : sympy.Expr
        The armature voltage along ``y`` (before the dead zone: invert it with
        :func:`dead_zone_inverse`).
    """
    if len(y) != 6:
        raise ValueError(f"flat inverse: y must hold x_e and 5 derivatives, got {len(y)} symbols")

    def d(expr: sp.Expr) -> sp.Expr:  # total time derivative along y
        out = sum((sp.diff(expr, y[k]) * y[k + 1] for k in range(5)), sp.Integer(0))
        # |v|' = sign(v), whose derivative is a DiracDelta at v = 0: an instant, where
        # the friction's tanh(v/beta) factor is 0 anyway; dropped, as CasADi's AD does.
        return out.replace(lambda e: isinstance(e, sp.DiracDelta), lambda e: sp.Integer(0))

    u = sp.Symbol("u_flat", real=True)
    desired: dict[sp.Symbol, sp.Expr] = {x_e: y[0], v_e: y[1], F_e: F}
    nexts = (P_e, w_e, i_e, u)
    for b, nxt in zip(balances(u), nexts):
        desired[nxt] = solve_balance(b, nxt, d(desired[b.flow]), desired)
    return tuple(desired[s] for s in STATE), desired[u]


#: The input of each balance: the flow of the next one (the voltage for the armature).
BALANCE_INPUTS = {v_e: P_e, P_e: w_e, w_e: i_e}


def solve_balance(b: Balance, input_: sp.Expr, rate: sp.Expr, values: dict | None = None) -> sp.Expr:
    """The value of ``input_`` that gives ``b``'s flow the rate ``rate``:
    ``inertia * rate = rhs`` solved for ``input_``, with ``values`` substituted first.

    Every feedforward of the toolkit is this one step (the flat inverse, the PID's
    decoupling, the drive's current protection), so no balance is typed twice. Each balance
    is affine in its input: solved as such (``sp.solve`` would simplify the friction's
    growing derivatives for minutes)."""
    residual = b.rhs.subs(values or {}) - b.inertia * rate
    gain = sp.diff(residual, input_)
    if gain == 0 or gain.has(input_):
        raise ValueError(f"the {b.name} balance is not affine in {input_}")
    return -residual.subs(input_, 0) / gain


def balance(flow: sp.Symbol, u: sp.Expr = u_e) -> Balance:
    """The balance of :func:`balances` whose flow is ``flow``."""
    return next(b for b in balances(u) if b.flow == flow)

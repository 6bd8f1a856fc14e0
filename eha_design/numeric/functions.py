"""Numeric plant (and, later, controllers) generated from the SymPy model via the bridge.

This module is where SymPy stops: it hands the model's expressions to
:func:`eha_design.numeric.bridge.casadi_function` and returns CasADi ``Function`` objects.
Plant parameters are an *input* ``p`` (ordered as :data:`~eha_design.plant.params.PARAMETER_NAMES`),
so one compiled function serves every parameter set (robust tuning, run-time retuning).
"""

from __future__ import annotations

import functools
from functools import lru_cache

import casadi as ca

from ..plant import drive


def _casadi_function(*args, **kwargs):
    from .bridge import casadi_function

    return casadi_function(*args, **kwargs)


def generated(build):
    """Memoise a generator of CasADi functions from the SymPy model, in memory and on disk
    (:func:`eha_design.numeric.cache.stored`, keyed by its arguments, the package sources
    that generate it and the SymPy version): a warm start neither imports SymPy nor walks an
    expression tree. The builders import SymPy and the model themselves, for that reason."""

    @lru_cache(maxsize=None)
    @functools.wraps(build)
    def wrapper(*args, **kwargs):
        from .cache import generator_digest, stored

        key = [build.__name__, repr(args), repr(sorted(kwargs.items())), generator_digest()]
        return stored("function", key, lambda: {"f": build(*args, **kwargs)})["f"]

    return wrapper


@generated
def plant_function(smooth: bool = False) -> ca.Function:
    """``eha_plant(x[5], u, F_e, p[26]) -> xdot[5]``: the full plant with dead zone and saturation.

    ``x = (x_e, v_e, P_e, w_e, i_e)``, ``u`` the commanded voltage [V], ``F_e`` the load
    force [N], ``p`` the plant parameters. ``smooth=True``: the tuning surrogate
    (:func:`eha_design.plant.model.plant_rhs`), named ``eha_plant_smooth``.
    """
    from ..plant import model
    return _casadi_function(
        "eha_plant_smooth" if smooth else "eha_plant",
        [("x", model.STATE), ("u", [model.u_e]), ("F_e", [model.F_e]), ("p", model.PARAMS)],
        [("xdot", list(model.plant_rhs(smooth)))],
    )


@generated
def applied_voltage_function() -> ca.Function:
    """``eha_applied_voltage(u, p) -> u_a``: the armature voltage ``DZ(sat(u))``."""
    from ..plant import model
    return _casadi_function(
        "eha_applied_voltage",
        [("u", [model.u_e]), ("p", model.PARAMS)],
        [("u_a", [model.applied_voltage(model.u_e)])],
    )


@generated
def armature_plant_function() -> ca.Function:
    """``eha_plant_armature(x, u_a, F_e, p) -> xdot``: the plant driven by its armature voltage.

    The same model as :func:`plant_function` without the dead zone and the saturation:
    the input is the voltage that reaches the armature (for optimal control over the
    reachable voltages, :mod:`eha_design.analysis.bound`).
    """
    from ..plant import model
    return _casadi_function(
        "eha_plant_armature",
        [("x", model.STATE), ("u_a", [model.u_e]), ("F_e", [model.F_e]), ("p", model.PARAMS)],
        [("xdot", list(model.state_derivative(model.u_e)))],
    )


@generated
def dead_zone_inverse_function() -> ca.Function:
    """``eha_dead_zone_inverse(u_a, p) -> u``: the command that the dead zone turns into ``u_a``."""
    import sympy as sp  # noqa: F401

    from ..plant import model
    u_a = sp.Symbol("u_a", real=True)  # not u_e: the inverse is solved for u_e
    return _casadi_function(
        "eha_dead_zone_inverse",
        [("u_a", [u_a]), ("p", model.PARAMS)],
        [("u", [model.dead_zone_inverse(u_a)])],
    )


@lru_cache(maxsize=None)
def plant_jacobian_function() -> ca.Function:
    """``eha_plant_jac(x, u, F_e, p) -> (A, B, E)``: exact Jacobians of :func:`plant_function`.

    ``A = d xdot/dx`` (5x5), ``B = d xdot/du`` (5x1), ``E = d xdot/dF_e`` (5x1), by CasADi's
    algorithmic differentiation of the generated plant (no equation re-typed).
    """
    f = plant_function()
    x = ca.SX.sym("x", f.size1_in(0))
    u = ca.SX.sym("u")
    F = ca.SX.sym("F_e")
    p = ca.SX.sym("p", f.size1_in(3))
    xdot = f(x, u, F, p)
    return ca.Function("eha_plant_jac", [x, u, F, p],
                       [ca.jacobian(xdot, x), ca.jacobian(xdot, u), ca.jacobian(xdot, F)],
                       ["x", "u", "F_e", "p"], ["A", "B", "E"])


@generated
def flat_feedforward_function() -> ca.Function:
    """``eha_flat_feedforward(r[6], p) -> (x_d[5], u_d)``: :func:`eha_design.plant.model.flat_inverse`
    of the reference ``r = (x_ed, dx_ed, ..., d5x_ed)`` without load: the states and the
    armature voltage along which the nominal plant follows ``x_ed`` exactly."""
    import sympy as sp  # noqa: F401

    from ..plant import model
    from ..vdc.design import REFERENCE

    states, u = model.flat_inverse(tuple(REFERENCE), sp.Integer(0))
    return _casadi_function("eha_flat_feedforward", [("r", REFERENCE), ("p", model.PARAMS)],
                           [("x_d", list(states)), ("u_d", [u])])


@generated
def current_limit_function(Ts: float, fraction: float = drive.CURRENT_LIMIT_FRACTION,
                           tau: float | None = None) -> ca.Function:
    """``eha_current_limit(x[5], p) -> (u_lo, u_hi)``: the voltage window of
    :func:`eha_design.plant.drive.current_limit_voltages` at the sample period ``Ts`` (the
    drive's protection; a controller's own limiter passes its ``fraction`` and ``tau``)."""
    from ..plant import model
    lo, hi = drive.current_limit_voltages(float(Ts), fraction, tau)
    return _casadi_function("eha_current_limit", [("x", model.STATE), ("p", model.PARAMS)],
                           [("u_lo", [lo]), ("u_hi", [hi])])


def within_drive(u, u_lo, u_hi, u_max):
    """The voltage the drive applies for the command ``u``: within its current protection's
    window ``[u_lo, u_hi]`` (:func:`current_limit_function`), then within the bus
    ``+-u_max``. The bus is last because it is the hardware's: when the whole window lies
    beyond it (a current far past its limit, seen at 6 samples of delay: -712 V on a 270 V
    bus), the rail, not the window's edge."""
    return ca.fmin(ca.fmax(ca.fmin(ca.fmax(u, u_lo), u_hi), -u_max), u_max)


@generated
def balance_inputs_function() -> ca.Function:
    """``eha_balance_inputs(x[5], rates[3], p) -> (w_e, i_e, u)``: the fluid, rotor and
    armature balances of :func:`eha_design.plant.model.balances`, each solved for its input
    (:func:`eha_design.plant.model.solve_balance`) at the given rates ``(dP_e, dw_e, di_e)``
    of its flow and the states ``x``: the decoupling feedforwards of a cascade controller."""
    import sympy as sp  # noqa: F401

    from ..plant import model
    rates = sp.symbols("dP_e dw_e di_e", real=True)
    outs = [model.solve_balance(model.balance(flow), input_, rate)
            for (flow, input_), rate in zip(((model.P_e, model.w_e), (model.w_e, model.i_e), (model.i_e, model.u_e)),
                                            rates)]
    return _casadi_function("eha_balance_inputs", [("x", model.STATE), ("rates", list(rates)), ("p", model.PARAMS)],
                           [("w_e", [outs[0]]), ("i_e", [outs[1]]), ("u", [outs[2]])])


def zoh(A, B, Ts: float):
    """``(Ad, Bd)``: the continuous ``dx/dt = A x + B u`` sampled at ``Ts`` with the input held
    (zero-order hold), from one matrix exponential of ``[[A, B], [0, 0]] Ts`` - the same
    computation as ``scipy.signal.cont2discrete`` (and so ``control.c2d``), done once here
    for every design that discretises the linearised plant."""
    import numpy as np
    from scipy import linalg

    A, B = np.atleast_2d(np.asarray(A, dtype=float)), np.asarray(B, dtype=float)
    B = B.reshape(A.shape[0], -1)
    n, m = B.shape
    M = linalg.expm(np.block([[A, B], [np.zeros((m, n + m))]]) * Ts)
    return M[:n, :n], M[:n, n:]


def linearize_plant(p, x0=None, u0: float = 0.0, F0: float = 0.0):
    """The plant linearised at an operating point: ``(A, B, E)`` as NumPy arrays.

    Parameters
    ----------
    p : PlantParams or sequence of float
        Plant parameters (a :class:`~eha_design.plant.params.PlantParams` or its ``as_vector()``).
    x0 : array_like, shape (5,), optional
        State ``(x_e, v_e, P_e, w_e, i_e)`` of the operating point; default at rest.
    u0 : float
        Commanded voltage [V]. Inside the dead zone ``B`` is zero; choose ``u0`` beyond the
        break points for a control design.
    F0 : float
        Load force [N].

    Returns
    -------
    A : ndarray, shape (5, 5)
    B : ndarray, shape (5, 1)
    E : ndarray, shape (5, 1)
        ``d(dx)/dt = A dx + B du + E dF_e`` around the operating point (it need not be an
        equilibrium: the Jacobian is what a loop-shaping design needs).
    """
    import numpy as np

    pv = p.as_vector() if hasattr(p, "as_vector") else list(p)
    x0 = np.zeros(5) if x0 is None else np.asarray(x0, dtype=float)
    A, B, E = plant_jacobian_function()(x0, float(u0), float(F0), pv)
    return np.array(A), np.array(B), np.array(E)


def jit_function(f: ca.Function, flags: tuple[str, ...] | None = None) -> ca.Function:
    """``f`` compiled just in time by the system C compiler, through the on-disk cache
    (:func:`eha_design.numeric.cache.compiled`: a second run loads the library at once).

    (The tuner's library, with derivatives, is :func:`eha_design.numeric.cache.compiled_chunk`.)
    Nothing goes to the caller's working directory or ``$TMPDIR``. Raises
    ``RuntimeError`` when no C compiler is available; callers fall back to CasADi's
    virtual machine (the same numbers, slower).
    """
    from .cache import FLAGS, compiled

    return compiled(f, FLAGS if flags is None else tuple(flags))


def rk4_step(f: ca.Function, h: float, n_sub: int) -> ca.Function:
    """``plant_sample(x, u, F_e, p) -> x_next``: ``n_sub`` RK4 steps of size ``h/n_sub``.

    ``f`` has the signature of :func:`plant_function`.
    """
    nx = f.size1_in(0)
    np_ = f.size1_in(3)
    x = ca.SX.sym("x", nx)
    u = ca.SX.sym("u")
    F = ca.SX.sym("F_e")
    p = ca.SX.sym("p", np_)
    dt = h / n_sub
    xk = x
    for _ in range(n_sub):
        k1 = f(xk, u, F, p)
        k2 = f(xk + dt / 2 * k1, u, F, p)
        k3 = f(xk + dt / 2 * k2, u, F, p)
        k4 = f(xk + dt * k3, u, F, p)
        xk = xk + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    # Common subexpressions merged: every stage recomputed the plant's terms in the parameters
    # alone (the smooth surrogate's exp and log among them). The same operations on the same
    # operands, so the same numbers (checked bit-equal), in fewer instructions (RK4 x 5:
    # smooth 2119 -> 1130, exact 1354 -> 1031; the tuner's loop step 3303 -> 2313, its exp
    # 118 -> 42 and log 80 -> 4; re-measured 2026-12-18: 3305 -> 2314, 119 -> 43, 80 -> 4).
    return ca.Function("plant_sample", [x, u, F, p], [ca.cse(xk)], ["x", "u", "F_e", "p"], ["x_next"])

"""The tuning NLP's functions for IPOPT, each simulation run once per point.

Left to itself, ``nlpsol`` asks for the objective ``J`` and the constraint ``g`` in two calls,
and for their gradients in two more (``nlp_grad_f``, ``nlp_jac_g``). Each call reruns every
case's closed loop, because ``J`` and ``g`` come from the same simulations. Measured on the
VDC's default tuning (5 cases x 2 noise seeds, 0.6 s each): per IPOPT iteration two value
calls each of ``J`` and ``g`` (~0.4 s each) and the two gradients (~1.7-2.4 s each), one
reverse sweep each.

:class:`NLPOracle` instead evaluates, at a point ``x``, ``[J, g]`` once and their two gradients
together: one reverse sweep with two adjoint directions (``jtimes`` with the identity). The
numbers are those of the separate gradients to the bit (checked: ``J`` and ``g``'s gradients
built one by one with ``ca.gradient`` / ``ca.jacobian``), so IPOPT takes the same path. It
hands IPOPT memoised callbacks: ``f`` and ``g`` share one evaluation per point, ``grad_f`` and
``jac_g`` one derivative evaluation per point.
"""

from __future__ import annotations

from typing import Sequence

import casadi as ca
import numpy as np

from ..errors import interrupted
from ..sim.simulation import bound_buffers


class NLPOracle:
    """``J(x)`` (the mean of ``f_terms``'s costs) and ``g(x)`` (its scalar constraint), with
    their gradients, memoised on the last point of each kind."""

    def __init__(self, f_terms: ca.Function, nx: int, extra=None, beta: float = 200.0):
        """``extra``: another constraint (``x -> (value, gradient)``, ``value <= 1``) outside the
        simulations' graph (the damping floor, from the loop's eigenvalues), merged with ``g``
        by the same smooth maximum (``beta``: its sharpness, the tuner's ``LSE_BETA``)."""
        self.extra, self.beta = extra, float(beta)
        self._ex = None
        self._e: tuple = ()
        lg = ca.MX.sym("lg", nx)
        c, g = f_terms(lg)
        if g.numel() != 1:
            raise ValueError(f"the tuning NLP has one (smooth-maximum) constraint, not {g.numel()}")
        J = ca.sum1(c) / c.numel()
        self.nx, self.lg, self.J, self.g = nx, lg, J, g
        self._values = ca.Function("tune_values", [lg], [J, g])
        self._run_values = _Bound(self._values)
        self._derivatives: ca.Function | None = None  # built on first use (the costly graph)
        self._run_derivatives: _Bound | None = None
        self._vx = self._dx = None
        self._v: list[np.ndarray] = []
        self._d: list[np.ndarray] = []
        #: Set when an interrupt arrived inside an evaluation: every later one returns NaN
        #: at once, so IPOPT's line search gives up instead of simulating on.
        self.interrupted = False

    def values(self, x: np.ndarray) -> tuple[float, float]:
        """``(J, g)`` at ``x``."""
        key = np.asarray(x, dtype=float).tobytes()
        if key != self._vx:
            self._v = [float(v.item()) for v in self._run_values(key)]
            self._vx = key
        if self.extra is None:
            return self._v[0], self._v[1]
        c, _ = self._extra(key)
        return self._v[0], smooth_max([self._v[1], c], [None, None], self.beta)[0]

    def gradients(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dJ/dx, dg/dx)`` at ``x``, each of shape ``(nx,)``."""
        key = np.asarray(x, dtype=float).tobytes()
        if key != self._dx:
            if self._derivatives is None:
                both = ca.vertcat(self.J, self.g)
                self._derivatives = ca.Function(
                    "tune_gradients", [self.lg], [ca.jtimes(both, self.lg, ca.DM.eye(2), True).T])
                self._run_derivatives = _Bound(self._derivatives)
            D = self._run_derivatives(key)[0]
            self._d = [D[0, :].copy(), D[1, :].copy()]
            self._dx = key
        if self.extra is None:
            return self._d[0], self._d[1]
        self.values(x)  # the simulations' own g at x (memoised in _v)
        c, dc = self._extra(key)
        return self._d[0], smooth_max([self._v[1], c], [self._d[1], dc], self.beta)[1]

    def _extra(self, key: bytes) -> tuple[float, np.ndarray]:
        if key != self._ex:
            self._e = self.extra(np.frombuffer(key))
            self._ex = key
        return self._e

    def nlp(self) -> tuple[dict, dict]:
        """``nlpsol``'s problem and the options that route IPOPT's four calls here."""
        x = ca.MX.sym("x", self.nx)
        f_cb, g_cb = _Call(self, "f", self.nx), _Call(self, "g", self.nx)
        # kept alive with the solver: CasADi holds Python callbacks by reference only
        self._callbacks = (f_cb, g_cb, _Call(self, "grad_f", self.nx), _Call(self, "jac_g", self.nx))
        opts = {"grad_f": self._callbacks[2], "jac_g": self._callbacks[3],
                # IPOPT's multipliers are not used: no Lagrangian gradient to build
                "no_nlp_grad": True, "calc_lam_p": False}
        return {"x": x, "f": f_cb(x), "g": g_cb(x)}, opts


def smooth_max(values: Sequence[float], gradients: Sequence, beta: float) -> tuple[float, np.ndarray | None]:
    """The tuner's smooth maximum of ``|values|`` (``_lse`` of :mod:`~eha_design.tuning.tuner`, in
    NumPy) and its gradient from the values' ``gradients`` (``None`` entries: no gradient asked)."""
    z = np.asarray(values, dtype=float)
    a = np.sqrt(z**2 + 1e-12)
    m = float(np.max(a))
    w = np.exp(beta * (a - m))
    value = m + float(np.log(np.sum(w))) / beta
    if any(gr is None for gr in gradients):
        return value, None
    w = w / np.sum(w) * z / a
    return value, sum(wk * np.asarray(gr, dtype=float) for wk, gr in zip(w, gradients))


class _Bound:
    """One of the oracle's functions bound once to NumPy memory, work vector included
    (:func:`~eha_design.sim.simulation.bound_buffers`). A plain call allocates the work
    vector afresh each time: 187 MB for the default VDC tuning's gradients, whose page
    faults and zeroing cost 20 % of the call (measured: 0.76 s against 0.61 s, bit-equal)."""

    def __init__(self, f: ca.Function):
        self.f = f
        try:
            self.buffer, self.evaluate, self.args, self.results = bound_buffers(f)
        except ValueError:  # a structurally sparse result: through CasADi's matrices
            self.evaluate = None

    def __call__(self, x: bytes) -> list[np.ndarray]:
        if self.evaluate is None:
            out = self.f(np.frombuffer(x))
            return [np.asarray(ca.DM(v)) for v in (out if isinstance(out, (list, tuple)) else [out])]
        self.args[0].reshape(-1)[:] = np.frombuffer(x)
        self.evaluate()
        return self.results


class _Call(ca.Callback):
    """One of IPOPT's four calls (``f``, ``g``, ``grad_f``, ``jac_g``), answered by the oracle."""

    _OUT = {"f": [(1, 1)], "g": [(1, 1)], "grad_f": [(1, 1), (None, 1)], "jac_g": [(1, 1), (1, None)]}

    def __init__(self, oracle: NLPOracle, kind: str, nx: int):
        ca.Callback.__init__(self)
        self.oracle, self.kind, self.nx = oracle, kind, nx
        self.construct(f"tune_{kind}", {})

    def get_n_in(self) -> int:
        return 1 if self.kind in ("f", "g") else 2  # (x) in the problem; (x, p) as nlpsol's

    def get_n_out(self) -> int:
        return len(self._OUT[self.kind])

    def get_sparsity_in(self, i: int) -> ca.Sparsity:
        return ca.Sparsity.dense(self.nx, 1) if i == 0 else ca.Sparsity(0, 0)

    def get_sparsity_out(self, i: int) -> ca.Sparsity:
        r, c = self._OUT[self.kind][i]
        return ca.Sparsity.dense(self.nx if r is None else r, self.nx if c is None else c)

    def eval(self, arg: Sequence) -> list:
        o = self.oracle
        nan = [np.full(self.get_sparsity_out(i).shape, np.nan) for i in range(self.get_n_out())]
        if o.interrupted or interrupted():
            o.interrupted = True
            return nan
        try:
            return self._eval(np.asarray(arg[0], dtype=float).ravel())
        except KeyboardInterrupt:  # the CLI's Ctrl-C / SIGTERM: end IPOPT's run (see above)
            o.interrupted = True
            return nan

    def _eval(self, x: np.ndarray) -> list:
        o = self.oracle
        if self.kind == "f":
            return [o.values(x)[0]]
        if self.kind == "g":
            return [o.values(x)[1]]
        J, g = o.values(x)  # the values IPOPT already has: the memo answers
        dJ, dg = o.gradients(x)
        return [J, dJ[:, None]] if self.kind == "grad_f" else [g, dg[None, :]]

"""The one SymPy -> CasADi bridge.

Every numeric function of the toolkit (plant, controllers) is made here from SymPy
expressions; nothing downstream re-types an equation. The translation is a small,
explicit tree walk (instead of ``sympy.lambdify``) so that every construct has a
defined CasADi meaning - ``Piecewise`` becomes ``if_else``, ``Abs`` ``fabs`` - and an
unsupported one fails loudly instead of silently falling back to Python floats.
"""

from __future__ import annotations

from typing import Callable, Iterable, Mapping, Sequence

import casadi as ca
import sympy as sp

_FUNCTIONS: dict[type, Callable[[ca.SX], ca.SX]] = {
    sp.exp: ca.exp,
    sp.log: ca.log,
    sp.sin: ca.sin,
    sp.cos: ca.cos,
    sp.tan: ca.tan,
    sp.tanh: ca.tanh,
    sp.sinh: ca.sinh,
    sp.cosh: ca.cosh,
    sp.atan: ca.atan,
    sp.Abs: ca.fabs,
    sp.sign: ca.sign,
    sp.sqrt: ca.sqrt,
}


class _Translator:
    def __init__(self, table: Mapping[sp.Symbol, ca.SX]):
        self.cache: dict[sp.Basic, ca.SX] = dict(table)

    def __call__(self, e: sp.Basic) -> ca.SX:
        hit = self.cache.get(e)
        if hit is not None:
            return hit
        out = self._convert(e)
        self.cache[e] = out
        return out

    def _convert(self, e: sp.Basic) -> ca.SX:  # noqa: C901 - one case per SymPy node type
        if isinstance(e, sp.Symbol):
            raise KeyError(f"symbol {e} has no numeric input (add it to the function's inputs)")
        if e is sp.true:
            return ca.SX(1)
        if e is sp.false:
            return ca.SX(0)
        if e.is_Number or e.is_NumberSymbol:
            return ca.SX(float(e))
        if isinstance(e, sp.Add):
            out = self(e.args[0])
            for a in e.args[1:]:
                out = out + self(a)
            return out
        if isinstance(e, sp.Mul):
            out = self(e.args[0])
            for a in e.args[1:]:
                out = out * self(a)
            return out
        if isinstance(e, sp.Pow):
            base, ex = e.args
            if ex.is_Integer:
                n = int(ex)
                b = self(base)
                if n == -1:
                    return 1 / b
                if n < 0:
                    return 1 / ca.constpow(b, -n)
                return ca.constpow(b, n) if n != 1 else b
            if ex == sp.Rational(1, 2):
                return ca.sqrt(self(base))
            return self(base) ** self(ex)
        if isinstance(e, sp.Piecewise):
            # Last branch is the default; walk backwards building nested if_else.
            out = None
            for expr, cond in reversed(e.args):
                val = self(expr)
                out = val if out is None or cond is sp.true else ca.if_else(self(cond), val, out)
            return out
        if isinstance(e, sp.Max):
            args = [self(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = ca.fmax(out, a)
            return out
        if isinstance(e, sp.Min):
            args = [self(a) for a in e.args]
            out = args[0]
            for a in args[1:]:
                out = ca.fmin(out, a)
            return out
        if isinstance(e, sp.StrictGreaterThan):
            return self(e.lhs) > self(e.rhs)
        if isinstance(e, sp.GreaterThan):
            return self(e.lhs) >= self(e.rhs)
        if isinstance(e, sp.StrictLessThan):
            return self(e.lhs) < self(e.rhs)
        if isinstance(e, sp.LessThan):
            return self(e.lhs) <= self(e.rhs)
        if isinstance(e, sp.And):
            out = self(e.args[0])
            for a in e.args[1:]:
                out = ca.logic_and(out, self(a))
            return out
        if isinstance(e, sp.Or):
            out = self(e.args[0])
            for a in e.args[1:]:
                out = ca.logic_or(out, self(a))
            return out
        if isinstance(e, sp.Not):
            return ca.logic_not(self(e.args[0]))
        fn = _FUNCTIONS.get(type(e))
        if fn is not None:
            return fn(*[self(a) for a in e.args])
        raise NotImplementedError(f"no CasADi translation for SymPy {type(e).__name__}: {e}")


def to_casadi(
    exprs: Iterable[sp.Expr], table: Mapping[sp.Symbol, ca.SX]
) -> list[ca.SX]:
    """Translate SymPy expressions to CasADi SX, with ``table`` mapping symbols to SX.

    Shared subexpressions are translated once (the translator caches by node).
    """
    tr = _Translator(table)
    return [tr(sp.sympify(e)) for e in exprs]


def casadi_function(
    name: str,
    inputs: Sequence[tuple[str, Sequence[sp.Symbol]]],
    outputs: Sequence[tuple[str, Sequence[sp.Expr]]],
) -> ca.Function:
    """A CasADi ``Function`` from SymPy expressions.

    Parameters
    ----------
    name : str
        Name of the CasADi function (also the C symbol when exported).
    inputs : sequence of (name, symbols)
        Each input is a column vector whose entries are the given SymPy symbols.
    outputs : sequence of (name, expressions)
        Each output is a column vector of the given SymPy expressions.

    Returns
    -------
    casadi.Function
        Inputs and outputs named as given.
    """
    table: dict[sp.Symbol, ca.SX] = {}
    in_sx = []
    for in_name, syms in inputs:
        sx = ca.SX.sym(in_name, len(syms))
        for k, s in enumerate(syms):
            if s in table:
                raise ValueError(f"symbol {s} appears in two inputs of {name}")
            table[s] = sx[k]
        in_sx.append(sx)
    tr = _Translator(table)
    out_sx = [ca.vertcat(*[tr(sp.sympify(e)) for e in exprs]) if exprs else ca.SX(0, 1)
              for _, exprs in outputs]
    return ca.Function(
        name, in_sx, out_sx, [n for n, _ in inputs], [n for n, _ in outputs]
    )

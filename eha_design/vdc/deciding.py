r"""Bounded symbolic decisions for the proof checker: is an expression 0, is it > 0?

Two rules keep :func:`eha_design.vdc.verification.verify` honest and finite:

* **Numbers first.** An identity ``expr == 0`` must hold for every value of its symbols,
  so one point where ``expr`` is clearly not 0 refutes it at once. :func:`probe` evaluates
  ``expr`` at a few random points (values respecting each symbol's sign assumption) in
  50-digit arithmetic; a value beyond round-off of the terms' own size is a refutation,
  and no simplification is spent on it. Only expressions that vanish at every probe go
  to :func:`sympy.simplify`, which must bring them to exactly 0 (numbers never prove).
* **A time budget.** Every step of the proof runs inside :func:`time_budget`; when a step
  takes longer than its budget (default :data:`DEFAULT_BUDGET` seconds, ``eha-design
  verify --budget``), :class:`Undecided` is raised and the step is reported as "could not
  decide", which fails the proof. The alarm is ``SIGALRM`` (``setitimer``), set and
  cleared around each step; outside the main thread, or where the platform has no
  ``SIGALRM``, steps run without a budget. A signal is only seen between Python
  bytecodes, so one enormous C-level operation (a huge integer power) is not interrupted:
  the design parser refuses such expressions before they get here.
"""

from __future__ import annotations

import math
import random
import signal
import threading
from contextlib import contextmanager
from typing import Iterator

import mpmath
import sympy as sp

from ..errors import EHAInputError
from ..limits import MAX_VERIFY_BUDGET_S

#: Seconds each step of the proof may take before it is "could not decide".
DEFAULT_BUDGET = 120.0

#: Random points per probe, and the digits they are evaluated with.
PROBE_POINTS = 4
PROBE_DIGITS = 50
#: A probe value below this fraction of the terms' magnitude counts as round-off.
PROBE_TOLERANCE = mpmath.mpf(10) ** -30


class BudgetError(EHAInputError, ValueError):
    """A time budget that is not a number of seconds in (0, :data:`MAX_VERIFY_BUDGET_S`]."""


def check_budget(seconds: float | None) -> float | None:
    """``seconds`` as a float, or ``None`` (no limit); :class:`BudgetError` for anything the
    alarm timer cannot hold: not a number, not finite, not positive, above a day
    (:data:`~eha_design.limits.MAX_VERIFY_BUDGET_S`)."""
    if seconds is None:
        return None
    if isinstance(seconds, bool) or not isinstance(seconds, (int, float)):
        raise BudgetError(f"budget = {seconds!r} is not a number of seconds (None: no limit)")
    value = float(seconds)
    if not (math.isfinite(value) and 0 < value <= MAX_VERIFY_BUDGET_S):
        raise BudgetError(f"budget = {seconds!r} must be a number of seconds in (0, {MAX_VERIFY_BUDGET_S:g}] "
                          f"(None: no limit)")
    return value


class Undecided(RuntimeError):
    """A symbolic step could not be decided (time budget exhausted, or a form not analysed)."""

    def __init__(self, step: str, reason: str) -> None:
        super().__init__(f"{step}: could not decide ({reason})")
        self.step = step
        self.reason = reason


@contextmanager
def time_budget(seconds: float | None, step: str) -> Iterator[None]:
    """Raise :class:`Undecided` for ``step`` if the block runs longer than ``seconds``.

    ``None`` (or no ``SIGALRM`` in this thread) means no limit; any other value must pass
    :func:`check_budget`. The previous handler and timer are restored on the way out,
    whatever happens inside.
    """
    seconds = check_budget(seconds)  # before the handler is swapped: setitimer overflows on 1e10
    usable = (seconds is not None and hasattr(signal, "SIGALRM")
              and threading.current_thread() is threading.main_thread())
    if not usable:
        yield
        return

    def _expired(signum, frame):  # noqa: ARG001 - signal handler signature
        raise Undecided(step, f"time budget of {seconds:g} s exhausted")

    previous = signal.signal(signal.SIGALRM, _expired)
    old_delay, old_interval = signal.setitimer(signal.ITIMER_REAL, seconds)
    try:
        yield
    finally:
        signal.setitimer(signal.ITIMER_REAL, 0)
        signal.signal(signal.SIGALRM, previous)
        if old_delay:  # an outer timer was running: give it back what is left of it
            signal.setitimer(signal.ITIMER_REAL, old_delay, old_interval)


def _sample(sym: sp.Symbol, rng: random.Random) -> mpmath.mpf:
    """A random value within ``sym``'s assumptions (magnitudes near 1: identities hold for all)."""
    if sym.is_positive:
        return mpmath.mpf(rng.uniform(0.3, 3.0))
    if sym.is_nonnegative:
        return mpmath.mpf(rng.uniform(0.0, 3.0))
    if sym.is_negative:
        return mpmath.mpf(-rng.uniform(0.3, 3.0))
    return mpmath.mpf(rng.uniform(-3.0, 3.0))


def probe(expr: sp.Expr, seed: int = 0) -> bool:
    """``True`` if ``expr`` is clearly nonzero at some random point (a refutation of ``expr == 0``).

    ``False`` means "vanishes to round-off at every probe" (or could not be evaluated),
    never a proof. The magnitude that round-off is measured against is the sum of the
    absolute values of the expanded terms, so cancellation of large terms is not a
    refutation.
    """
    expr = sp.sympify(expr)
    if expr == 0:
        return False
    syms = sorted(expr.free_symbols, key=str)
    terms = sp.Add.make_args(expr)
    rng = random.Random(seed)
    with mpmath.workdps(PROBE_DIGITS):
        for _ in range(PROBE_POINTS):
            vals = {s: sp.Float(_sample(s, rng), PROBE_DIGITS) for s in syms}
            try:
                value = complex(expr.evalf(PROBE_DIGITS, subs=vals))
                scale = sum(abs(complex(t.evalf(PROBE_DIGITS, subs=vals))) for t in terms)
            except (TypeError, ValueError, ZeroDivisionError, OverflowError):
                continue  # a point outside the expression's domain proves nothing
            if not (abs(value) < float("inf")):
                continue
            if abs(value) > float(PROBE_TOLERANCE) * max(scale, 1e-300):
                return True
    return False


def is_zero(expr: sp.Expr) -> tuple[bool, sp.Expr]:
    """Decide ``expr == 0`` for all values of its symbols: numbers refute, simplification proves.

    Returns ``(holds, form)``: ``form`` is the simplified expression when it was
    simplified, the expanded one when a probe refuted it (no simplification spent).
    """
    expr = sp.expand(expr)
    if expr == 0:
        return True, sp.Integer(0)
    if probe(expr):
        return False, expr
    form = sp.simplify(expr)
    return form == 0, form


def sign_of(expr: sp.Expr) -> bool | None:
    """``True`` if ``expr > 0`` follows from the symbols' sign assumptions, ``False`` if
    ``expr <= 0`` does, ``None`` if neither can be decided."""
    for form in (expr, sp.factor(expr), sp.simplify(expr)):
        if form.is_positive:
            return True
        if form.is_nonpositive:
            return False
    return None

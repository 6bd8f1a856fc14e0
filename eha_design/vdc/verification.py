r"""The stability proof of a VDC design, machine-checked with SymPy.

Along the closed loop (plant model + control laws + adaptation laws, the estimation
errors ``T = theta - theta_hat`` kept symbolic) each accompanying function's rate is
brought to the form

    dv_i/dt = c_i e_i e_{i+1}            virtual power flow to the next subsystem
            - s_i e_{i-1} e_i            stabilizing term (gain of subsystem i)
            - l_i e_i^2                  local dissipation
            - sum_j c_ij T_ij kappa_ij   adaptation terms

and nothing else (any other term is reported as uncancelled). The weights ``w_i`` that
cancel every virtual power flow in ``sum_i w_i v_i`` are solved, not assumed; the
weighted total is then ``-sum b_i e_i^2`` plus adaptation terms (each shown <= 0 by
cases) plus the boundary flow ``w_n c_n e_n (u_ed - u_e)``, which vanishes when the
controller's output is the applied input.

The last step of the argument is checked too, not recited: the required-velocity
filter (seed (6), (34)) is derived from the design's required velocity and must be an
exponentially stable linear filter whose state is the position error (Routh-Hurwitz
under the gains' sign assumptions); every sign the argument uses and every divisor is
listed with the step that uses it; the reference smoothness the laws need is counted;
the boundedness chain that lets Barbalat's lemma apply is built from the laws' own
dependencies. Whatever cannot be decided fails the proof as "could not decide".

Every identity is decided by :func:`eha_design.vdc.deciding.is_zero`: random points refute
at once, only expressions that vanish there are simplified, and simplification to
exactly 0 is the only proof. Each step runs within a time budget.
"""

from __future__ import annotations

from collections.abc import Callable
import dataclasses
from dataclasses import dataclass, field

import sympy as sp

from ..plant import model
from .deciding import DEFAULT_BUDGET, Undecided, check_budget, is_zero, sign_of, time_budget
from .design import MACROS, REFERENCE, Derivation, Design, derive
from ..plant.params import PARAMETER_INFO

LEMMA = (
    "v_a >= sum a_i e_i^2 with a_i = w_i inertia_i / 2 > 0 and dv_a/dt <= -sum b_i e_i^2 with "
    "b_i > 0 give v_a bounded and e_i in L2 and Linf (Definition 2.4 and Lemmas 2.3-2.4 of the "
    "seed's [9], Zhu's VDC); with every signal of the boundedness chain bounded, de_i/dt is "
    "bounded, so e_i -> 0 (Lemma 2.5 of [9], a Barbalat-type lemma); the required-velocity filter "
    "then gives x_e -> x_ed."
)

#: Stands for the "form of dv_i/dt" check of every subsystem in the lists below.
EVERY_FORM = "form of dv_i/dt (every subsystem)"

#: What the argument takes for granted and no step can check: stated, with where it is used.
STATED_ASSUMPTIONS = (
    ("Each true parameter lies within its projection bounds [a, b]. The design is no plant's: "
     "where gains meet a plant, simulate, tune, montecarlo and the report check it "
     "(eha_design.controllers.vdc.outside_bounds).",
     ("adaptation terms <= 0 (inside, below a, above b)",)),
    ("The true parameters are constant (d theta/dt = 0).",
     (EVERY_FORM,)),
    ("The time derivatives of the required values (dP_ed, dw_ed, di_ed) are exact. An "
     "implementation that filters them (command filters, of which a law may take a share "
     "sigma_i beyond the flat trajectory's rate) adds the error inertia_i e_i (dr_i - "
     "dr_i_used) to dv_i/dt: the proof then gives boundedness "
     "of the errors in proportion to that error, not convergence to zero.",
     (EVERY_FORM, "boundedness chain (Barbalat)")),
    ("The applied input equals the command, u_e = u_ed: no saturation, and a dead zone "
     "either absent or exactly inverted. Saturation and an uncompensated dead zone leave "
     "the boundary term w_n e_n (u_ed - u_e) in dv_a/dt.",
     ("boundary flow vanishes when u_e = u_ed", "boundedness chain (Barbalat)")),
)
#: The statements alone (as before: derive.py and the JSON list them).
ASSUMPTIONS = tuple(a for a, _ in STATED_ASSUMPTIONS)

# Names of the steps (the names of their Checks).
FILTER_FORM = "required-velocity filter form"
FILTER_STABLE = "required-velocity filter stable (Routh-Hurwitz)"
SIGNS = "sign assumptions"
DIVISORS = "divisors are nonzero"
SMOOTHNESS = "reference smoothness"
CHAIN = "boundedness chain (Barbalat)"
WEIGHTS = "weights cancel every virtual power flow"
LOWER = "v_a bounded below (a_i > 0)"
DISSIPATION = "dissipation b_i > 0"
TOTAL = "weighted total"
BOUNDARY = "boundary flow vanishes when u_e = u_ed"
ADAPTATION = "adaptation terms <= 0 (inside, below a, above b)"
CLAIMED = "claimed weights"
#: Checks that compare with a published proof; they never decide whether this one holds.
INFORMATIONAL = frozenset({CLAIMED})


@dataclass(frozen=True)
class PowerFlow:
    """A cross term ``coefficient * e_from * e_to`` between neighbouring subsystems."""

    source: str
    target: str
    term: sp.Expr
    cancelled_by: sp.Expr | None

    def to_dict(self) -> dict:
        return {"from": self.source, "to": self.target, "term": str(self.term),
                "cancelled_by": None if self.cancelled_by is None else str(self.cancelled_by)}


@dataclass(frozen=True)
class Check:
    """One step of the proof: its name, whether it holds, and what was found.

    ``rests_on`` names failed steps this one could not be checked without; such a check
    fails too, but the reason is theirs (it is not repeated in the failures).
    """

    name: str
    holds: bool
    detail: str
    rests_on: tuple[str, ...] = ()


@dataclass(frozen=True)
class Assumption:
    """A premise of the argument and the steps that use it.

    ``shown`` is ``True`` when the verifier checked it (a sign declared on a symbol, a
    design value), ``False`` when it is taken for granted (stated, not shown).
    """

    statement: str
    used_in: tuple[str, ...]
    shown: bool

    def to_dict(self) -> dict:
        return {"statement": self.statement, "used_in": list(self.used_in), "shown": self.shown}


@dataclass(frozen=True)
class RequiredVelocityFilter:
    r"""``e_1 = v_er - v_e`` as a filter of the position error ``epsilon = x_ed - x_e``.

    ``e_1 = sum_k coefficients[k] d^k epsilon/dt^k`` with the characteristic polynomial
    ``polynomial`` in ``s``; ``hurwitz`` are the Routh-Hurwitz conditions (each > 0).
    """

    epsilon: sp.Symbol
    e1: sp.Expr
    coefficients: tuple[sp.Expr, ...]
    polynomial: sp.Expr
    hurwitz: tuple[sp.Expr, ...]

    def text(self) -> str:
        """``e1`` in the paper's signals: ``lambda*(x_ed - x_e) + d(x_ed - x_e)/dt``."""
        d_eps = sp.Symbol("d" + self.epsilon.name, real=True)
        return str(self.e1.subs({self.epsilon: sp.Symbol("(x_ed - x_e)"), d_eps: sp.Symbol("d(x_ed - x_e)/dt")}))

    def to_dict(self) -> dict:
        return {"position_error": "x_ed - x_e", "e1": self.text(),
                "characteristic_polynomial": str(self.polynomial),
                "hurwitz_conditions": [f"{c} > 0" for c in self.hurwitz]}


@dataclass(frozen=True)
class SubsystemRate:
    """``dv_i/dt`` of one subsystem along the closed loop, split into its parts."""

    name: str
    accompanying: sp.Expr
    rate: sp.Expr
    outgoing: sp.Expr
    stabilizing: sp.Expr
    local: sp.Expr
    adaptation: sp.Expr
    other: sp.Expr


@dataclass(frozen=True)
class VerificationResult:
    """Outcome of :func:`verify`: a status, the checks, and the proof's objects."""

    design: Design
    derivation: Derivation | None
    holds: bool
    checks: tuple[Check, ...]
    errors: tuple[sp.Symbol, ...]
    rates: tuple[SubsystemRate, ...]
    weights: tuple[sp.Expr | None, ...]
    power_flows: tuple[PowerFlow, ...]
    dissipation: tuple[sp.Expr, ...]
    total_rate: sp.Expr
    residual: sp.Expr
    adaptation_cases: tuple[dict, ...]
    claimed_weights_hold: bool | None
    failures: tuple[str, ...] = field(default=())
    assumptions: tuple[Assumption, ...] = ()
    filter: RequiredVelocityFilter | None = None
    #: Per required value (``v_er``, ``P_ed``, ...): the highest derivative of x_ed it takes.
    reference_orders: tuple[tuple[str, int], ...] = ()
    #: The boundedness chain: ``(signal, why it is bounded)`` in the order it is shown.
    boundedness: tuple[tuple[str, str], ...] = ()
    conclusions: tuple[str, ...] = ()

    @property
    def message(self) -> str:
        if self.holds:
            return "the stability proof holds"
        return "the stability proof fails: " + "; ".join(self.failures)

    def check(self, name: str) -> Check | None:
        """The check named ``name`` (``None`` if the proof did not get that far)."""
        return next((c for c in self.checks if c.name == name), None)


def _classify(expr: sp.Expr, e: list[sp.Symbol], i: int, T: set, kappa: set) -> dict[str, sp.Expr]:
    """Split ``expr`` (0-based subsystem ``i``) into outgoing/stabilizing/local/adaptation/other."""
    parts = {k: sp.Integer(0) for k in ("outgoing", "stabilizing", "local", "adaptation", "other")}
    for term in sp.Add.make_args(sp.expand(expr)):
        fs = term.free_symbols
        degs = {s: sp.degree(term, s) for s in e if s in fs}
        if fs & kappa and fs & T and not degs:
            parts["adaptation"] += term
        elif degs == {e[i]: 1, e[i + 1]: 1}:
            parts["outgoing"] += term
        elif i > 0 and degs == {e[i - 1]: 1, e[i]: 1}:
            parts["stabilizing"] += term
        elif degs == {e[i]: 2}:
            parts["local"] += term
        else:
            parts["other"] += term
    return parts


# --- the required-velocity filter ------------------------------------------------------------
def required_velocity_filter(design: Design) -> tuple[RequiredVelocityFilter | None, str]:
    r"""Derive ``e_1 = v_er - v_e`` as a linear differential expression of ``x_ed - x_e``.

    With ``x_e = x_ed - epsilon`` and ``v_e = dx_e/dt = dx_ed - depsilon`` the first error
    is an expression of the reference and ``epsilon, depsilon``. It is a filter of the
    position error only if it is linear in them with constant coefficients (gains, plant
    parameters) and nothing else is left: a leftover reference term would drive the
    position error away from 0 even with ``e_1 = 0``. Returns ``(filter, "")`` or
    ``(None, why)``, ``why`` starting with "could not decide" where the form is not one
    this check analyses.
    """
    eps = sp.Symbol("epsilon", real=True)
    d_eps = (eps, sp.Symbol("depsilon", real=True))  # the required velocity may use x_e only
    x_ed, dx_ed = REFERENCE[0], REFERENCE[1]
    e1 = sp.expand(design.required_velocity_definition.subs(model.x_e, x_ed - eps) - (dx_ed - d_eps[1]))
    constants = set(design.gains) | set(model.PARAMS)
    coefficients = []
    for k, d in enumerate(d_eps):
        c = sp.simplify(sp.diff(e1, d))
        if c.free_symbols & set(d_eps):
            return None, (f"could not decide: e1 = {e1} is not linear in the position error "
                          "(only linear filters are analysed)")
        if not c.free_symbols <= constants:
            return None, (f"could not decide: the coefficient {c} of d^{k}(x_ed - x_e)/dt^{k} in e1 = {e1} "
                          "is not constant (time-varying filters are not analysed)")
        coefficients.append(c)
    rest = e1 - sum(c * d for c, d in zip(coefficients, d_eps))
    zero, rest_form = is_zero(rest)
    if not zero:
        if rest_form.free_symbols & set(d_eps):
            return None, f"could not decide: e1 = {e1} is not a linear filter of the position error"
        return None, (f"e1 = {e1} is not driven by the position error alone: with e1 = 0 the position "
                      f"error x_ed - x_e obeys a filter forced by {rest_form}, so e1 -> 0 does not "
                      "give x_e -> x_ed")
    s = sp.Symbol("s")
    while coefficients and is_zero(coefficients[-1])[0]:
        coefficients.pop()
    if len(coefficients) < 2:
        return None, (f"e1 = {e1} has no dynamics in the position error: the position error is not "
                      "the filter's state")
    poly = sp.Add(*[c * s**k for k, c in enumerate(coefficients)])
    return RequiredVelocityFilter(eps, e1, tuple(coefficients), poly, _hurwitz(coefficients)), ""


def _hurwitz(c: list[sp.Expr]) -> tuple[sp.Expr, ...]:
    """Routh-Hurwitz conditions of ``sum c_k s^k``: the leading coefficient and the leading
    principal minors of the Hurwitz matrix of the normalised polynomial, each > 0."""
    n = len(c) - 1
    a = [sp.simplify(c[n - k] / c[n]) for k in range(n + 1)]  # a_0 = 1 (monic), a_k of s^(n-k)
    H = sp.Matrix(n, n, lambda i, j: a[2 * j - i + 1] if 0 <= 2 * j - i + 1 <= n else 0)
    return (c[n],) + tuple(sp.factor(H[:k, :k].det()) for k in range(1, n + 1))


# --- derivative orders ---------------------------------------------------------------------
_NONSMOOTH = (sp.Abs, sp.sign, sp.Piecewise, sp.Min, sp.Max, sp.Heaviside)


class _Orders:
    """How often the laws differentiate the reference, the load force and each non-smooth
    function: ``of(expr, k)`` maps ``"x_ed"``, ``"F_e"``, ``str(atom)`` to the highest
    order the ``k``-th time derivative of ``expr`` needs, and ``"state:<name>"`` to 0 for
    every state that derivative depends on.

    Derivatives follow the closed loop: a required value's rate is the rate of its
    definition (``dP_ed`` of ``P_ed``'s law), a state's rate is the plant's, an
    estimate's rate is the P-function's ``k (e Y + c kappa)``.
    """

    def __init__(self, design: Design, der: Derivation) -> None:
        self.definitions = dict(der.required_values())
        self.d_of = {s.d_required: s.required for s in design.subsystems}
        self.plant = dict(zip(model.STATE, model.state_derivative(design.control_input)))
        self.control = design.control_input
        self.hat_rate = {p.hat: (y + p.kappa) for law in der.laws
                         for p, y in zip(law.subsystem.parameters, law.update)}
        self.signals = set(model.STATE) | {model.F_e} | set(REFERENCE) | set(self.definitions) \
            | set(self.d_of) | set(self.hat_rate)
        self._memo: dict[tuple[sp.Basic, int], dict[str, int]] = {}

    @staticmethod
    def _join(*ds: dict[str, int]) -> dict[str, int]:
        out: dict[str, int] = {}
        for d in ds:
            for key, order in d.items():
                out[key] = max(out.get(key, order), order)
        return out

    def of(self, expr: sp.Expr, k: int) -> dict[str, int]:
        atoms = {str(a): k for a in sp.sympify(expr).atoms(*_NONSMOOTH) if a.free_symbols & self.signals}
        return self._join(atoms, *(self.symbol(s, k) for s in expr.free_symbols))

    def symbol(self, sym: sp.Symbol, k: int) -> dict[str, int]:
        key = (sym, k)
        if key not in self._memo:
            self._memo[key] = self._symbol(sym, k)
        return self._memo[key]

    def _symbol(self, sym: sp.Symbol, k: int) -> dict[str, int]:
        if sym in REFERENCE:
            return {"x_ed": REFERENCE.index(sym) + k}
        if sym == model.F_e:
            return {"F_e": k}
        if sym == self.control:  # the applied input is the command (u_e = u_ed)
            return {f"state:{sym}": 0}
        if sym in self.plant:
            return self._join({f"state:{sym}": 0}, self.of(self.plant[sym], k - 1) if k else {})
        if sym in self.hat_rate:
            return self.of(self.hat_rate[sym], k - 1) if k else {}
        if sym in self.definitions:
            return self.of(self.definitions[sym], k)
        if sym in self.d_of:
            return self.of(self.definitions[self.d_of[sym]], k + 1)
        return {}


# --- the proof ---------------------------------------------------------------------------------
class _Proof:
    """The state of one verification: the checks so far and the signs each step used."""

    def __init__(self, budget: float | None) -> None:
        self.budget = budget
        self.checks: list[Check] = []
        self.failures: list[str] = []
        self.signs: dict[sp.Symbol, set[str]] = {}
        self.divisors: list[tuple[sp.Expr, str]] = []

    def add(self, name: str, holds: bool, detail: str, failure: str | None = None,
            rests_on: tuple[str, ...] = ()) -> bool:
        self.checks.append(Check(name, holds, detail, rests_on))
        if not holds and name not in INFORMATIONAL and not rests_on:
            self.failures.append(failure or f"{name}: {detail}")
        return holds

    def failed(self, *names: str) -> tuple[str, ...]:
        """Those of ``names`` (or name prefixes ending in '*') that are failed checks."""
        out = []
        for c in self.checks:
            if not c.holds and any(c.name == n or (n.endswith("*") and c.name.startswith(n[:-1])) for n in names):
                out.append(c.name)
        return tuple(dict.fromkeys(out))

    def step(self, name: str, body: Callable[[], None]) -> bool:
        """Run ``body`` within the budget; a budget overrun fails ``name`` as undecided."""
        try:
            with time_budget(self.budget, name):
                body()
            return True
        except Undecided as exc:
            self.add(exc.step, False, f"could not decide ({exc.reason})")
            return False

    def positive(self, expr: sp.Expr, step: str) -> bool | None:
        """``expr > 0`` from the sign assumptions; records which symbols' signs ``step`` used."""
        verdict = sign_of(expr)
        for sym in expr.free_symbols:
            if sym.is_positive or sym.is_nonnegative:
                self.signs.setdefault(sym, set()).add(step)
        return verdict


def verify(design: Design, derivation: Derivation | None = None,
           budget: float | None = DEFAULT_BUDGET) -> VerificationResult:
    """Check the stability proof of ``design`` (see the module docstring).

    Parameters
    ----------
    design : Design
    derivation : Derivation, optional
        The laws to check (default: :func:`eha_design.vdc.design.derive` of ``design``).
    budget : float or None
        Seconds each step may take before it fails as "could not decide" (``None``: no
        limit).

    Returns a :class:`VerificationResult`; a proof that fails is a result with
    ``holds=False`` and the reasons in ``failures``, not an exception. A ``budget`` that is
    not finite, not positive or above :data:`eha_design.limits.MAX_VERIFY_BUDGET_S` raises
    :class:`~eha_design.vdc.deciding.BudgetError` (a ``ValueError``) before any work.
    """
    budget = check_budget(budget)
    pf = _Proof(budget)
    n = len(design.subsystems)
    e = [sp.Symbol(f"e{k + 1}", real=True) for k in range(n + 1)]
    der = derivation if derivation is not None else _derivation_stage(pf, design)
    if der is None:
        return _result(pf, design, None, e)
    rate_of = dict(zip(model.STATE, model.state_derivative(design.control_input)))
    _balance_stage(pf, design, rate_of)
    _regressor_stage(pf, der)
    rates, T_syms = _rates_stage(pf, design, der, e, rate_of)
    weights, flows, dissipation, totals, cases = _lyapunov_stage(pf, design, der, rates, e, T_syms)
    filt, ref_orders, nonsmooth, chain = _side_conditions(pf, design, der)
    claimed_ok = _claimed_stage(pf, design, weights)
    return _result(pf, design, der, e, rates, weights, flows, dissipation, totals, cases, claimed_ok,
                   filt, ref_orders, nonsmooth, chain)


def _derivation_stage(pf: _Proof, design: Design) -> Derivation | None:
    """0. The laws themselves (regressors are solved, which simplifies); ``None`` if that fails."""
    der_box: list[Derivation] = []
    pf.step("derivation", lambda: der_box.append(derive(design)))
    return der_box[0] if der_box else None


def _balance_stage(pf: _Proof, design: Design, rate_of: dict) -> None:
    """1. The design's balances are the plant's: random points first, then simplification."""
    for s in design.subsystems:
        name = f"balance of {s.name}"

        def balance(s=s, name=name):
            zero, diff = is_zero(s.inertia * rate_of[s.flow] - s.dynamics)
            if zero:
                pf.add(name, True, f"{s.inertia} d{s.flow}/dt = {s.dynamics} is the plant model")
            else:
                pf.add(name, False, f"the model has the additional term(s) {diff}",
                       f"dynamics of subsystem '{s.name}' differ from the plant model: "
                       f"the model has the additional term(s) {diff}")
        pf.step(name, balance)


def _regressor_stage(pf: _Proof, der: Derivation) -> None:
    """2. Regressor identities Y theta + known == model terms; every parameter used; every
    other plant parameter in the laws declared known."""
    for law in der.laws:
        s = law.subsystem
        name = f"regressor of {s.name}"

        def regressor(law=law, s=s, name=name):
            ok, d = is_zero(law.regressor.reproduce() - law.model_terms)
            pf.add(name, ok, "Y theta + known equals the model terms" if ok else f"differs by {d}",
                   None if ok else f"regressor of '{s.name}' does not reproduce the model (differs by {d})")
            for p, y in zip(s.parameters, law.regressor.Y):
                if y == 0:
                    pf.add(f"parameter {p.name} used", False, "its regressor entry is 0",
                           f"parameter {p.name} = {p.theta} does not appear in the model terms of '{s.name}'")
        pf.step(name, regressor)
        _known_parameters(pf, law)


def _rates_stage(pf: _Proof, design: Design, der: Derivation, e: list, plant_rate: dict
                 ) -> tuple[list[SubsystemRate], dict]:
    """3. dv_i/dt along the closed loop, with the PLANT's dynamics, in error coordinates,
    split into the VDC form; stops at the first subsystem whose form fails. Returns the
    rates and the symbols ``T_<p>`` of the estimation errors."""
    subs, n = design.subsystems, len(design.subsystems)
    to_errors = {s.required: s.flow + e[k] for k, s in enumerate(subs)}
    to_errors[design.command] = design.control_input + e[n]
    T_syms = {p.name: sp.Symbol(f"T_{p.name}", real=True) for p in design.parameters}
    hat_to_T = {p.hat: p.theta - T_syms[p.name] for p in design.parameters}
    rates: list[SubsystemRate] = []
    for k, (s, law) in enumerate(zip(subs, der.laws)):
        name = f"form of dv_{k + 1}/dt ({s.name})"

        def form(k=k, s=s, law=law, name=name):
            next_flow = law.next_required - e[k + 1]  # the next flow, as its required value - e_{k+1}
            pf.divisors.append((s.coupling, f"control law of {s.name} ({s.next_required} = effort / coupling)"))
            inertia_rate = (s.inertia * plant_rate[s.flow]).subs(s.next_flow, next_flow)
            adapt = sp.Integer(0)
            for p, y_s in zip(s.parameters, law.update):
                dhat = p.k_sym * (y_s + p.c_sym * p.kappa)  # Definition 1
                adapt += -(p.theta - p.hat) * dhat / p.k_sym  # d/dt (theta - hat)^2/(2k), theta const
                pf.divisors.append((p.k_sym, f"accompanying function of {s.name} ((theta - hat)^2 / (2 k_{p.name}))"))
            rate = s.error * (s.inertia * s.d_required - inertia_rate) + adapt
            rate = sp.expand(rate.subs(to_errors).subs(hat_to_T))
            parts = _classify(rate, e, k, set(T_syms.values()), {p.kappa for p in design.parameters})
            zero, other = is_zero(parts["other"])
            rates.append(SubsystemRate(s.name, law.accompanying, rate, parts["outgoing"],
                                       parts["stabilizing"], parts["local"], parts["adaptation"], other))
            pf.add(name, zero, f"= {parts['outgoing']} + {parts['stabilizing']} + {parts['local']} + adaptation"
                   + ("" if zero else f" + UNCANCELLED {other}"),
                   None if zero else f"dv_{k + 1}/dt of '{s.name}' has terms outside the VDC form: {other}")
        if not pf.step(name, form):
            break
    return rates, T_syms


def _lyapunov_stage(pf: _Proof, design: Design, der: Derivation, rates: list, e: list, T_syms: dict) -> tuple:
    """4.-6. Weights, dissipation, lower bound, total, adaptation cases; each needs every
    dv_i/dt. Returns ``(weights, flows, dissipation, totals, cases)``."""
    n = len(design.subsystems)
    weights: list[sp.Expr | None] = [None] * n
    flows: list[PowerFlow] = []
    dissipation: list[sp.Expr] = []
    totals = {"total": sp.Integer(0), "residual": sp.Integer(0)}
    cases: list[dict] = []
    if len(rates) == n:
        pf.step(WEIGHTS, lambda: _weights(pf, design, rates, e, weights, flows))
        if all(w is not None for w in weights):
            pf.step(TOTAL, lambda: _total(pf, design, der, rates, e, weights, dissipation, totals))
        else:
            for name in (LOWER, DISSIPATION, TOTAL, BOUNDARY):
                pf.add(name, False, "needs the weights", rests_on=(WEIGHTS,))
        pf.step(ADAPTATION, lambda: _adaptation(pf, design, rates, weights, T_syms, cases))
    else:
        undone = pf.failed("form of dv_*") or ("form of dv_i/dt",)
        for name in (WEIGHTS, LOWER, DISSIPATION, TOTAL, BOUNDARY, ADAPTATION):
            pf.add(name, False, "needs every dv_i/dt", rests_on=undone)
    return weights, flows, dissipation, totals, cases


def _side_conditions(pf: _Proof, design: Design, der: Derivation) -> tuple:
    """7. The required-velocity filter (e1 -> 0 must give x_e -> x_ed), 8. reference
    smoothness, 9. signs and divisors, 10. the boundedness chain. Returns ``(filter,
    reference orders, non-smooth functions, chain)``."""
    filt_box: list[RequiredVelocityFilter] = []
    pf.step(FILTER_FORM, lambda: _filter(pf, design, filt_box))
    filt = filt_box[0] if filt_box else None
    orders_box: list[tuple] = []
    pf.step(SMOOTHNESS, lambda: orders_box.append(_smoothness(pf, design, der)))
    ref_orders, nonsmooth = orders_box[0] if orders_box else ((), {})
    pf.step(SIGNS, lambda: _signs(pf, design))
    chain: list[tuple[str, str]] = []
    pf.step(CHAIN, lambda: _chain(pf, design, der, chain))
    return filt, ref_orders, nonsmooth, chain


def _claimed_stage(pf: _Proof, design: Design, weights: list) -> bool | None:
    """11. The claimed weights (a published proof's), if given: equal up to a positive scale?"""
    if design.claimed_weights is None or not all(w is not None for w in weights):
        return None
    cw = design.claimed_weights
    claimed_ok = all(is_zero(cw[k] * weights[0] - weights[k] * cw[0])[0] for k in range(len(weights)))
    pf.add(CLAIMED, claimed_ok,
           "equal to the derived ones up to scale" if claimed_ok else
           "differ from the derived ones: " + ", ".join(f"w{k + 1}: claimed {c}, derived {d}"
                                                        for k, (c, d) in enumerate(zip(cw, weights))))
    return claimed_ok


def _known_parameters(pf: _Proof, law) -> None:
    """Every plant parameter a law uses is estimated or declared known (``known`` in the file)."""
    s = law.subsystem
    name = f"known parameters of {s.name}"
    used = {}
    for what, expr in [(f"the control law ({s.next_required})", law.next_required)] + [
            (f"the update function of {p.name}", y) for p, y in zip(s.parameters, law.update)]:
        for sym in sorted(expr.free_symbols & set(model.PARAMS), key=str):
            used.setdefault(sym, what)
    missing = [f"{sym} (in {what})" for sym, what in used.items() if sym not in s.known]
    if missing:
        pf.add(name, False, "neither estimated nor declared known: " + ", ".join(missing),
               f"'{s.name}': the law uses " + ", ".join(missing) + " as known exactly, but the design "
               "neither estimates it (a parameter of the subsystem) nor lists it in 'known'")
    else:
        pf.add(name, True, "known exactly: " + (", ".join(f"{sym} (in {w})" for sym, w in used.items()) or "none"))


def _weights(pf: _Proof, design: Design, rates, e, weights, flows) -> None:
    """Weights that cancel every virtual power flow between neighbours. Where a flow is not
    cancelled, a free positive placeholder weight carries the chain on, so that each
    uncancelled flow is reported once, for itself."""
    subs = design.subsystems
    n = len(subs)
    w1 = 1 / subs[0].coupling
    pf.divisors.append((subs[0].coupling, "weight w1 = 1 / coupling of " + subs[0].name))
    problems = []
    if pf.positive(w1, WEIGHTS) is True:
        weights[0] = w1
    else:
        problems.append(f"w1 = {w1} (1 / the coupling of '{subs[0].name}') is not positive")
    work = [w1] + [sp.Symbol(f"w{k + 1}", positive=True) for k in range(1, n)]
    for k in range(n - 1):
        out_coef = sp.simplify(rates[k].outgoing / (e[k] * e[k + 1]))
        stab_coef = sp.simplify(rates[k + 1].stabilizing / (e[k] * e[k + 1]))
        term = out_coef * e[k] * e[k + 1]
        if out_coef == 0 or stab_coef == 0:
            flows.append(PowerFlow(subs[k].name, subs[k + 1].name, term, None))
            problems.append(f"virtual power flow {term} from '{subs[k].name}' to '{subs[k + 1].name}' is not "
                            f"cancelled: '{subs[k + 1].name}' has no stabilizing term in e{k + 1}")
            continue
        pf.divisors.append((stab_coef, f"weight w{k + 2} = -w{k + 1} * flow / stabilizing term of {subs[k + 1].name}"))
        w_next = sp.simplify(-work[k] * out_coef / stab_coef)
        if pf.positive(w_next, WEIGHTS) is not True:
            flows.append(PowerFlow(subs[k].name, subs[k + 1].name, term, None))
            problems.append(f"the weight w{k + 2} = {w_next} that cancels {term} is not positive"
                            + ("" if pf.positive(w_next, WEIGHTS) is False else " (could not decide its sign)"))
            continue
        work[k + 1] = w_next
        if weights[k] is not None:
            weights[k + 1] = w_next
        flows.append(PowerFlow(subs[k].name, subs[k + 1].name, term, stab_coef * e[k] * e[k + 1]))
    ok = all(w is not None for w in weights) and not problems
    detail = ", ".join(f"w{k + 1} = {w}" for k, w in enumerate(weights)) + "".join(f"; {p}" for p in problems)
    pf.checks.append(Check(WEIGHTS, ok, detail))
    pf.failures.extend(problems)


def _total(pf: _Proof, design: Design, der, rates, e, weights, dissipation, totals) -> None:
    """The weighted total, its residual, the dissipation b_i and the lower bound a_i."""
    n = len(design.subsystems)
    a_terms = [sp.simplify(w * law.subsystem.inertia / 2) for w, law in zip(weights, der.laws)]
    bad_a = [f"a{k + 1} = {a}" + ("" if pf.positive(a, LOWER) is False else " (could not decide)")
             for k, a in enumerate(a_terms) if pf.positive(a, LOWER) is not True]
    pf.add(LOWER, not bad_a, "v_a >= " + " + ".join(f"({a}) e{k + 1}^2" for k, a in enumerate(a_terms))
           + ("" if not bad_a else "; not positive: " + ", ".join(bad_a)))
    total = sp.expand(sum(w * r.rate for w, r in zip(weights, rates)))
    boundary = sp.expand(weights[-1] * rates[-1].outgoing)
    adaptation = sp.expand(sum(w * r.adaptation for w, r in zip(weights, rates)))
    local = sp.Integer(0)
    bad_b = []
    for k, (w, r) in enumerate(zip(weights, rates)):
        b = sp.simplify(-w * r.local / e[k] ** 2)
        dissipation.append(b)
        local += -b * e[k] ** 2
        verdict = pf.positive(b, DISSIPATION)
        if verdict is not True:
            bad_b.append(f"b{k + 1} = {b}"
                         + (" is not positive" if verdict is False else ": could not decide its sign"))
    pf.add(DISSIPATION, not bad_b, ", ".join(f"b{k + 1} = {b}" for k, b in enumerate(dissipation))
           + ("" if not bad_b else "; " + "; ".join(bad_b)), "; ".join(bad_b) or None)
    zero, residual = is_zero(total - (local + adaptation + boundary))
    residual = sp.Integer(0) if zero else residual
    totals["total"], totals["residual"] = total, residual
    pf.add(TOTAL, zero, f"dv_a/dt = {local} + adaptation + {boundary}; residual {residual}",
           None if zero else f"the weighted total has an uncancelled residual {residual}")
    pf.add(BOUNDARY, is_zero(boundary.subs(e[n], 0))[0],
           f"{boundary} with e{n + 1} = {design.command} - {design.control_input}")


def _adaptation(pf: _Proof, design: Design, rates, weights, T_syms, cases) -> None:
    """Adaptation terms <= 0 in every case of Definition 1, for theta in [a, b] (a < b)."""
    s1, s2 = sp.symbols("sigma_1 sigma_2", nonnegative=True)
    bad = []
    for k, s in enumerate(design.subsystems):
        w = weights[k] if weights[k] is not None else sp.Integer(1)
        for p in s.parameters:
            T = T_syms[p.name]
            coef = sp.simplify(rates[k].adaptation.coeff(T).coeff(p.kappa))  # expect -c
            term = w * coef * T * p.kappa
            a, b = p.a_sym, p.b_sym
            inside = term.subs(p.kappa, 0)
            below = term.subs({T: (a + s1) - (a - s2), p.kappa: a - (a - s2)})  # theta = a+s1, hat = a-s2
            above = term.subs({T: (b - s1) - (b + s2), p.kappa: b - (b + s2)})  # theta = b-s1, hat = b+s2
            verdict = {
                "parameter": p.name, "subsystem": s.name, "term": str(term),
                "inside": bool(is_zero(inside)[0]),
                "below_a": pf.positive(below, ADAPTATION) is False,  # decided <= 0
                "above_b": pf.positive(above, ADAPTATION) is False,
            }
            cases.append(verdict)
            if not (verdict["inside"] and verdict["below_a"] and verdict["above_b"]):
                bad.append(p.name)
    pf.add(ADAPTATION, not bad, f"{len(cases)} parameters, 3 cases each"
           + ("" if not bad else "; not <= 0 in every case: " + ", ".join(bad)),
           None if not bad else "adaptation term of " + ", ".join(bad) + " is not <= 0 in every case")


def _filter(pf: _Proof, design: Design, out: list) -> None:
    filt, why = required_velocity_filter(design)
    rv = f"{design.required_velocity} = {design.required_velocity_definition}"
    if filt is None:
        pf.add(FILTER_FORM, False, f"{rv}: {why}")
        pf.add(FILTER_STABLE, False, "needs the filter", rests_on=(FILTER_FORM,))
        return
    out.append(filt)
    x = "(x_ed - x_e)"
    terms = " + ".join(f"({c}) d^{k}{x}/dt^{k}" if k else f"({c}) {x}" for k, c in enumerate(filt.coefficients))
    pf.add(FILTER_FORM, True, f"{rv} gives e1 = v_er - v_e = {terms}: a linear filter driven by e1 "
           "whose state is the position error")
    pf.divisors.append((filt.coefficients[-1], "the filter's leading coefficient (normalising the polynomial)"))
    verdicts = [(c, pf.positive(c, FILTER_STABLE)) for c in filt.hurwitz]
    if all(v is True for _, v in verdicts):
        pf.add(FILTER_STABLE, True, f"characteristic polynomial {filt.polynomial}; Routh-Hurwitz: "
               + ", ".join(f"{c} > 0" for c in filt.hurwitz) + " (from the sign assumptions)")
    else:
        bad = [f"{c} > 0 " + ("is false" if v is False else "could not be decided") for c, v in verdicts
               if v is not True]
        roots = sp.roots(filt.polynomial, sp.Symbol("s"))
        pf.add(FILTER_STABLE, False, f"characteristic polynomial {filt.polynomial} (roots "
               + ", ".join(map(str, roots)) + "): Routh-Hurwitz condition " + "; ".join(bad)
               + ("" if all(v is False for _, v in verdicts if v is not True) else " (could not decide)"))


def _smoothness(pf: _Proof, design: Design, der) -> tuple:
    """The highest derivative of x_ed (and F_e) each law takes and each rate the proof uses."""
    orders = _Orders(design, der)
    laws = [(design.required_velocity, orders.of(design.required_velocity_definition, 0))]
    laws += [(law.subsystem.next_required, orders.of(law.next_required, 0)) for law in der.laws]
    rates = orders._join(*(orders.symbol(s.required, 1) for s in design.subsystems))
    available = len(REFERENCE) - 1
    need = rates.get("x_ed", 0)
    per_law = tuple((str(r), o.get("x_ed", 0)) for r, o in laws)
    detail = ("x_ed derivatives taken: " + ", ".join(f"{r}: {k}" for r, k in per_law)
              + "; the rates the proof uses (" + ", ".join(f"d{s.required}" for s in design.subsystems)
              + f") need x_ed up to order {need}" + (f" and F_e up to order {rates['F_e']}" if "F_e" in rates else "")
              + f"; the reference chain has {available}")
    pf.add(SMOOTHNESS, need <= available, detail + ("" if need <= available else
           ": its derivative is truncated (the exact rate of the required velocity is not known)"))
    nonsmooth = {k: v for k, v in rates.items() if k not in ("x_ed", "F_e") and not k.startswith("state:") and v > 0}
    return per_law, {"x_ed": need, "F_e": rates.get("F_e", 0), "nonsmooth": nonsmooth}


def _signs(pf: _Proof, design: Design) -> None:
    """Every sign the steps used is an assumption on a symbol, every P-function constant is
    checked against the design's values, every divisor is nonzero."""
    lines, bad = [], []
    for sym in sorted(pf.signs, key=str):
        lines.append(f"{sym} {'> 0' if sym.is_positive else '>= 0'} ({_sign_source(sym, design)}): "
                     + ", ".join(sorted(pf.signs[sym])))
    for p in design.parameters:
        for what, ok in ((f"k_{p.name} = {p.k:g} > 0", p.k > 0), (f"c_{p.name} = {p.c:g} > 0", p.c > 0),
                         (f"a_{p.name} = {p.a:g} < b_{p.name} = {p.b:g}", p.a < p.b)):
            if not ok:
                bad.append(what + " is false")
    lines.append(f"k > 0, c > 0, a < b of every parameter ({len(design.parameters)}, design values): {ADAPTATION}, "
                 "accompanying functions")
    pf.add(SIGNS, not bad, "; ".join(lines) + ("" if not bad else "; " + "; ".join(bad)))
    undecided = [f"{d} ({where})" for d, where in pf.divisors if not (d.is_nonzero or sign_of(d) is True)]
    pf.add(DIVISORS, not undecided, f"{len(pf.divisors)} divisions, each by a nonzero expression"
           if not undecided else "could not decide that these are nonzero: " + "; ".join(undecided))


def _sign_source(sym: sp.Symbol, design: Design) -> str:
    if sym in design.gains:
        return "gain, declared positive"
    if sym.name in PARAMETER_INFO:
        return f"plant parameter, rule '{PARAMETER_INFO[sym.name][0]}'"
    if sym.name.startswith(("k_", "c_")):
        return "P-function constant, checked against the design's value"
    if sym.name.startswith("sigma_"):
        return "distance to a projection bound"
    return "declared"


def _chain(pf: _Proof, design: Design, der, chain: list) -> None:
    """The signals shown bounded, in order, and from what; then e_i -> 0 by Barbalat."""
    needed = (WEIGHTS, LOWER, DISSIPATION, TOTAL, BOUNDARY, ADAPTATION, FILTER_FORM, FILTER_STABLE, SMOOTHNESS)
    subs = design.subsystems
    chain.append(("v_a", f"dv_a/dt <= -sum b_i e_i^2 <= 0 with u_e = u_ed ({TOTAL}, {DISSIPATION}, {ADAPTATION}, "
                         f"{BOUNDARY}), so v_a(t) <= v_a(0)"))
    chain.append((", ".join(f"e{k + 1}" for k in range(len(subs))) + " in Linf", f"v_a >= sum a_i e_i^2 ({LOWER})"))
    chain.append(("every estimate theta_hat", "v_a >= w_i (theta - theta_hat)^2 / (2 k) with w_i > 0, k > 0 and "
                  "theta constant"))
    chain.append((", ".join(f"e{k + 1}" for k in range(len(subs))) + " in L2",
                  f"integral of sum b_i e_i^2 <= v_a(0) ({DISSIPATION})"))
    chain.append(("x_ed - x_e, dx_ed - dx_e", f"e1 through the exponentially stable filter ({FILTER_STABLE})"))
    chain.append(("x_e, v_e", f"the position error and the reference ({SMOOTHNESS}: x_ed and its derivatives "
                  "bounded, an assumption on the reference)"))
    bounded = {model.x_e, model.v_e, model.F_e} | set(REFERENCE) | {p.hat for p in design.parameters}
    orders = _Orders(design, der)
    problems = []
    for k, law in enumerate(der.laws):
        s = law.subsystem
        pending = []
        # The states the law needs, through the rates of the required values it uses
        # (dP_ed needs dv_e, which needs P_e): each must be shown bounded before.
        states = {x for x in model.STATE if f"state:{x}" in orders.of(law.next_required, 0)}
        deps = set(law.next_required.free_symbols) | states
        for sym in sorted(states - bounded, key=str):
            pending.append(str(sym))
        singular = _singular_parts(law.next_required, orders.signals)
        if pending or singular:
            problems.append(f"{s.next_required} needs " + ", ".join(pending + singular)
                            + " (not shown bounded before it)")
            break
        used = sorted((str(x) for x in deps & orders.signals), key=str)
        chain.append((str(s.next_required), "a locally bounded function of bounded signals: " + ", ".join(used)))
        if k + 1 < len(subs):
            nxt = subs[k + 1]
            chain.append((str(nxt.flow), f"{nxt.required} - e{k + 2}"))
            bounded.add(nxt.flow)
        else:
            chain.append((str(design.control_input), f"= {design.command} (u_e = u_ed)"))
            bounded.add(design.control_input)
    if not problems:  # de_i/dt = dr_i - d(flow_i)/dt: the rates' states must be bounded too
        late = sorted({str(x) for sub in subs for x in model.STATE + (design.control_input,)
                       if f"state:{x}" in orders.symbol(sub.required, 1)} - {str(b) for b in bounded})
        if late:
            problems.append("the rates of the required values need " + ", ".join(late) + ", never shown bounded")
    if not problems:
        chain.append(("de_i/dt", "dr_i (exact rates along the closed loop: functions of the bounded states, "
                      "estimates and their P-function rates, and the reference) minus the plant's rate of the flow"))
        chain.append(("e_i -> 0", "e_i in L2 and de_i/dt in Linf (Barbalat, Lemma 2.5 of [9])"))
        chain.append(("x_e -> x_ed, dx_e -> dx_ed", f"e1 -> 0 through the filter ({FILTER_STABLE})"))
    present = {c.name for c in pf.checks}
    premises = tuple(n for n in needed if n not in present) + pf.failed(
        *needed, "form of dv_*", "balance of *", "regressor of *", "known parameters of *")
    text = "; ".join(f"{sig}: {why}" for sig, why in chain)
    if problems:
        pf.add(CHAIN, False, "could not decide: " + "; ".join(problems))
    elif premises:
        pf.add(CHAIN, False, "not shown: rests on " + ", ".join(premises) + ". " + text, rests_on=premises)
    else:
        pf.add(CHAIN, True, text)


def _singular_parts(expr: sp.Expr, signals: set) -> list[str]:
    """Parts of a law that are not locally bounded in the signals (a division by a signal,
    a logarithm of one): a bounded argument does not give a bounded value there."""
    out = []
    for p in expr.atoms(sp.Pow):
        if p.exp.is_negative and p.base.free_symbols & signals:
            out.append(f"a division by {p.base}")
    for f in expr.atoms(sp.log):
        if f.free_symbols & signals:
            out.append(f"{f}")
    return out


def _result(pf: _Proof, design: Design, der, e, rates=(), weights=None, flows=(), dissipation=(),
            totals=None, cases=(), claimed_ok=None, filt=None, ref_orders=(), smooth=None,
            chain=()) -> VerificationResult:
    smooth = smooth or {}
    holds = not pf.failures and all(c.holds for c in pf.checks if c.name not in INFORMATIONAL)
    failures = list(pf.failures)
    if not holds and not failures:
        failures = [f"{c.name}: {c.detail}" for c in pf.checks if not c.holds and c.name not in INFORMATIONAL]
    return VerificationResult(
        design=design, derivation=der, holds=holds, checks=tuple(pf.checks), errors=tuple(e),
        rates=tuple(rates), weights=tuple(weights) if weights is not None else (None,) * len(design.subsystems),
        power_flows=tuple(flows), dissipation=tuple(dissipation),
        total_rate=(totals or {}).get("total", sp.Integer(0)), residual=(totals or {}).get("residual", sp.Integer(0)),
        adaptation_cases=tuple(cases), claimed_weights_hold=claimed_ok, failures=tuple(failures),
        assumptions=_assumptions(pf, design, der, smooth), filter=filt, reference_orders=tuple(ref_orders),
        boundedness=tuple(chain), conclusions=_conclusions(design, filt) if holds else ())


def _assumptions(pf: _Proof, design: Design, der, smooth: dict) -> tuple[Assumption, ...]:
    out = [Assumption(f"{sym} {'> 0' if sym.is_positive else '>= 0'} ({_sign_source(sym, design)})",
                      tuple(sorted(pf.signs[sym])), True) for sym in sorted(pf.signs, key=str)]
    out.append(Assumption("k > 0, c > 0 and a < b for every parameter of Definition 1 (the design's values)",
                          (SIGNS, ADAPTATION), True))
    if der is not None:
        for law in der.laws:
            for sym in law.subsystem.known:
                out.append(Assumption(f"{sym} is known exactly (declared in 'known')",
                                      (f"known parameters of {law.subsystem.name}",), False))
        used = set(design.required_velocity_definition.free_symbols).union(
            *(law.next_required.free_symbols for law in der.laws))
        measured = sorted(str(x) for x in used & (set(model.STATE) | {model.F_e}))
        out.append(Assumption("measured exactly: " + ", ".join(measured), (EVERY_FORM,), False))
    if smooth:
        out.append(Assumption(f"x_ed and its derivatives up to order {smooth['x_ed']} are bounded",
                              (SMOOTHNESS, CHAIN), False))
        if smooth.get("F_e"):
            out.append(Assumption(f"the load force F_e and its derivatives up to order {smooth['F_e']} are "
                                  "bounded (and measured)", (SMOOTHNESS, CHAIN), False))
        for atom, k in sorted(smooth["nonsmooth"].items()):
            out.append(Assumption(
                f"{atom} is differentiated up to {k} time(s) in the rates the proof uses: at its kinks the "
                "exact rates do not exist (SymPy: d/dv Abs(v) = sign(v), d/dv sign(v) = 2 DiracDelta(v)); "
                "the argument holds between them", (SMOOTHNESS, CHAIN), False))
    out += [Assumption(a, used, False) for a, used in STATED_ASSUMPTIONS]
    forms = tuple(f"form of dv_{k + 1}/dt ({s.name})" for k, s in enumerate(design.subsystems))
    return tuple(dataclasses.replace(a, used_in=tuple(u for x in a.used_in
                                                      for u in (forms if x == EVERY_FORM else (x,))))
                 for a in out)


#: The seed's equations stating the conclusions: (30)-(33) its four errors in order, (34) the position.
_SEED_ERRORS = ("(30)", "(31)", "(32)", "(33)")
_SEED_POSITION = "(34)"


def _conclusions(design: Design, filt: RequiredVelocityFilter | None) -> tuple[str, ...]:
    subs = design.subsystems
    out = [f"e{k + 1} = {s.required} - {s.flow} in L2 and Linf, and -> 0"
           + (f" (compare seed {_SEED_ERRORS[k]})" if k < len(_SEED_ERRORS) else "") for k, s in enumerate(subs)]
    if filt is not None:
        out.append(f"x_ed - x_e and dx_ed - dx_e in L2 and Linf, and -> 0: x_ed - x_e, with e1 = {filt.text()}, "
                   "is the output of the exponentially stable filter with characteristic "
                   f"polynomial {filt.polynomial}, driven by e1 (compare seed {_SEED_POSITION})")
    return tuple(out)


__all__ = ["verify", "VerificationResult", "Check", "Assumption", "RequiredVelocityFilter",
           "required_velocity_filter", "LEMMA", "ASSUMPTIONS", "MACROS", "DEFAULT_BUDGET"]

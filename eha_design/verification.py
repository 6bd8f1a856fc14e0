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
controller's output is the applied input. Every identity is established by expansion
and simplification to exactly zero; no numeric sampling.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import sympy as sp

from . import model
from .design import MACROS, Derivation, Design, derive

CONCLUSIONS = (
    "(30) e_1 = v_er - v_e in L2 and Linf",
    "(31) e_2 = P_ed - P_e in L2 and Linf (and likewise every subsystem's error)",
    "(32) e_3 = w_ed - w_e in L2 and Linf",
    "(33) e_4 = i_ed - i_e in L2 and Linf",
    "(34) dx_ed - dx_e and x_ed - x_e in L2 and Linf, since v_er - v_e = (dx_ed - dx_e) + "
    "lambda (x_ed - x_e) is the output of a stable first-order filter driven by e_1",
)

LEMMA = (
    "v_a >= sum a_i e_i^2 with a_i = w_i inertia_i / 2 > 0 and dv_a/dt <= -sum b_i e_i^2 with "
    "b_i > 0 give v_a bounded and e_i in L2 and Linf (Definition 2.4 and Lemmas 2.3-2.4 of the "
    "seed's [9], Zhu's VDC); with the reference and its derivatives bounded, de_i/dt is bounded, "
    "so e_i -> 0 (Lemma 2.5 of [9], a Barbalat-type lemma), hence x_e -> x_ed."
)

ASSUMPTIONS = (
    "The reference x_ed and its derivatives up to the order the laws use are bounded.",
    "Each true parameter lies within its projection bounds [a, b].",
    "The true parameters are constant (d theta/dt = 0).",
    "The coupling coefficients of the inputs (A_e, V_p, K_m, 1) are known exactly: the "
    "required value handed on is the effort law divided by them.",
    "The time derivatives of the required values (dP_ed, dw_ed, di_ed) are exact. An "
    "implementation that filters them (command filters) adds the filter error "
    "inertia_i e_i (dr_i - dr_i_filtered) to dv_i/dt: the proof then gives boundedness "
    "of the errors in proportion to that error, not convergence to zero.",
    "The applied input equals the command, u_e = u_ed: no saturation, and a dead zone "
    "either absent or exactly inverted. Saturation and an uncompensated dead zone leave "
    "the boundary term w_n e_n (u_ed - u_e) in dv_a/dt.",
)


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
    """One step of the proof: its name, whether it holds, and what was found."""

    name: str
    holds: bool
    detail: str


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
    derivation: Derivation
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

    @property
    def message(self) -> str:
        if self.holds:
            return "the stability proof holds"
        return "the stability proof fails: " + "; ".join(self.failures)


def _expand_macros_and_check(design: Design) -> list[Check]:
    """Each subsystem's balance must be the plant model's (a dropped term fails here)."""
    rates = model.state_derivative(design.control_input if design.control_input != model.u_e else model.u_e)
    rate_of = dict(zip(model.STATE, rates))
    out = []
    for s in design.subsystems:
        diff = sp.simplify(s.inertia * rate_of[s.flow] - s.dynamics)
        if diff == 0:
            out.append(Check(f"balance of {s.name}", True,
                             f"{s.inertia} d{s.flow}/dt = {s.dynamics} is the plant model"))
        else:
            out.append(Check(f"balance of {s.name}", False,
                             f"dynamics of subsystem '{s.name}' differ from the plant model: "
                             f"the model has the additional term(s) {sp.expand(diff)}"))
    return out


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


def verify(design: Design, derivation: Derivation | None = None) -> VerificationResult:
    """Check the stability proof of ``design`` (see the module docstring).

    Returns a :class:`VerificationResult`; a proof that fails is a result with
    ``holds=False`` and the reasons in ``failures``, not an exception.
    """
    der = derive(design) if derivation is None else derivation
    subs = design.subsystems
    n = len(subs)
    checks: list[Check] = []
    failures: list[str] = []

    # 1. The design's balances are the plant's.
    for c in _expand_macros_and_check(design):
        checks.append(c)
        if not c.holds:
            failures.append(c.detail)

    # 2. Regressor identities Y theta + known == model terms.
    for law in der.laws:
        d = sp.simplify(sp.expand(law.regressor.reproduce() - law.model_terms))
        ok = d == 0
        checks.append(Check(f"regressor of {law.subsystem.name}", ok,
                            "Y theta + known equals the model terms" if ok else f"differs by {d}"))
        if not ok:
            failures.append(f"regressor of '{law.subsystem.name}' does not reproduce the model (differs by {d})")

    for law in der.laws:
        for p, y in zip(law.subsystem.parameters, law.regressor.Y):
            if y == 0:
                failures.append(f"parameter {p.name} = {p.theta} does not appear in the model terms "
                                f"of '{law.subsystem.name}'")
                checks.append(Check(f"parameter {p.name} used", False, "its regressor entry is 0"))

    # 3. dv_i/dt along the closed loop, with the PLANT's dynamics, in error coordinates.
    e = [sp.Symbol(f"e{k + 1}", real=True) for k in range(n + 1)]
    plant_rate = dict(zip(model.STATE, model.state_derivative(design.control_input)))
    # required_i = flow_i + e_i for every level (the control input's: command = u + e_{n+1})
    to_errors = {s.required: s.flow + e[k] for k, s in enumerate(subs)}
    to_errors[design.command] = design.control_input + e[n]
    T_syms = {p.name: sp.Symbol(f"T_{p.name}", real=True) for p in design.parameters}
    hat_to_T = {p.hat: p.theta - T_syms[p.name] for p in design.parameters}
    rates: list[SubsystemRate] = []
    for k, (s, law) in enumerate(zip(subs, der.laws)):
        # The next flow, written as (its required value from this law) - e_{k+1}.
        next_flow = law.next_required - e[k + 1]
        inertia_rate = (s.inertia * plant_rate[s.flow]).subs(s.next_flow, next_flow)
        adapt = sp.Integer(0)
        for p, y_s in zip(s.parameters, law.update):
            dhat = p.k_sym * (y_s + p.c_sym * p.kappa)  # Definition 1
            adapt += -(p.theta - p.hat) * dhat / p.k_sym  # d/dt (theta - hat)^2/(2k), theta const
        rate = s.error * (s.inertia * s.d_required - inertia_rate) + adapt
        rate = sp.expand(rate.subs(to_errors).subs(hat_to_T))
        parts = _classify(rate, e, k, set(T_syms.values()), {p.kappa for p in design.parameters})
        other = sp.simplify(parts["other"])
        rates.append(SubsystemRate(s.name, law.accompanying, rate, parts["outgoing"],
                                   parts["stabilizing"], parts["local"], parts["adaptation"], other))
        if other != 0:
            failures.append(f"dv_{k + 1}/dt of '{s.name}' has terms outside the VDC form: {other}")
        checks.append(Check(f"form of dv_{k + 1}/dt ({s.name})", other == 0,
                            f"= {parts['outgoing']} + {parts['stabilizing']} + {parts['local']} + adaptation"
                            + ("" if other == 0 else f" + UNCANCELLED {other}")))

    # 4. Weights that cancel every virtual power flow between neighbours. Where a flow is
    # not cancelled, a free positive placeholder weight carries the chain on, so that each
    # uncancelled flow is reported once, for itself.
    weights: list[sp.Expr | None] = [1 / subs[0].coupling] + [None] * (n - 1)
    work: list[sp.Expr] = [weights[0]] + [sp.Symbol(f"w{k + 1}", positive=True) for k in range(1, n)]
    flows: list[PowerFlow] = []
    for k in range(n - 1):
        out_coef = sp.simplify(rates[k].outgoing / (e[k] * e[k + 1]))
        stab_coef = sp.simplify(rates[k + 1].stabilizing / (e[k] * e[k + 1]))
        term = out_coef * e[k] * e[k + 1]
        w_next = sp.simplify(-work[k] * out_coef / stab_coef) if stab_coef != 0 else None
        if w_next is None or out_coef == 0:
            flows.append(PowerFlow(subs[k].name, subs[k + 1].name, term, None))
            failures.append(
                f"virtual power flow {term} from '{subs[k].name}' to '{subs[k + 1].name}' is not "
                f"cancelled: '{subs[k + 1].name}' has no stabilizing term in e{k + 1}")
            continue
        if not w_next.is_positive:
            flows.append(PowerFlow(subs[k].name, subs[k + 1].name, term, None))
            failures.append(f"the weight {w_next} that cancels {term} is not positive")
            continue
        work[k + 1] = w_next
        if weights[k] is not None:
            weights[k + 1] = w_next
        flows.append(PowerFlow(subs[k].name, subs[k + 1].name, term, stab_coef * e[k] * e[k + 1]))
    checks.append(Check("weights cancel every virtual power flow", all(w is not None for w in weights),
                        ", ".join(f"w{k + 1} = {w}" for k, w in enumerate(weights))))

    # 5. The weighted total, the residual, the dissipation.
    dissipation: list[sp.Expr] = []
    total = sp.Integer(0)
    residual = sp.Integer(0)
    boundary = sp.Integer(0)
    if all(w is not None for w in weights):
        total = sp.expand(sum(w * r.rate for w, r in zip(weights, rates)))
        boundary = sp.expand(weights[-1] * rates[-1].outgoing)
        adaptation = sp.expand(sum(w * r.adaptation for w, r in zip(weights, rates)))
        local = sp.Integer(0)
        for k, (w, r) in enumerate(zip(weights, rates)):
            b = sp.simplify(-w * r.local / e[k] ** 2)
            dissipation.append(b)
            local += -b * e[k] ** 2
            if not b.is_positive:
                failures.append(f"b{k + 1} = {b} is not positive")
        residual = sp.simplify(total - (local + adaptation + boundary))
        if residual != 0:
            failures.append(f"the weighted total has an uncancelled residual {residual}")
        checks.append(Check("weighted total", residual == 0,
                            f"dv_a/dt = {local} + adaptation + {boundary}; residual {residual}"))
        checks.append(Check("boundary flow vanishes when u_e = u_ed", sp.expand(boundary.subs(e[n], 0)) == 0,
                            f"{boundary} with e{n + 1} = {design.command} - {design.control_input}"))

    # 6. Adaptation terms <= 0 in every case of Definition 1, for theta in [a, b].
    cases = []
    s1, s2 = sp.symbols("sigma_1 sigma_2", nonnegative=True)
    for k, s in enumerate(subs):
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
                "inside": bool(sp.simplify(inside) == 0),
                "below_a": bool(sp.simplify(below).is_nonpositive),
                "above_b": bool(sp.simplify(above).is_nonpositive),
            }
            cases.append(verdict)
            if not (verdict["inside"] and verdict["below_a"] and verdict["above_b"]):
                failures.append(f"adaptation term of {p.name} is not <= 0 in every case")
    checks.append(Check("adaptation terms <= 0 (inside, below a, above b)",
                        all(c["inside"] and c["below_a"] and c["above_b"] for c in cases),
                        f"{len(cases)} parameters, 3 cases each"))

    # 7. The claimed weights (a published proof's), if given: equal up to a positive scale?
    claimed_ok = None
    if design.claimed_weights is not None and all(w is not None for w in weights):
        cw = design.claimed_weights
        claimed_ok = all(sp.simplify(cw[k] * weights[0] - weights[k] * cw[0]) == 0 for k in range(n))
        checks.append(Check("claimed weights", claimed_ok,
                            "equal to the derived ones up to scale" if claimed_ok else
                            "differ from the derived ones: " + ", ".join(f"w{k + 1}: claimed {c}, derived {d}"
                                                                         for k, (c, d) in enumerate(zip(cw, weights)))))

    holds = not failures
    return VerificationResult(
        design=design, derivation=der, holds=holds, checks=tuple(checks), errors=tuple(e),
        rates=tuple(rates), weights=tuple(weights), power_flows=tuple(flows),
        dissipation=tuple(dissipation), total_rate=total, residual=residual,
        adaptation_cases=tuple(cases), claimed_weights_hold=claimed_ok, failures=tuple(failures))


__all__ = ["verify", "VerificationResult", "CONCLUSIONS", "LEMMA", "ASSUMPTIONS", "MACROS"]

"""Errata: what the seed prints, compared with what the engine derives.

The seed's printed forms are data (``data/seed_printed.toml``, a transcription of the
paper, plus the design file's ``claimed_weights``); every erratum below comes out of a
comparison with the derivation and the verified proof, never from a list of answers.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from importlib import resources
from typing import Any

import sympy as sp

from ..plant import model
from .design import MACROS, Design
from ..plant.params import PARAMETER_INFO
from .verification import VerificationResult


@dataclass(frozen=True)
class Erratum:
    """One discrepancy: the equation, the printed form, the derived form, and why."""

    equation: str
    printed: str
    derived: str
    explanation: str

    def to_dict(self) -> dict[str, str]:
        return {"equation": self.equation, "printed": self.printed, "derived": self.derived,
                "explanation": self.explanation}


def load_printed() -> dict[str, Any]:
    """The transcription of the seed's printed equations."""
    text = resources.files("eha_design").joinpath("data", "seed_printed.toml").read_text("utf-8")
    return tomllib.loads(text)


def _ns() -> dict[str, sp.Basic]:
    ns: dict[str, sp.Basic] = {n: s for n, s in model.P.items()}
    ns.update(dict(zip(model.STATE_NAMES, model.STATE)))
    ns.update({"F_e": model.F_e, "u_e": model.u_e, "pi": sp.pi})
    ns.update(MACROS)
    return ns


def _sym(name: str) -> sp.Symbol:
    return sp.Symbol(name, real=True)


def _parse(text: str, extra: dict[str, sp.Basic] | None = None) -> sp.Expr:
    ns = _ns()
    if extra:
        ns.update(extra)
    # Any name not in the namespace is a plain real symbol (rates d<x>, errors e<i>, gains).
    names = set(sp.parsing.sympy_parser.parse_expr(text, evaluate=False).free_symbols)
    for s in names:
        if s.name not in ns:
            ns[s.name] = sp.Symbol(s.name, positive=True) if s.name[0] == "k" else _sym(s.name)
    return sp.parsing.sympy_parser.parse_expr(text, local_dict=ns)


def _term_diff(printed: sp.Expr, derived: sp.Expr) -> str:
    """Describe how two sums of terms differ (up to an overall sign)."""
    tp = set(sp.Add.make_args(sp.expand(printed)))
    td = set(sp.Add.make_args(sp.expand(derived)))
    tdm = {-t for t in td}
    if len(tp & tdm) > len(tp & td):
        td = tdm
    only_p = sorted(map(str, tp - td))
    only_d = sorted(map(str, td - tp))
    parts = []
    if only_p:
        parts.append("printed has " + ", ".join(only_p))
    if only_d:
        parts.append("derived has " + ", ".join(only_d))
    return "; ".join(parts)


def _coefficient_diff(printed: sp.Expr, derived: sp.Expr, gens: list[sp.Symbol]) -> str:
    pp = sp.Poly(sp.expand(printed), *gens).as_dict()
    pd = sp.Poly(sp.expand(derived), *gens).as_dict()
    out = []
    for mono in sorted(set(pp) | set(pd), reverse=True):
        cp, cd = pp.get(mono, 0), pd.get(mono, 0)
        if sp.simplify(cp - cd) != 0:
            m = sp.Mul(*[g**k for g, k in zip(gens, mono)])
            out.append(f"the {m} term has coefficient {cp} printed, {cd} derived")
    return "; ".join(out)


def _model_errata(printed: dict) -> list[Erratum]:
    out = []
    bal = {b.name: b for b in model.balances(model.u_e)}
    rates = {"dx_e": model.v_e, "ddx_e": _sym("dv_e")}
    for entry in printed.get("model", []):
        b = bal[entry["balance"]]
        lhs, rhs = entry["printed"].split("=")
        r_p = (_parse(lhs) - _parse(rhs)).subs({_sym("dx_e"): model.v_e, _sym("ddx_e"): _sym("dv_e")})
        r_p = r_p.subs(rates)
        dflow = _sym(f"d{b.flow.name}")
        r_d = b.inertia * dflow - b.rhs
        ratio = sp.simplify(r_p / r_d)
        if ratio.is_number and ratio != 0:
            continue
        out.append(Erratum(
            entry["equation"], entry["printed"], f"{b.inertia}*{dflow} = {b.rhs}",
            "not the model's balance: " + _term_diff(r_p, r_d)))
    return out


def _dead_zone_errata(printed: dict) -> list[Erratum]:
    entry = printed.get("dead_zone")
    if not entry:
        return []
    u = model.u_e
    lo = hi = None
    for expr, cond in model.dead_zone(u).args:
        if expr == 0 or cond is sp.true:
            continue
        rel = cond if cond.lhs == u else cond.reversed  # SymPy may print b_p <= u_e
        if isinstance(rel, sp.GreaterThan):
            hi = rel.rhs
        elif isinstance(rel, sp.LessThan):
            lo = rel.rhs
    if lo is None or hi is None:
        raise ValueError("the model's dead zone has no two break points")
    p_lo, p_hi = (_parse(x) for x in entry["zero_band"])
    if sp.simplify(p_lo - lo) == 0 and sp.simplify(p_hi - hi) == 0:
        return []
    empty = sp.simplify(p_hi - p_lo) == 0
    return [Erratum(entry["equation"], f"0 for {p_lo} < u_e < {p_hi}", f"0 for {lo} < u_e < {hi}",
                    ("the printed band is empty; " if empty else "") +
                    f"the output is 0 between the break points {lo} and {hi}")]


def _definition_errata(printed: dict) -> list[Erratum]:
    out = []
    for entry in printed.get("definition", []):
        if len(entry["meanings"]) > 1:
            derived = "; ".join(f"{n}: {PARAMETER_INFO[n][2]} [{PARAMETER_INFO[n][1]}]"
                                for n in ("V_p", "V_e") if n in PARAMETER_INFO)
            out.append(Erratum(entry["equation"], f"{entry['symbol']} = " + " and ".join(
                repr(m) for m in entry["meanings"]), derived,
                f"one symbol for {len(entry['meanings'])} quantities; the model needs a symbol each"))
    return out


def _regressor_errata(printed: dict, result: VerificationResult) -> list[Erratum]:
    out = []
    laws = result.derivation.laws
    for entry in printed.get("regressor", []):
        k = entry["subsystem"] - 1
        if k >= len(laws):
            continue
        law = laws[k]
        Y = [_parse(y) for y in entry["Y"]]
        th = [_parse(t) for t in entry["theta"]]
        product = sp.Add(*[y * t for y, t in zip(Y, th)])
        derived_pairs = dict(zip(law.regressor.theta, law.regressor.Y))
        reasons = []
        consts = [str(t) for t in th if t.is_number]
        if consts:
            reasons.append(f"theta has constant entries ({', '.join(consts)}), which are not parameters")
        for y, t in zip(Y, th):
            if t.is_number:
                continue
            dy = derived_pairs.get(t)
            if dy is not None and sp.simplify(dy - y) != 0:
                reasons.append(f"{t} is paired with {y}, the model pairs it with {dy}")
        if sp.simplify(sp.expand(product - law.model_terms)) != 0:
            reasons.insert(0, "Y theta is not the model terms (" + _term_diff(product, law.model_terms) + ")")
        if reasons:
            out.append(Erratum(
                entry["equation"], f"Y = {entry['Y']}, theta = {entry['theta']}",
                f"Y = {[str(y) for y in law.regressor.Y]}, theta = {[str(t) for t in law.regressor.theta]}"
                + (f", known = {law.regressor.known}" if law.regressor.known != 0 else ""),
                "; ".join(reasons)))
    return out


def _adaptation_errata(printed: dict, result: VerificationResult) -> list[Erratum]:
    out = []
    subs = result.design.subsystems
    sizes = {e["subsystem"]: len(e["theta"]) for e in printed.get("regressor", [])}
    for entry in printed.get("adaptation", []):
        k = entry["subsystem"] - 1
        if k >= len(subs):
            continue
        reasons = []
        if entry["function"] != "P_2":
            reasons.append(f"{entry['function']} is not defined; Definition 1 defines P_2")
        n_print = sizes.get(entry["subsystem"])
        n_der = len(subs[k].parameters)
        if n_print is not None and len(entry["indices"]) != n_print:
            reasons.append(f"the indices {entry['indices']} do not cover the {n_print} printed entries of theta")
        if reasons:
            out.append(Erratum(entry["equation"],
                               f"theta_hat = {entry['function']}(...) for gamma in {entry['indices']}",
                               f"theta_hat = P_2(...) for gamma in {list(range(1, n_der + 1))}",
                               "; ".join(reasons)))
    return out


def _rate_errata(printed: dict, result: VerificationResult) -> list[Erratum]:
    out = []
    e = list(result.errors)
    for entry in printed.get("rate", []):
        k = entry["subsystem"] - 1
        if k >= len(result.rates):
            continue
        r = result.rates[k]
        derived = r.outgoing + r.stabilizing + r.local
        p = _parse(entry["printed"], {s.name: s for s in e})
        if sp.simplify(sp.expand(p - derived)) == 0:
            continue
        out.append(Erratum(entry["equation"], str(p), str(derived),
                           _coefficient_diff(p, derived, e)))
    return out


def _adaptation_rate_errata(printed: dict, result: VerificationResult) -> list[Erratum]:
    t = sp.Symbol("t")
    th, hat = sp.Function("theta")(t), sp.Function("theta_hat")(t)
    k = sp.Symbol("k", positive=True)
    # d/dt of the accompanying function's adaptation term, (theta - theta_hat)^2 / (2k).
    rate = sp.diff((th - hat) ** 2 / (2 * k), t)
    generic = {"theta": _sym("theta"), "theta_hat": _sym("theta_hat"), "dtheta": _sym("dtheta"),
               "dtheta_hat": _sym("dtheta_hat"), "k": k}
    derived = rate.subs({sp.Derivative(th, t): generic["dtheta"], sp.Derivative(hat, t): generic["dtheta_hat"]})
    derived = derived.subs({th: generic["theta"], hat: generic["theta_hat"]})
    out = []
    for entry in printed.get("adaptation_rate", []):
        if entry["subsystem"] > len(result.rates):
            continue
        p = _parse(entry["printed"], generic)
        if sp.simplify(p - derived) == 0:
            continue
        out.append(Erratum(
            entry["equation"] + ", adaptation part", str(p), f"{sp.factor(derived)} per parameter",
            "not the time derivative of (theta - theta_hat)^2/(2k); with theta constant and the "
            "P-function update it leaves -c (theta - theta_hat) kappa <= 0"))
    return out


def _weight_errata(result: VerificationResult) -> list[Erratum]:
    d: Design = result.design
    if d.claimed_weights is None or result.claimed_weights_hold is not False:
        return []
    w = result.weights
    cw = d.claimed_weights
    ratios = []
    for j in range(1, len(w)):
        rp, rd = sp.simplify(cw[j] / cw[j - 1]), sp.simplify(w[j] / w[j - 1])
        if sp.simplify(rp - rd) != 0:
            flow = result.power_flows[j - 1]
            ratios.append(f"w{j + 1}/w{j} is {rp} printed but {rd} is needed to cancel {flow.term} "
                          f"with {flow.cancelled_by}")
    return [Erratum("(28)", "[" + ", ".join(map(str, cw)) + "]", "[" + ", ".join(map(str, w)) + "]",
                    "; ".join(ratios))]


def compute_errata(result: VerificationResult, printed: dict | None = None) -> list[Erratum]:
    """Every discrepancy between the seed as printed and the derivation of ``result``."""
    printed = load_printed() if printed is None else printed
    out: list[Erratum] = []
    out += _model_errata(printed)
    out += _dead_zone_errata(printed)
    out += _definition_errata(printed)
    if result.derivation.laws:
        out += _regressor_errata(printed, result)
        out += _adaptation_errata(printed, result)
        out += _rate_errata(printed, result)
        out += _adaptation_rate_errata(printed, result)
    out += _weight_errata(result)
    return out

"""Text and JSON renderings of a verification result (no computation of their own)."""

from __future__ import annotations

from typing import Any

import sympy as sp

from .errata import Erratum
from .verification import LEMMA, VerificationResult


def verification_dict(result: VerificationResult, errata: list[Erratum]) -> dict[str, Any]:
    """The JSON object of ``eha-design verify --json`` (SymPy strings in the paper's symbols)."""
    d = result.design
    laws = result.derivation.laws if result.derivation is not None else ()
    return {
        "design": d.name,
        "source": d.source,
        "holds": result.holds,
        "failures": list(result.failures),
        "weights": [None if w is None else str(w) for w in result.weights],
        "dissipation": [str(b) for b in result.dissipation],
        "virtual_power_flows": [f.to_dict() for f in result.power_flows],
        "boundary_flow": str(sp.expand(result.weights[-1] * result.rates[-1].outgoing))
        if result.weights[-1] is not None and result.rates else None,
        "residual": str(result.residual),
        "regressors": {
            law.subsystem.name: {"Y": [str(y) for y in law.regressor.Y],
                                 "theta": [str(t) for t in law.regressor.theta],
                                 "known": str(law.regressor.known)}
            for law in laws
        },
        "control_laws": {
            law.subsystem.name: f"{law.subsystem.next_required} = {law.next_required}" for law in laws
        },
        "rates": {
            r.name: {"outgoing": str(r.outgoing), "stabilizing": str(r.stabilizing),
                     "local": str(r.local), "adaptation": str(r.adaptation), "other": str(r.other)}
            for r in result.rates
        },
        "adaptation_cases": list(result.adaptation_cases),
        "claimed_weights": None if d.claimed_weights is None else [str(w) for w in d.claimed_weights],
        "claimed_weights_hold": result.claimed_weights_hold,
        "checks": [{"name": c.name, "holds": c.holds, "detail": c.detail, "rests_on": list(c.rests_on)}
                   for c in result.checks],
        "required_velocity_filter": None if result.filter is None else result.filter.to_dict(),
        "reference_orders": dict(result.reference_orders),
        "boundedness_chain": [{"signal": sig, "from": why} for sig, why in result.boundedness],
        "assumptions": [a.to_dict() for a in result.assumptions],
        "conclusions": list(result.conclusions),
        "lemma": LEMMA,
        "errata": [e.to_dict() for e in errata],
    }


def _undecided(result: VerificationResult) -> bool:
    """Whether the proof failed only for want of a decision (a budget spent, a form not
    analysed): then it is not shown, which is not the same as shown false."""
    return not result.holds and bool(result.failures) and all("could not decide" in f for f in result.failures)


def verification_text(result: VerificationResult, errata: list[Erratum]) -> str:
    """A readable report of the proof, with the equations."""
    d = result.design
    L: list[str] = []
    L.append(f"VDC design '{d.name}' ({d.source}): {d.description}")
    L.append("")
    L.append("Required velocity (6):  " + f"{d.required_velocity} = {d.required_velocity_definition}")
    L.append("")
    for law, rate in zip(result.derivation.laws if result.derivation is not None else (), result.rates):
        s = law.subsystem
        L.append(f"Subsystem {s.index}: {s.name} ({s.description})")
        L.append(f"  balance        {s.inertia} d{s.flow}/dt = {s.dynamics}")
        L.append(f"  error          e{s.index} = {s.required} - {s.flow}")
        L.append(f"  regressor      Y{s.index} = [{', '.join(map(str, law.regressor.Y))}]")
        L.append(f"  parameters     theta{s.index} = [{', '.join(map(str, law.regressor.theta))}]"
                 + (f"   (known terms: {law.regressor.known})" if law.regressor.known != 0 else ""))
        L.append(f"  control law    {s.next_required} = {law.next_required}")
        L.append(f"  adaptation     theta_hat = P_2(s, k, a, b, c),  s{s.index} = e{s.index} Y{s.index}^T")
        L.append(f"  accompanying   v{s.index} = {law.accompanying}")
        L.append(f"  dv{s.index}/dt        = {rate.outgoing} + ({rate.stabilizing}) + ({rate.local})"
                 f" + [{rate.adaptation}]" + (f"  UNCANCELLED: {rate.other}" if rate.other != 0 else ""))
        L.append("")
    L.append("Weights cancelling the virtual power flows:")
    for k, w in enumerate(result.weights):
        L.append(f"  w{k + 1} = {w}")
    for f in result.power_flows:
        status = f"cancelled by {f.cancelled_by}" if f.cancelled_by is not None else "NOT CANCELLED"
        L.append(f"  flow {f.term} ({f.source} -> {f.target}): {status}")
    if result.dissipation:
        L.append("")
        L.append("dv_a/dt = " + " ".join(f"- ({b}) e{k + 1}^2" for k, b in enumerate(result.dissipation))
                 + " + adaptation terms + boundary flow")
        L.append(f"residual: {result.residual}")
    L.append("")
    ok = all(c["inside"] and c["below_a"] and c["above_b"] for c in result.adaptation_cases)
    if result.adaptation_cases or not d.parameters:
        verdict = f"{'all hold' if ok else 'SOME FAIL'} ({len(result.adaptation_cases)} parameters)"
    else:  # (the derivation stopped before them: nothing was shown, so nothing "holds")
        verdict = f"not checked (0 of {len(d.parameters)} parameters reached)"
    L.append(f"Adaptation terms <= 0 for theta in [a, b] (inside / below a / above b): {verdict}")
    for c in result.adaptation_cases:
        if not (c["inside"] and c["below_a"] and c["above_b"]):
            L.append(f"  {c['parameter']}: {c}")
    L.append("")
    if result.filter is not None:
        f = result.filter
        L.append(f"Required-velocity filter:  e1 = v_er - v_e = {f.text()},  characteristic "
                 f"polynomial {f.polynomial},  Routh-Hurwitz: " + ", ".join(f"{c} > 0" for c in f.hurwitz))
    if result.reference_orders:
        L.append("Derivatives of x_ed each law takes:  "
                 + ", ".join(f"{r}: {k}" for r, k in result.reference_orders))
    L.append("")
    L.append("Checks:")
    L += [f"  {'ok ' if c.holds else 'NO '} {c.name}" + (f"  (rests on {', '.join(c.rests_on)})" if c.rests_on else "")
          for c in result.checks]
    L.append("")
    if result.boundedness:
        L.append("Boundedness chain (signal: from what):")
        L += [f"  {sig}: {why}" for sig, why in result.boundedness]
        L.append("")
    L.append("Assumptions (shown = checked by the verifier; stated = taken for granted) and where used:")
    L += [f"  - [{'shown' if a.shown else 'stated'}] {a.statement}  -- used in: {'; '.join(a.used_in)}"
          for a in result.assumptions]
    L.append("")
    if result.holds:
        L.append("Conclusions (lemma: " + LEMMA + "):")
        L += [f"  {c}" for c in result.conclusions]
    else:
        L.append("THE PROOF IS NOT SHOWN (could not decide):" if _undecided(result) else "THE PROOF FAILS:")
        L += [f"  - {f}" for f in result.failures]
    if d.claimed_weights is not None:
        L.append("")
        claimed = "[" + ", ".join(map(str, d.claimed_weights)) + "]"
        L.append("Claimed weights " + ("hold (equal up to scale)." if result.claimed_weights_hold else
                                      f"not compared (no weights were derived): {claimed}"
                                      if result.claimed_weights_hold is None else f"are WRONG: {claimed}"))
    if errata:
        L.append("")
        L.append(f"Errata against the seed ({len(errata)}):")
        for e in errata:
            L.append(f"  {e.equation}: printed  {e.printed}")
            L.append(f"  {' ' * len(e.equation)}  derived  {e.derived}")
            L.append(f"  {' ' * len(e.equation)}  why      {e.explanation}")
    L.append("")
    L.append("RESULT: " + ("the stability proof holds" if result.holds else
                           "could not decide: the stability proof is not shown" if _undecided(result) else
                           "the stability proof FAILS"))
    return "\n".join(L) + "\n"

"""Mutation tests of the proof checker: each mutation of the shipped eha5 design (a copy
written to tmp_path) must fail verify AT THE STEP IT BREAKS, named by its Check; the
unmodified designs must still hold; expressions that would run away are refused as bad
input; a step that overruns its budget is "could not decide", never a hang."""

import dataclasses
import json
import signal
import subprocess
import sys
from importlib import resources

import pytest
import sympy as sp

from eha_design.vdc import deciding
from eha_design.vdc.design import derive, load_design
from eha_design.vdc.verification import (
    ADAPTATION,
    CHAIN,
    CLAIMED,
    DISSIPATION,
    FILTER_FORM,
    FILTER_STABLE,
    LOWER,
    SIGNS,
    SMOOTHNESS,
    WEIGHTS,
    verify,
)

SOURCE = resources.files("eha_design").joinpath("data", "design_eha5.toml").read_text()
RV = 'definition = "dx_ed + lambda*(x_ed - x_e)"'


def _mutant(tmp_path, old, new, name="mutant.toml"):
    assert SOURCE.count(old) >= 1, f"the mutation's target {old!r} is not in design_eha5.toml"
    f = tmp_path / name
    f.write_text(SOURCE.replace(old, new, 1))
    return f


def _failed(result):
    """Names of the checks that fail for a reason of their own (not resting on another)."""
    return {c.name for c in result.checks if not c.holds and not c.rests_on and c.name != CLAIMED}


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "eha_design", "verify", *args], capture_output=True,
                          text=True, timeout=900)  # a hang guard only, not a time assertion


# --- mutations that reach the proof -----------------------------------------------------------
MUTATIONS = {
    # required velocity with positive position feedback: the filter's root is +lambda
    "filter sign": (RV, 'definition = "dx_ed + lambda*(x_e - x_ed)"', {FILTER_STABLE}),
    # a local gain that feeds energy in: b1 = -k1/A_e
    "local gain sign": ('local_gain = "k1"', 'local_gain = "-k1"', {DISSIPATION}),
    # a stabilizing gain of the wrong sign: the weight that would cancel A_e e1 e2 is negative
    "stabilizing gain sign": ('stabilizing_gain = "k3"', 'stabilizing_gain = "-k3"', {WEIGHTS}),
    # the cross term of the fluid balance (the piston's flow A_e v_e) with the wrong sign
    "cross term sign (balance)": ('"V_p*w_e - C_el*P_e - A_e*v_e"', '"V_p*w_e - C_el*P_e + A_e*v_e"',
                                  {"balance of cylinder"}),
    # the cross term handed to the next subsystem (the input effort A_e P_e) with the wrong sign
    "cross term sign (input)": ('input = "A_e*P_e"', 'input = "-A_e*P_e"', {"form of dv_1/dt (actuator)"}),
    # a regressor column dropped: B_e no longer estimated, yet the law still needs it
    "dropped regressor column": (
        '  { name = "B_e",   theta = "B_e",       bounds = [0.0, 1000.0],  k = 1e+03, c = 6e-05 },\n', "",
        {"known parameters of actuator"}),
}


@pytest.mark.parametrize("mutation", list(MUTATIONS))
def test_mutation_fails_at_its_step(tmp_path, mutation):
    old, new, steps = MUTATIONS[mutation]
    r = verify(load_design(_mutant(tmp_path, old, new)))
    assert not r.holds
    assert steps <= _failed(r), (mutation, _failed(r))
    assert not r.conclusions  # nothing is concluded from a failed proof


def test_filter_sign_is_the_only_failure_and_the_cli_names_it(tmp_path):
    """The issue's case: positive position feedback used to give "holds", exit 0."""
    f = _mutant(tmp_path, RV, 'definition = "dx_ed + lambda*(x_e - x_ed)"')
    r = _cli("--design", str(f), "--json")
    assert r.returncode == 1, r.stderr
    d = json.loads(r.stdout)
    assert d["holds"] is False and d["conclusions"] == []
    failed = {c["name"] for c in d["checks"] if not c["holds"] and not c["rests_on"]} - {CLAIMED}
    assert failed == {FILTER_STABLE}
    stable = next(c for c in d["checks"] if c["name"] == FILTER_STABLE)
    assert "-lambda + s" in stable["detail"] and "-lambda > 0 is false" in stable["detail"]
    chain = next(c for c in d["checks"] if c["name"] == CHAIN)
    assert not chain["holds"] and FILTER_STABLE in chain["rests_on"]
    text = _cli("--design", str(f))
    assert text.returncode == 1 and "the stability proof FAILS" in text.stdout
    assert "stable first-order filter" not in text.stdout and "the stability proof holds" not in text.stdout


@pytest.mark.parametrize("definition, step, verdict", [
    ("dx_ed + lambda*tanh(x_ed - x_e)", FILTER_FORM, "could not decide"),  # stable, but not a form analysed
    ("dx_ed + lambda*(x_ed - x_e) + lambda*x_ed/10", FILTER_FORM, "not driven by the position error alone"),
    ("dx_ed", FILTER_STABLE, "0 > 0 is false"),  # e1 = d(x_ed - x_e)/dt: an integrator, root 0
])
def test_filter_forms_that_are_not_shown_fail(tmp_path, definition, step, verdict):
    r = verify(load_design(_mutant(tmp_path, RV, f'definition = "{definition}"')))
    assert not r.holds
    check = r.check(step)
    assert not check.holds and verdict in check.detail


def test_filter_of_a_scaled_gain_is_derived_not_matched(tmp_path):
    """Any positive multiple of the position error is a stable filter; a product of gains too."""
    r = verify(load_design(_mutant(tmp_path, RV, 'definition = "dx_ed + 3*lambda*k1*(x_ed - x_e)"')))
    assert r.holds and r.check(FILTER_STABLE).holds
    k1 = next(a for a in r.assumptions if a.statement.startswith("k1 > 0"))
    assert FILTER_STABLE in k1.used_in  # where a sign is used is recorded, not listed by hand


def test_dropped_adaptation_term_fails_at_the_rate(tmp_path):
    """The update function of m_e dropped from the derived laws (the file cannot say this):
    its term e1 dv_er T_m_e stays in dv_1/dt."""
    f = tmp_path / "copy.toml"
    f.write_text(SOURCE)
    design = load_design(f)
    der = derive(design)
    law = der.laws[0]
    j = [p.name for p in law.subsystem.parameters].index("m_e")
    update = law.update[:j] + (sp.Integer(0),) + law.update[j + 1:]
    mutated = dataclasses.replace(der, laws=(dataclasses.replace(law, update=update),) + der.laws[1:])
    r = verify(design, mutated)
    assert not r.holds and "form of dv_1/dt (actuator)" in _failed(r)
    assert "T_m_e" in r.check("form of dv_1/dt (actuator)").detail


def test_wrong_claimed_weight_is_named(tmp_path):
    """Claimed weights compare a published proof with the derived one: the derived weights
    (from the unmodified design) hold as claims; one of them scaled alone does not."""
    derived = verify(load_design()).weights
    ok = [str(w) for w in derived]
    wrong = list(ok)
    wrong[1] = f"2*({ok[1]})"
    line = next(x for x in SOURCE.splitlines() if x.startswith("claimed_weights"))
    good = verify(load_design(_mutant(tmp_path, line, f"claimed_weights = {json.dumps(ok)}", "good.toml")))
    assert good.holds and good.check(CLAIMED).holds
    bad = verify(load_design(_mutant(tmp_path, line, f"claimed_weights = {json.dumps(wrong)}", "bad.toml")))
    claimed = bad.check(CLAIMED)
    assert not claimed.holds
    assert f"w2: claimed {bad.design.claimed_weights[1]}, derived {derived[1]}" in claimed.detail
    assert bad.holds  # the claim is compared, the design's own (derived) weights still prove it


def test_wrong_bound_order_is_refused_naming_file_key_and_value(tmp_path):
    """a > b cannot reach the proof: Definition 1 needs a < b, so the file is bad input."""
    f = _mutant(tmp_path, "bounds = [10.0, 100.0]", "bounds = [100.0, 10.0]")
    r = _cli("--design", str(f))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1
    assert str(f) in line and "m_e" in line and "bounds = [100.0, 10.0]" in line and "a < b" in line


# --- the unmodified designs ------------------------------------------------------------------
@pytest.mark.parametrize("name", ["eha5", "eha3"])
def test_shipped_designs_hold_with_every_new_step(name):
    r = verify(load_design(name))
    assert r.holds, r.failures
    for step in (FILTER_FORM, FILTER_STABLE, SIGNS, SMOOTHNESS, CHAIN, LOWER, DISSIPATION, ADAPTATION):
        assert r.check(step) is not None and r.check(step).holds, step
    assert [k for _, k in r.reference_orders] == list(range(1, len(r.design.subsystems) + 2))
    assert r.boundedness[-1][0].startswith("x_e -> x_ed")
    used = {u for a in r.assumptions for u in a.used_in}
    assert {FILTER_STABLE, DISSIPATION, WEIGHTS, SMOOTHNESS} <= used
    lam = next(a for a in r.assumptions if a.statement.startswith("lambda > 0"))
    assert lam.shown and FILTER_STABLE in lam.used_in


# --- bounded work ---------------------------------------------------------------------------
def test_huge_power_is_refused_as_bad_input(tmp_path):
    f = _mutant(tmp_path, RV, 'definition = "dx_ed + lambda*(x_ed - x_e) + 0*9**9**9"')
    r = _cli("--design", str(f))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1
    assert str(f) in line and "required_velocity.definition" in line and "9**9**9" in line


def test_step_over_budget_is_undecided_and_the_alarm_is_cleared():
    before = signal.getsignal(signal.SIGALRM)
    r = verify(load_design(), budget=1e-4)
    assert not r.holds
    assert any("could not decide" in c.detail and "time budget" in c.detail for c in r.checks)
    assert signal.getitimer(signal.ITIMER_REAL) == (0.0, 0.0)
    assert signal.getsignal(signal.SIGALRM) is before


def test_cli_budget_option(tmp_path):
    r = _cli("--budget", "0.0001")
    assert r.returncode == 1 and "could not decide" in r.stdout
    # what it did not show it does not call held, nor false (seen: "all hold (0 parameters)",
    # "Claimed weights are WRONG" and "the stability proof FAILS" for a spent budget)
    assert "all hold" not in r.stdout and "WRONG" not in r.stdout and "FAILS" not in r.stdout
    assert "RESULT: could not decide: the stability proof is not shown" in r.stdout
    from eha_design.cli import verify as cli_verify
    assert float(cli_verify._DEFAULT_BUDGET_TEXT) == deciding.DEFAULT_BUDGET


def test_a_mismatch_is_refuted_by_numbers_without_simplifying(monkeypatch):
    from eha_design.plant import model

    def no_simplify(*a, **k):
        raise AssertionError("simplify was called on a refutable expression")

    s = load_design().subsystems[0]
    rate = dict(zip(model.STATE, model.state_derivative()))[s.flow]
    wrong = 2 * s.inertia * rate - s.dynamics  # a doubled inertia (70 s to reject before the probes)
    monkeypatch.setattr(sp, "simplify", no_simplify)
    zero, diff = deciding.is_zero(wrong)
    assert zero is False and diff != 0
    monkeypatch.undo()
    assert deciding.is_zero(s.inertia * rate - s.dynamics) == (True, sp.Integer(0))

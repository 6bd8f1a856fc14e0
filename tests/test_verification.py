"""The machine-checked proof: it holds for the shipped designs and fails, for the right
reason, for broken ones; the errata come out of comparisons."""

import copy
import json
import subprocess
import sys
import tomllib
from importlib import resources

import pytest
import sympy as sp

from eha_design.vdc.design import load_design, parse_design
from eha_design.vdc.errata import compute_errata, load_printed
from eha_design.vdc.verification import verify


def _data(name="eha5"):
    return tomllib.loads(resources.files("eha_design").joinpath("data", f"design_{name}.toml").read_text())


@pytest.fixture(scope="module")
def default():
    return verify(load_design())


def test_default_design_holds(default):
    assert default.holds, default.failures
    assert default.residual == 0
    assert all(w is not None and w.is_positive for w in default.weights)
    assert all(b.is_positive for b in default.dissipation)


def test_weights_cancel_every_flow(default):
    """Independent of how verify() solved them: with the reported weights, the weighted
    sum of the rates has no cross term between neighbouring errors."""
    e = default.errors
    total = sp.expand(sum(w * r.rate for w, r in zip(default.weights, default.rates)))
    for k in range(len(default.rates) - 1):
        assert sp.simplify(total.coeff(e[k]).coeff(e[k + 1])) == 0
    # ... while each rate alone does have the flow (so the check above can fail).
    assert sp.expand(default.rates[0].rate).coeff(e[0]).coeff(e[1]) != 0


def test_adaptation_cases_all_nonpositive(default):
    assert len(default.adaptation_cases) == len(load_design().parameters)
    assert all(c["inside"] and c["below_a"] and c["above_b"] for c in default.adaptation_cases)


def test_third_order_design_holds():
    r = verify(load_design("eha3"))
    assert r.holds, r.failures
    assert len(r.weights) == 2


@pytest.mark.parametrize("how", ["remove", "zero"])
def test_missing_stabilizing_gain_fails_naming_the_flow(how):
    data = _data()
    if how == "remove":
        del data["subsystem"][2]["stabilizing_gain"]
    else:
        data["subsystem"][2]["stabilizing_gain"] = "0"
    r = verify(parse_design(data, "mutant"))
    assert not r.holds
    assert len(r.failures) == 1
    msg = r.failures[0]
    assert "V_p*e2*e3" in msg and "'cylinder'" in msg and "'motor_torque'" in msg


def test_dropped_dynamics_term_fails_naming_the_term():
    data = _data()
    data["subsystem"][1]["dynamics"] = "V_p*w_e - A_e*v_e"  # leakage dropped
    data["subsystem"][1]["parameters"] = [p for p in data["subsystem"][1]["parameters"] if p["name"] != "C_el"]
    r = verify(parse_design(data, "mutant"))
    assert not r.holds
    assert any("'cylinder'" in f and "-C_el*P_e" in f for f in r.failures)
    assert any("residual" in f and "C_el" in f for f in r.failures)


def test_claimed_seed_weights_are_reported_wrong_but_controller_verifies(default):
    assert default.holds and default.claimed_weights_hold is False
    eq = {e.equation for e in compute_errata(default)}
    assert "(28)" in eq


def test_claimed_correct_weights_hold():
    data = _data()
    r0 = verify(parse_design(data, "x"))
    data["claimed_weights"] = [str(2 * w) for w in r0.weights]  # any positive scale
    r = verify(parse_design(data, "x"))
    assert r.claimed_weights_hold is True
    assert "(28)" not in {e.equation for e in compute_errata(r)}


def test_errata_come_from_comparison(default):
    """Printing the derived forms instead of the seed's makes those errata disappear."""
    printed = load_printed()
    base = {e.equation for e in compute_errata(default, printed)}
    assert {"(1), line 2", "(2)", "(16)", "(21)", "(26)", "(27)", "(22)", "(28)"} <= base
    assert "(11)" not in base and "(12)" not in base  # printed correctly
    fixed = copy.deepcopy(printed)
    by_eq = {r["equation"]: r for r in fixed["rate"]}
    for k, r in enumerate(default.rates):
        eq = ["(11)", "(16)", "(21)", "(26)"][k]
        by_eq[eq]["printed"] = str(r.outgoing + r.stabilizing + r.local)
    by_eq["(27)"]["printed"] = by_eq["(26)"]["printed"]
    reg = {r["equation"]: r for r in fixed["regressor"]}
    reg["(22)"]["Y"] = ["di_ed", "i_e", "w_e"]
    reg["(22)"]["theta"] = ["L_e", "R_e", "K_e"]
    fixed["model"][1]["printed"] = "K_m*i_e = J_m*dw_e + B_m*w_e + T_e"
    fixed["dead_zone"]["zero_band"] = ["b_n", "b_p"]
    after = {e.equation for e in compute_errata(default, fixed)}
    for eq in ("(16)", "(21)", "(26)", "(27)", "(22)", "(1), line 2", "(2)"):
        assert eq not in after
    assert "(28)" in after


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "eha_design", "verify", *args], capture_output=True, text=True)


def test_cli_verify_default_exit_0_and_json():
    r = _cli("--json")
    assert r.returncode == 0, r.stderr
    d = json.loads(r.stdout)
    for key in ("holds", "weights", "virtual_power_flows", "residual", "regressors", "errata"):
        assert key in d
    assert d["holds"] is True and d["residual"] == "0"
    assert len(d["weights"]) == 4 and set(d["regressors"]) == {"actuator", "cylinder", "motor_torque",
                                                               "motor_electrical"}
    assert all(set(e) >= {"equation", "printed", "derived", "explanation"} for e in d["errata"])
    assert "(28)" in {e["equation"] for e in d["errata"]}
    # The last step of the argument and its premises travel with the verdict.
    assert d["required_velocity_filter"]["characteristic_polynomial"] == "lambda + s"
    assert d["reference_orders"] == {"v_er": 1, "P_ed": 2, "w_ed": 3, "i_ed": 4, "u_ed": 5}
    assert d["boundedness_chain"] and all(set(x) == {"signal", "from"} for x in d["boundedness_chain"])
    assert all(set(a) == {"statement", "used_in", "shown"} and a["used_in"] for a in d["assumptions"])
    names = {c["name"] for c in d["checks"]}
    assert {a for x in d["assumptions"] for a in x["used_in"]} <= names  # each use names a check of this run
    text = _cli()
    assert text.returncode == 0 and "the stability proof holds" in text.stdout


def test_cli_broken_design_exit_1(tmp_path):
    src = resources.files("eha_design").joinpath("data", "design_eha5.toml").read_text()
    f = tmp_path / "broken.toml"
    f.write_text(src.replace('stabilizing_gain = "k7"\n', ""))
    r = _cli("--design", str(f), "--json")
    assert r.returncode == 1
    d = json.loads(r.stdout)
    assert d["holds"] is False and any("K_m*e3*e4" in x for x in d["failures"])


@pytest.mark.parametrize("edit, needle", [
    (lambda s: s.replace("bounds = [10.0, 100.0]", "bounds = [100.0, 10.0]"), "a < b"),
    (lambda s: s.replace('"A_e*P_e - B_e*v_e', '"A_e*P_e - B_q*v_e'), "unknown symbol 'B_q'"),
    (lambda s: s + "\n[[[", "not valid TOML"),
])
def test_cli_bad_design_exit_2(tmp_path, edit, needle):
    src = resources.files("eha_design").joinpath("data", "design_eha5.toml").read_text()
    f = tmp_path / "bad.toml"
    f.write_text(edit(src))
    r = _cli("--design", str(f))
    assert r.returncode == 2
    assert needle in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1

"""The causal LQ reference (eha_design.analysis.causal): its pieces against independent statements,
and its sweep on a short piece of Case 3."""

from __future__ import annotations

import dataclasses
import json
import math

import numpy as np
import pytest
import sympy as sp

from eha_design.analysis import causal
from eha_design.plant import model
from eha_design.sim.cases import CASE3_LOAD_CUTOFF_HZ, get_case
from eha_design.cli import main
from eha_design.cli import causal as cli_causal
from eha_design.vdc.design import REFERENCE
from eha_design.errors import CaseError
from eha_design.plant.params import builtin_plant


def test_flat_inverse_solves_the_model():
    # Along the flat states and voltage, each state's total derivative along the reference
    # equals the model's right-hand side: d/dt x_d = f(x_d, u_d, F = 0). Checked at random
    # points of the reference (velocity away from 0, where |v| is smooth), li2018's values.
    states, u = model.flat_inverse(tuple(REFERENCE), sp.Integer(0))
    rhs = model.state_derivative(model.u_e).subs({model.F_e: 0, model.u_e: u})
    rhs = rhs.subs(dict(zip(model.STATE, states)))
    pv = dict(zip(model.PARAMS, builtin_plant().as_vector()))
    rng = np.random.default_rng(1)
    scales = [0.02, 0.1, 1.0, 10.0, 100.0, 1000.0]
    for _ in range(3):
        point = {s: sc * rng.uniform(-1, 1) for s, sc in zip(REFERENCE, scales)}
        point[REFERENCE[1]] = 0.05 + abs(point[REFERENCE[1]])
        for k in range(5):
            dk = sum(sp.diff(states[k], REFERENCE[j]) * REFERENCE[j + 1] for j in range(5))
            dk = dk.replace(lambda e: isinstance(e, sp.DiracDelta), lambda e: sp.Integer(0))
            lhs_v = float(dk.subs(pv).subs(point))
            rhs_v = float(rhs[k].subs(pv).subs(point))
            assert lhs_v == pytest.approx(rhs_v, rel=1e-9, abs=1e-9 * (1 + abs(rhs_v))), k


def test_spectrum_load_model_has_the_cases_butterworth_poles():
    # Independent closed form: a 2nd-order Butterworth at w_c has s^2 + sqrt(2) w_c s + w_c^2.
    w_c = 2 * math.pi * CASE3_LOAD_CUTOFF_HZ
    A = causal.load_exosystem("spectrum")
    assert np.poly(A) == pytest.approx([1.0, math.sqrt(2) * w_c, w_c**2], rel=1e-9)
    # (F, F') coordinates: the first row says d F/dt = F'.
    assert A[0] == pytest.approx([0.0, 1.0], abs=1e-9)
    a = causal.PERSISTENT_RATE
    assert np.poly(causal.load_exosystem("persistent")) == pytest.approx([1.0, 2 * a, a * a])
    with pytest.raises(CaseError, match="load model"):
        causal.load_exosystem("white")


@pytest.mark.parametrize("rho,q_v", [(0.0, 0.0), (-1.0, 0.0), (10.0, -0.1), (math.nan, 0.0), (10.0, math.inf)])
def test_bad_weights_are_rejected(rho, q_v):
    with pytest.raises(CaseError, match="rho|q_v"):
        causal.lq_design(builtin_plant(), 1e-4, rho, q_v)


def test_lq_designs_are_stable():
    plant = builtin_plant()
    for model_name in causal.LOAD_MODELS:
        for rho in causal.RHO_DEFAULT:
            d = causal.lq_design(plant, 1e-4, rho, 0.1, model_name)
            assert d.spectral_radius < 1.0
            assert np.all(np.isfinite(d.K))


@pytest.fixture(scope="module")
def sweeps():
    plant = builtin_plant()
    case = dataclasses.replace(get_case(3).truncated(0.5), window_start=0.25)
    return plant, case, {m: causal.causal_reference(plant, case, (20.0, 45.0), (0.0,), m) for m in causal.LOAD_MODELS}


def test_sweep_reports_its_best_run_within_the_limits(sweeps):
    plant, case, refs = sweeps
    for ref in refs.values():
        assert len(ref.runs) == 2 and all(r.status != "diverged" for r in ref.runs)
        # the least error among the runs rated ok; only when there is none, among all
        rated_ok = [r for r in ref.runs if r.status == "ok"]
        assert ref.deployable == bool(rated_ok)
        assert ref.best.rms_m == min(r.rms_m for r in (rated_ok or ref.runs))
        tr = ref.trajectory
        e = (tr.x[:, 0] - tr.x_ref)[case.window]
        assert ref.best.rms_m == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)
        assert np.max(np.abs(tr.u)) <= plant.u_max
        assert np.max(np.abs(tr.x[:, 4])) <= plant.i_max
        assert np.max(np.abs(tr.x[:, 2])) <= plant.P_max


def test_the_best_setting_is_one_a_user_could_deploy():
    """A setting that chatters is not the reference even where its error is smaller.
    Measured, Case 1 under typical sensors: rho 20 1.88 um, chattering (5.5 % at the bus);
    rho 1600 2.83 um, rated ok."""
    ref = causal.causal_reference(builtin_plant(), get_case(1), (20.0, 1600.0), (0.1,), "spectrum",
                                  sensors="typical")
    low, high = ref.runs
    assert low.status == "chattering" and high.status == "ok" and low.rms_m < high.rms_m
    assert ref.deployable and ref.best == high
    tr = ref.trajectory
    e = (tr.x[:, 0] - tr.x_ref)[get_case(1).window]
    assert ref.best.rms_m == pytest.approx(np.sqrt(np.mean(e**2)), rel=1e-12)  # the best's own run
    # its effort is its own run's, as the metrics report a controller's
    u, i = tr.u[get_case(1).window], tr.x[get_case(1).window, 4]
    assert ref.best.i_rms_A == pytest.approx(np.sqrt(np.mean(i**2)), rel=1e-12)
    assert ref.best.du_rms_V == pytest.approx(np.sqrt(np.mean(np.diff(u) ** 2)), rel=1e-12)
    assert low.hf_rms_V > high.hf_rms_V  # the chattering one has more above the cutoff
    # with the deployable setting left out, the least error is reported, and said to be no such one
    alone = causal.causal_reference(builtin_plant(), get_case(1), (20.0,), (0.1,), "spectrum", sensors="typical")
    assert not alone.deployable and alone.best.rho == 20.0


def _run(rho, status, rms, i):
    return causal.CausalRun(rho, 0.0, status, rms, 0.0, 1.0, 1.0, 1.0, 0.5, du_rms_V=1.0, i_rms_A=i, hf_rms_V=1.0)


def test_within_current_is_the_least_error_rated_ok_at_no_more_current():
    runs = (_run(10, "chattering", 1e-6, 20.0), _run(100, "ok", 2e-6, 30.0), _run(1000, "ok", 3e-6, 26.0),
            _run(10000, "ok", 5e-6, 24.0), _run(1e5, "diverged", None, None))
    ref = causal.CausalReference(3, "spectrum", 0, runs, runs[1], None, 0.0)
    assert ref.within_current(26.0) is runs[2]  # at the current itself counts
    assert ref.within_current(25.9) is runs[3]
    assert ref.within_current(100.0) is runs[1]
    assert ref.within_current(23.0) is None  # the chattering one draws less, but is not one to deploy
    assert ref.least_current == 24.0
    assert causal.CausalReference(3, "spectrum", 0, runs[4:], None, None, 0.0).least_current is None


def test_knowing_the_load_spectrum_helps(sweeps):
    # The spectrum model predicts the load's conditional future; the persistent one (the
    # VDC's assumption) extrapolates its rate. Measured on this piece: 4.39 vs 5.20 um
    # (best of rho 20, 45); the margin of 5 % is well inside that 16 % gap.
    _, _, refs = sweeps
    assert refs["spectrum"].best.rms_m < 0.95 * refs["persistent"].best.rms_m


def test_cli_load_models_match_the_module():
    assert cli_causal.LOAD_MODELS == causal.LOAD_MODELS


@pytest.mark.parametrize("argv,msg", [
    (["--rho", "-1"], "argument --rho: '-1': every value must be a finite number > 0"),
    (["--q-v", "nan"], "argument --q-v: 'nan'"),
    (["--case", "9"], "case"),
])
def test_cli_bad_input_exits_2_and_writes_nothing(tmp_path, capsys, argv, msg):
    out = tmp_path / "o"
    args = ["causal", "--case", "3", "--duration", "0.05", "--out", str(out)]
    try:
        rc = main(args + argv)
    except SystemExit as exc:  # argparse's refusals (an option's type names the option)
        rc = exc.code
    err = capsys.readouterr().err
    assert rc == 2 and msg in err and len(err.strip().splitlines()) == 1
    assert not out.exists()


def test_cli_writes_its_result(tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["causal", "--case", "3", "--duration", "0.3", "--rho", "30", "--q-v", "0", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    res = json.loads((out / "causal.json").read_text())
    assert res["load_model"] == "spectrum" and len(res["runs"]) == 1
    assert res["best"]["rms_m"] == res["runs"][0]["rms_m"] > 0
    # the effort-matched reference: the one setting, if it draws no more current than the controller
    matched = res["within_controller_current"]
    assert (matched == res["runs"][0]) == (res["runs"][0]["i_rms_A"] <= res["controller_i_rms_A"])
    assert f"within vdc (filter)'s RMS current ({res['controller_i_rms_A']:.1f} A): " in capsys.readouterr().out
    assert {p.name for p in out.iterdir()} == {"causal.json", "trajectory.csv", "error.png", "voltage_current.png"}


@pytest.mark.parametrize("horizon", [1, 7, 30])
def test_mpc_moves_as_the_lq_without_active_limits(horizon):
    # The QP's unconstrained minimiser, -H^-1 G s0, starts with the LQ move -K s0 for every
    # horizon, because the terminal cost is the Riccati cost-to-go.
    d = causal.lq_design(builtin_plant(), 1e-4, 30.0, 0.1)
    qp = causal.mpc_problem(d, horizon)
    rng = np.random.default_rng(horizon)
    for _ in range(3):
        s0 = rng.normal(size=7) * [1e-5, 1e-3, 1e5, 10.0, 10.0, 1e4, 1e6]
        du = -np.linalg.solve(qp.H, qp.G @ s0)
        assert du[0] == pytest.approx(-(d.K @ s0), rel=1e-6)


def test_mpc_horizon_out_of_range_is_rejected():
    d = causal.lq_design(builtin_plant(), 1e-4, 30.0)
    for h in (0, -3, causal.MPC_HORIZON_MAX + 1, 2.5):
        with pytest.raises(CaseError, match="horizon"):
            causal.mpc_problem(d, h)


def test_mpc_run_within_the_limits_and_no_worse_than_lq():
    plant = builtin_plant()
    case = dataclasses.replace(get_case(3).truncated(0.35), window_start=0.2)
    lq = causal.causal_reference(plant, case, (30.0,), (0.1,), "spectrum")
    mpc = causal.causal_reference(plant, case, (30.0,), (0.1,), "spectrum", horizon=20)
    tr = mpc.trajectory
    assert mpc.horizon == 20 and mpc.best.status != "diverged" and mpc.best.qp_fallbacks == 0
    assert np.max(np.abs(tr.u)) <= plant.u_max
    assert np.max(np.abs(tr.x[:, 4])) <= plant.i_max
    # The MPC handles the limits the LQ only clips. Measured on this piece: 5.09 um against
    # the LQ's 5.17 um (1.6 %), so the comparison has a margin but no tolerance.
    assert mpc.best.rms_m <= lq.best.rms_m


def test_cli_horizon_out_of_range_exits_2(tmp_path, capsys):
    out = tmp_path / "o"
    rc = main(["causal", "--case", "3", "--duration", "0.05", "--horizon", "-1", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "horizon" in err and not out.exists()


def test_every_setting_of_a_sweep_is_the_same_compiled_code(tmp_path, monkeypatch):
    # the LQ gain is the controller's gain input, not constants in its code: a sweep of
    # several settings compiles (at most) one loop, and each setting still runs its own K
    from eha_design.numeric import cache

    if cache.compiler() is None:
        pytest.skip("no C compiler: the loops run in CasADi's VM")
    monkeypatch.setenv("EHA_DESIGN_CACHE_DIR", str(tmp_path / "cache"))
    case = get_case(3).truncated(0.25)
    before = cache.COMPILES[0]
    ref = causal.causal_reference(builtin_plant(), case, rhos=(1e-3, 1e-2, 1e-1), q_vs=(0.0,), sensors="typical")
    assert cache.COMPILES[0] - before == 1
    rms = [r.rms_m for r in ref.runs]
    assert len(set(rms)) == 3  # three gains, three different runs
    d = causal.lq_design(builtin_plant(), case.Ts, 1e-2)
    ctrl = causal.lq_controller(d, case.Ts)
    assert ctrl.gain_names == causal.LQ_GAIN_NAMES and len(d.K) == len(causal.LQ_GAIN_NAMES)

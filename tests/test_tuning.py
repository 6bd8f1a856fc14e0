"""The tuner: exact gradients, divergence handling, reproducibility, gains files, CLI."""

import json
import subprocess
import sys

import numpy as np
import pytest

from eha_design import CaseError, builtin_plant
from eha_design.controllers import starting_gains
from eha_design.controllers.gains import load_gains
from eha_design.tuning.defaults import HF_MAX
from eha_design.tuning.tuner import TuningConfig, build_problem, sample_plants, tune

PLANT = builtin_plant()
# Small, fast problems: one case cut short, no compilation.
FAST = dict(cases=(1,), short_horizon=0.0, horizon=0.25, jit=False)


@pytest.mark.parametrize("sensors, h", [("ideal", 1e-4), ("typical", 1e-6)])
def test_gradient_matches_finite_differences(sensors, h):
    """d(cost)/d(log10 gains) by AD through the whole sampled-data loop vs central
    differences; tolerance 1e-3 relative to the gradient's norm, the FD truncation error
    being ~1e-7 of it. Under the typical sensors the noisy trajectory switches the PID's
    clamps often, so the cost is smooth only piecewise: a step of 1e-4 decade crosses a kink
    (measured: Kp_x 4.96 by FD against 23.8 by AD), 1e-6 and 1e-7 agree with AD to 4 digits."""
    import casadi as ca

    prob = build_problem(TuningConfig(controller="pid", sensors=sensors, **FAST), PLANT)
    f = prob.terms_function(0.25)
    x = ca.MX.sym("x", len(prob.x0))
    c, peak = f(x)
    grad = ca.Function("g", [x], [ca.gradient(ca.sum1(c), x), ca.gradient(peak, x)])
    g_ad, p_ad = (np.asarray(v).ravel() for v in grad(prob.x0))
    g_fd, p_fd = np.zeros_like(g_ad), np.zeros_like(p_ad)
    for k in range(len(prob.x0)):
        e = np.zeros_like(prob.x0)
        e[k] = h
        (cp, pp), (cm, pm) = ([np.asarray(v).ravel() for v in f(prob.x0 + s * e)] for s in (1, -1))
        g_fd[k] = (cp.sum() - cm.sum()) / (2 * h)
        p_fd[k] = (pp[0] - pm[0]) / (2 * h)
    assert np.linalg.norm(g_ad) > 1e-3  # a real gradient, not a flat zero
    np.testing.assert_allclose(g_ad, g_fd, atol=1e-3 * np.linalg.norm(g_fd))
    np.testing.assert_allclose(p_ad, p_fd, atol=1e-3 * max(np.linalg.norm(p_fd), 1e-9))


def test_tuning_improves_and_is_reproducible():
    cfg = TuningConfig(controller="pid", max_iter=3, **FAST)
    a = tune(cfg, PLANT)
    b = tune(cfg, PLANT)
    assert a.ok and a.cost_final <= a.cost_start
    assert a.gains.values == b.gains.values  # same command, same gains


def test_diverging_start_is_reported_not_crashing():
    """A start whose every scaling leaves the plausible envelope (gains a millionth of
    the working ones: the piston hardly moves and the error passes half the amplitude)
    counts as diverged: NaN costs, an 'infeasible' result, no gains, no exception."""
    start = starting_gains("pid", PLANT)
    bad = start.replace(**{k: v * 1e-6 for k, v in start.values.items()})
    r = tune(TuningConfig(controller="pid", max_iter=2, decades=0.1, cases=(1,), short_horizon=0.0,
                          horizon=0.5, jit=False), PLANT, start=bad)
    assert r.status == "infeasible" and r.gains is None
    assert "diverged" in r.message


def test_gains_file_round_trip(tmp_path):
    r = tune(TuningConfig(controller="pid", max_iter=1, **FAST), PLANT)
    f = tmp_path / "g.json"
    r.gains.write(f)
    g = load_gains(f)
    assert g == r.gains
    d = json.loads(f.read_text())
    assert d["controller"] == "pid" and d["cases"] == [1] and d["seed"] == 0 and d["plant"] == "li2018"
    # every gain but the model observer's, which a file carries only when it has one (not a PID's here)
    from eha_design.controllers.gains import OBSERVER_GAIN_NAMES

    assert "status" in d and "cost" in d and set(d["gains"]) == set(r.gains.values) - set(OBSERVER_GAIN_NAMES)


def test_robust_tuning_continues_from_the_nominal_plant():
    """``robust > 0``: the nominal plant's stage with the whole budget first, then the plant
    samples added for ROBUST_SHARE of it more, from where the first ended. From the starting
    gains directly the samples' chatter made the VDC's start infeasible and ``--robust 3``
    ended in a chattering region (Case 5 19.6 um)."""
    from eha_design.tuning.tuner import ROBUST_SHARE

    lines: list[str] = []
    cfg = TuningConfig(controller="pid", robust=1, noise_seeds=1, max_iter=3, **FAST)
    r = tune(cfg, PLANT, progress=lines.append)
    stages = [ln for ln in lines if ln.startswith("stage ")]
    assert stages == ["stage 1/2 (0.25 s horizons, the nominal plant), 3 iterations at most",
                      f"stage 2/2 (0.25 s horizons, the nominal plant and 1 samples), "
                      f"{max(1, round(ROBUST_SHARE * 3))} iterations at most"], stages
    nominal = tune(TuningConfig(controller="pid", robust=0, noise_seeds=1, max_iter=3, **FAST), PLANT)
    # the first stage is the nominal tune itself, iterate by iterate; the samples' stage runs on
    n = len(nominal.history)
    assert n >= 1 and [h[1:3] for h in r.history[:n]] == [h[1:3] for h in nominal.history]
    assert r.ok and r.iterations > nominal.iterations


def test_robust_samples_are_seeded_and_bounded():
    a, b = sample_plants(PLANT, 3, seed=7), sample_plants(PLANT, 3, seed=7)
    assert a == b and a != sample_plants(PLANT, 3, seed=8)
    for p in a:
        assert 0.6 - 1e-12 <= p.E_e / PLANT.E_e <= 1 / 0.6 + 1e-12
        assert p.F_s / PLANT.F_s == pytest.approx(p.F_c / PLANT.F_c)


def test_robust_terms_run_each_plant():
    """Each (case, plant) cost of a robust problem is that plant's own run: the batch of
    plants must not collapse onto one parameter column (a map-broadcast bug once made all
    robust costs equal to the nominal one)."""
    import casadi as ca

    from eha_design.tuning.tuner import _Builder

    prob = build_problem(TuningConfig(controller="pid", robust=2, noise_seeds=1, **FAST), PLANT)
    costs = np.asarray(prob.terms_function(0.25)(prob.x0)[0]).ravel()
    assert len(costs) == 3 and len(set(costs.round(9))) == 3
    b = prob.builder
    for k, plant in enumerate(prob.plants):
        alone = _Builder(b.cfg, b.ctrl, b.g_start, b.tunable, b.adapt_idx, [plant], PLANT)
        lg = ca.MX.sym("lg", b.nx)
        f = ca.Function("f", [lg], [ca.vertcat(*alone.terms(lg, 0.25)[0])])
        assert float(f(prob.x0)) == pytest.approx(costs[k], rel=1e-12, abs=1e-12)


def test_bad_config():
    with pytest.raises(CaseError, match="case"):
        TuningConfig(cases=(9,))
    with pytest.raises(CaseError, match="max_iter"):
        TuningConfig(max_iter=0)


def _cli(*args):
    return subprocess.run([sys.executable, "-m", "eha_design", "tune", *args], capture_output=True, text=True)


def test_cli_bad_start_file_exits_2(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text('{"controller": "pid", "gains": {"Kp_x": -1}}')
    out = tmp_path / "out.json"
    r = _cli("--controller", "pid", "--start", str(bad), "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1 and not out.exists()
    r = _cli("--controller", "pid", "--cases", "1,x", "--out", str(out))
    assert r.returncode == 2 and not out.exists()


@pytest.mark.parametrize("controller", ["rsmc", "pid"])
def test_cli_absurd_start_is_bad_input_and_keeps_out(tmp_path, controller):
    """All gains 1e30: the tuner, searching 2 decades around its start, cannot come back;
    refused as bad input before anything is compiled (measured before: rsmc stopped IPOPT
    at once, "Invalid_Number_Detected", and the start was written over --out)."""
    start = tmp_path / "absurd.json"
    data = json.loads(default_gains_text(controller))
    data["gains"] = {k: 1e30 for k in data["gains"]}
    start.write_text(json.dumps(data))
    out = tmp_path / "g.json"
    out.write_text(default_gains_text(controller))
    r = _cli("--controller", controller, "--cases", "1", "--max-iter", "3", "--horizon", "0.1", "--start", str(start),
             "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr and "compiling" not in r.stdout, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and f"{start}: gains." in lines[0] and "= 1e+30 lies" in lines[0], lines
    assert out.read_text() == default_gains_text(controller)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["absurd.json", "g.json"]


def default_gains_text(controller):
    from pathlib import Path

    return (Path(__file__).resolve().parents[1] / "eha_design" / "data" / f"{controller}_default.json").read_text()


def test_cli_writes_gains(tmp_path):
    out = tmp_path / "g.json"
    r = _cli("--controller", "pid", "--cases", "1", "--max-iter", "1", "--horizon", "0.25",
             "--short-horizon", "0", "--no-jit", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "iter" in r.stdout and "held-out plants" in r.stdout and "fresh noise seed" in r.stdout
    assert "closed-loop modes of the tuned gains (eha-design modes): pid: " in r.stdout  # its least damped mode
    g = load_gains(out)
    assert g.controller == "pid" and g.metadata["options"]["sensors"] == "typical"
    assert "--sensors typical" in g.metadata["source"]


def test_cli_refuses_gains_that_validate_worse(tmp_path, monkeypatch, capsys):
    """Gains that validate worse than the start on a tuning case: exit 1, --out untouched,
    the result kept beside it; --allow-worse writes it."""
    import eha_design.tuning.tuner as tuning_mod
    from eha_design.cli import main
    from eha_design.tuning.tuner import CaseReport, TuningResult

    g = starting_gains("pid", PLANT)
    worse = TuningResult("max_iter", "IPOPT max_iter", g, -10.0, -11.0,
                         (CaseReport(1, -10.0, -11.0, 1e-6, 2e-6),), 3, 1.0, (), g)
    monkeypatch.setattr(tuning_mod, "tune", lambda *a, **k: worse)
    out = tmp_path / "g.json"
    out.write_text("previous")
    rc = main(["tune", "--controller", "pid", "--cases", "1", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 1 and out.read_text() == "previous" and "worse than the start" in err
    assert load_gains(tmp_path / "g.worse.json") == g
    rc = main(["tune", "--controller", "pid", "--cases", "1", "--out", str(out), "--allow-worse"])
    written = load_gains(out)
    assert rc == 0 and written.values == g.values
    assert written.metadata["source"] == g.metadata["source"] + " --allow-worse"  # reproduces the file


def test_cli_case_beyond_the_actuator_exits_2_at_once(tmp_path):
    """Case 3's load (up to 30 kN) exceeds the small EHA's A_e P_max (25 kN): no gains can
    meet the pressure limit, and the tuner says so before compiling anything."""
    from pathlib import Path

    small = Path(__file__).parent / "data" / "small_eha.toml"
    out = tmp_path / "g.json"
    r = _cli("--controller", "pid", "--plant", str(small), "--out", str(out))
    assert r.returncode == 2 and "Traceback" not in r.stderr and not out.exists()
    assert "case 3" in r.stderr and "--cases 1,2,4" in r.stderr
    assert len(r.stderr.strip().splitlines()) == 1


def test_vdc_composite_update_is_held_off_while_tuning_and_written_back():
    """The composite update's gammas are not decision variables, are zero in the
    optimised loop, and come back with their start values (the starting gains have it on)."""
    prob = build_problem(TuningConfig(controller="vdc", **FAST), PLANT)
    names = prob.controller.gain_names
    kept = {names[k]: v for k, v in prob.kept.items()}
    start = starting_gains("vdc", PLANT)
    assert set(kept) == {n for n in names if n.startswith("gamma_")} and kept == {n: start.values[n] for n in kept}
    assert any(v > 0 for v in kept.values())
    assert not any(n.startswith("gamma_") for n in prob.names)
    assert all(prob.g_start[k] == 0.0 for k in prob.kept)
    r = tune(TuningConfig(controller="vdc", max_iter=1, cases=(1,), short_horizon=0.0, horizon=0.05, jit=False),
             PLANT)
    assert {n: r.gains.values[n] for n in kept} == kept


def test_vdc_composite_update_can_be_optimised_in_the_loop():
    """With ``composite_in_loop`` nothing is held off: the optimised loop is the validated one
    (the composite update on), the gammas are still not decision variables, and the gains'
    recorded command carries the option."""
    from eha_design.tuning.tuner import _tune_command

    cfg = TuningConfig(controller="vdc", composite_in_loop=True, **FAST)
    prob = build_problem(cfg, PLANT)
    names = prob.controller.gain_names
    assert prob.kept == {}
    assert prob.builder.ctrl.options["composite"] is True
    assert not any(n.startswith("gamma_") for n in prob.names)
    assert all(prob.g_start[k] == starting_gains("vdc", PLANT).values[n] for k, n in enumerate(names)
               if n.startswith("gamma_"))
    assert any(prob.g_start[k] > 0 for k, n in enumerate(names) if n.startswith("gamma_"))
    assert "--composite-in-loop" in _tune_command(cfg, PLANT)
    assert "--composite-in-loop" not in _tune_command(TuningConfig(controller="vdc", **FAST), PLANT)


def test_cli_notes_a_case_the_tuning_made_worse():
    """The tune command says which case validates worse than the start, and what to try."""
    from eha_design.cli.tune import validation_notes
    from eha_design.tuning.tuner import CaseReport, TuningResult
    cases = (CaseReport(1, -11.0, -13.0, 4.6e-8, 1.6e-8), CaseReport(4, -9.7, -10.4, 1.89e-7, 4.59e-6),
             CaseReport(2, -9.0, -9.5, None, 1e-7))
    r = TuningResult("max_iter", "", None, -10.0, -11.0, cases, 11, 1.0)
    notes = validation_notes(r, TuningConfig(controller="vdc", derivatives="exact"))
    assert len(notes) == 1 and "case 4" in notes[0] and "4.59 um against 0.189 um" in notes[0]
    assert "--derivatives filter" in notes[0]
    assert "--horizon" in validation_notes(r, TuningConfig(controller="pid"))[0]
    # whole cases already: no advice to lengthen them; with the composite update held off
    # while optimising (gains that have it on), that is named and the option to keep it on offered
    gains = starting_gains("vdc", PLANT)
    held = TuningResult("max_iter", "", gains, -10.0, -11.0, cases, 11, 1.0)
    whole = validation_notes(held, TuningConfig(controller="vdc", horizon=None))[0]
    assert "--horizon" not in whole and "tuning horizons" not in whole
    assert "held off while optimising" in whole and whole.endswith("try --composite-in-loop")
    assert "held off" not in validation_notes(held, TuningConfig(controller="vdc", horizon=None,
                                                                 composite_in_loop=True))[0]


def test_a_tuned_run_rated_other_than_ok_is_worse_when_the_start_was_ok():
    """Chatter or the bus voltage in the tuned gains' validation runs counts as worse than the
    start when the start's runs were rated ok (the command exits 1, the file goes beside), and
    is warned about in words when the start's were rated so too (then it is written)."""
    from eha_design.cli.tune import validation_notes, validation_warnings
    from eha_design.tuning.tuner import CaseReport, TuningResult
    words = "seed 2000: 26.3 V RMS of the voltage above 250 Hz"
    base = dict(case=1, cost_before=-11.0, cost_after=-13.0, rms_before_m=4e-6, rms_after_m=2e-6,
                validation_cost_before=-7.0, validation_cost_after=-8.0)
    clean = CaseReport(**base)
    made = CaseReport(**base, status_before="ok", status_after="chattering", flags_after=words)
    kept = CaseReport(**{**base, "case": 3}, status_before="chattering", status_after="chattering", flags_after=words)
    assert not clean.worse and made.worse and not kept.worse  # a lower cost does not excuse the chatter
    r = TuningResult("max_iter", "", None, -10.0, -11.0, (clean, made, kept), 11, 1.0)
    notes = validation_notes(r, TuningConfig(controller="pid"))
    assert len(notes) == 1 and "case 1" in notes[0] and "rated chattering where the start's was ok" in notes[0]
    assert words in notes[0]
    warns = validation_warnings(r)
    assert len(warns) == 1 and warns[0].startswith("warning: case 3") and "not a controller to deploy" in warns[0]


def test_the_validation_rates_the_runs_as_simulate_does():
    """The PID's starting gains chatter under typical sensors on Case 1 (measured: 26-27 V RMS
    above 250 Hz), and one iteration does not cure it: the validation says so, before and
    after, where it used to report only their RMS."""
    r = tune(TuningConfig(controller="pid", max_iter=1, **FAST), PLANT)
    c = r.cases[0]
    assert (c.status_before, c.status_after) == ("chattering", "chattering"), c
    assert c.flagged and not c.worse and "above 250 Hz" in c.flags_after


def test_an_ipopt_run_that_needs_its_restoration_phase_is_a_stall_not_max_iter():
    """With its restoration phase off (the tuner's options), IPOPT reports an infeasible
    problem as "Maximum_Iterations_Exceeded" before its budget; the tuner calls that a stall
    (and restarts), not the end of its budget."""
    import casadi as ca

    from eha_design.tuning.tuner import ipopt_status
    x = ca.SX.sym("x")
    solver = ca.nlpsol("s", "ipopt", {"x": x, "f": x**2, "g": x**2 + 1},
                       {"ipopt.print_level": 0, "print_time": False, "ipopt.sb": "yes",
                        "ipopt.max_resto_iter": 0, "ipopt.max_iter": 30, "error_on_fail": False})
    solver(x0=3, lbg=-ca.inf, ubg=0.5)  # x^2 + 1 <= 0.5: no x meets it
    st = solver.stats()
    assert st["return_status"] == "Maximum_Iterations_Exceeded" and st["iter_count"] < 30
    assert ipopt_status(st["return_status"], st["iter_count"], 30) == "stalled"
    assert ipopt_status("Maximum_Iterations_Exceeded", 30, 30) == "max_iter"
    assert ipopt_status("Solve_Succeeded", 4, 30) == "converged"


def test_noise_seeds_are_runs_of_their_own():
    """Each noise realisation is its own term: the seeds differ, and one (case, plant) has
    as many terms as seeds."""
    prob = build_problem(TuningConfig(controller="pid", noise_seeds=3, **FAST), PLANT)
    costs = np.asarray(prob.terms_function(0.25)(prob.x0)[0]).ravel()
    assert len(costs) == 3 and len(set(costs.round(12))) == 3
    ideal = build_problem(TuningConfig(controller="pid", noise_seeds=3, sensors="ideal", **FAST), PLANT)
    same = np.asarray(ideal.terms_function(0.25)(ideal.x0)[0]).ravel()
    assert len(set(same.round(12))) == 1  # without noise the seeds are the same run


def test_a_stage_with_no_feasible_iterate_keeps_the_least_violating_one_not_the_start():
    """A robust VDC tune once reported 30 iterations and wrote the start gains: no iterate
    met FEAS_TOL, so the stage fell back to its starting point. The callback keeps the
    least violating iterate (ties by cost) for that case."""
    import casadi as ca

    from eha_design.tuning.tuner import FEAS_TOL, _Progress

    cb = _Progress(2, 1, lambda s: None, [], 0.0)
    names = ca.nlpsol_out()

    def iterate(x, f, g):
        d = {"x": np.array(x, float), "f": f, "g": np.array([g], float)}
        cb._eval([d.get(n, np.zeros(0)) for n in names])

    iterate([0.0, 0.0], -5.0, 1.08)     # the start, infeasible
    iterate([1.0, 0.0], -7.0, 1.0 + 3e-5)
    iterate([2.0, 0.0], -7.5, 1.002)
    iterate([3.0, 0.0], -6.0, 1.0 + 3e-5)  # as little violation, worse cost
    assert cb.best is None
    x, note = cb.kept()
    assert list(x) == [1.0, 0.0] and "least violating" in note and "3e-05" in note
    iterate([4.0, 0.0], -6.5, 1.0 + FEAS_TOL / 2)  # feasible: it is the best
    x, note = cb.kept()
    assert list(x) == [4.0, 0.0] and note == ""


def test_chatter_term_measures_the_command_above_the_cutoff():
    """The tuner's chatter surrogate on constructed commands: a tone well above the cutoff
    keeps its mean square a^2/2, one well below it is removed, and the window counts."""
    import casadi as ca

    from eha_design.sim.metrics import HF_CUTOFF_HZ
    from eha_design.tuning.tuner import hf_mean_square

    Ts, N = 1e-4, 6000
    t = np.arange(N) * Ts
    ones = ca.DM.ones(1, N)

    def ms(u, win=ones):
        return float(hf_mean_square(ca.DM(u).T, win, Ts))

    high = 20.0 * np.sin(2 * np.pi * 4 * HF_CUTOFF_HZ * t)
    low = 20.0 * np.sin(2 * np.pi * HF_CUTOFF_HZ / 25 * t)
    assert ms(high) == pytest.approx(200.0, rel=0.05)
    assert ms(low) < 1e-2 * 200.0
    assert ms(np.full(N, 130.0)) == pytest.approx(0.0, abs=1e-20)
    # only the window's samples count: chatter outside it costs nothing
    half = np.where(t < 0.3, high, 0.0)
    late = ca.DM((t >= 0.3).astype(float)).T
    assert ms(half, late) < 1e-3 * ms(half)
    # and it enters the objective with the weight, relative to the flag level
    cfg = TuningConfig(hf_weight=2.0)
    from eha_design.tuning.tuner import run_cost
    assert run_cost(1e-6, 0.0, 0.0, cfg, hf_rel_ms=0.5) - run_cost(1e-6, 0.0, 0.0, cfg) == pytest.approx(1.0)
    with pytest.raises(CaseError, match="hf_weight"):
        TuningConfig(hf_weight=-1.0)
    for bad in (-0.5, float("nan"), float("inf")):
        with pytest.raises(CaseError, match="hf_max"):
            TuningConfig(hf_max=bad)
    # the VDC's default constraint, none for the others, and 0 asks for none
    assert TuningConfig(controller="vdc").hf_max == HF_MAX["vdc"] and TuningConfig(controller="pid").hf_max is None
    assert not TuningConfig(controller="vdc", hf_max=0.0).hf_max
    # the gains' recorded command gives the chatter options back
    from eha_design.tuning.tuner import _tune_command
    cmd = _tune_command(TuningConfig(hf_weight=0.5, hf_max=0.7), builtin_plant())
    assert "--hf-weight 0.5" in cmd and "--hf-max 0.7" in cmd
    assert "--hf" not in _tune_command(TuningConfig(controller="pid"), builtin_plant())
    # the VDC's command names its chatter constraint and filter choice, whatever their defaults
    words = _tune_command(TuningConfig(controller="vdc", hf_max=0.0, tune_filter=False), builtin_plant()).split()
    assert words[words.index("--hf-max") + 1] == "0" and "--no-tune-filter" in words and "--hf-weight" not in words


def test_chatter_constraint_enters_the_peak():
    """``hf_max``: each run's chatter over its allowed level is one more ratio in the smooth
    peak that must stay <= 1 (a tight bound makes the same start infeasible, none leaves the
    peak to the current, pressure and at-limit ratios)."""
    free = build_problem(TuningConfig(controller="pid", noise_seeds=1, **FAST), PLANT)
    tight = build_problem(TuningConfig(controller="pid", noise_seeds=1, hf_max=1e-3, **FAST), PLANT)
    peak_free = float(free.terms_function(0.25)(free.x0)[1])
    peak_tight = float(tight.terms_function(0.25)(tight.x0)[1])
    assert peak_free < 1 < peak_tight


def test_current_term_is_the_runs_copper_loss_times_its_weight():
    """``current_weight``: each run's cost gains the weight times the scored window's mean
    ``(i_e/i_max)^2``, the same figure the metrics report as ``i_rms_A`` of an independent
    simulation of that run; off (0) by default, refused when negative, and recorded in the
    gains' command."""
    from eha_design.controllers.sensors import load_sensors
    from eha_design.sim.cases import get_case
    from eha_design.sim.metrics import effort_metrics
    from eha_design.sim.simulation import simulate_closed_loop
    from eha_design.tuning.tuner import TUNE_SEED_BASE, _tune_command, run_cost

    assert TuningConfig().current_weight == 0.0
    base = build_problem(TuningConfig(controller="pid", noise_seeds=1, **FAST), PLANT)
    weighted = build_problem(TuningConfig(controller="pid", noise_seeds=1, current_weight=2.0, **FAST), PLANT)
    c0 = float(base.terms_function(0.25)(base.x0)[0])
    c2 = float(weighted.terms_function(0.25)(weighted.x0)[0])
    case = get_case(1).truncated(0.25)
    run = simulate_closed_loop(base.controller, PLANT, case, base.g_start, n_sub=base.config.n_sub,
                               sensors=load_sensors("typical"), seed=TUNE_SEED_BASE)
    i_rel_ms = (effort_metrics(run, case, PLANT.u_max)["i_rms_A"] / PLANT.i_max) ** 2
    assert i_rel_ms > 1e-3  # the start draws current: the term is not trivially zero
    # The optimised loop runs the smooth surrogate of the plant and quantiser, not the exact
    # plant simulated here: measured 2.8e-5 apart in this term. 1e-3 still tells a wrong
    # normalisation (i_e/i_max, not squared: 6x) or the whole run, not the window (8x) apart.
    assert c2 - c0 == pytest.approx(2.0 * i_rel_ms, rel=1e-3)
    # the validation's cost takes the same term
    cfg = TuningConfig(current_weight=2.0)
    assert run_cost(1e-6, 0.0, 0.0, cfg, i_rel_ms=0.25) - run_cost(1e-6, 0.0, 0.0, cfg) == pytest.approx(0.5)
    for bad in (-1.0, float("nan"), float("inf")):
        with pytest.raises(CaseError, match="current_weight"):
            TuningConfig(current_weight=bad)
    assert "--current-weight 2" in _tune_command(cfg, PLANT)
    assert "--current-weight" not in _tune_command(TuningConfig(), PLANT)


def test_the_oracle_gives_ipopt_casadis_own_numbers_to_the_bit_once_per_point():
    """IPOPT's four calls go to :class:`NLPOracle` (one evaluation per point, both gradients
    in one two-direction reverse sweep). It must answer exactly what CasADi's own
    ``nlp_f``, ``nlp_g``, ``nlp_grad_f`` and ``nlp_jac_g`` answer, so that IPOPT's path and
    the tuned gains do not change; and run each simulation once per point."""
    import casadi as ca

    from eha_design.errors import clear_interrupt, note_interrupt
    from eha_design.tuning.oracle import NLPOracle

    prob = build_problem(TuningConfig(controller="pid", noise_seeds=2, **FAST), PLANT)
    f = prob.terms_function(0.25)
    n = len(prob.x0)
    lg = ca.MX.sym("lg", n)
    c, g = f(lg)
    ref = ca.nlpsol("ref", "ipopt", {"x": lg, "f": ca.sum1(c) / c.numel(), "g": g},
                    {"ipopt.print_level": 0, "print_time": False})
    oracle = NLPOracle(f, n)
    calls = []
    values = oracle._run_values
    oracle._run_values = lambda x: calls.append(1) or values(x)
    nlp, opts = oracle.nlp()
    f_cb, g_cb = (ca.Function(k, [nlp["x"]], [nlp[k]]) for k in ("f", "g"))
    for x in (prob.x0, prob.x0 + 0.05):
        J_ref = float(ref.get_function("nlp_f")(x, ca.DM()))
        g_ref = float(ref.get_function("nlp_g")(x, ca.DM()))
        dJ_ref = np.asarray(ref.get_function("nlp_grad_f")(x, ca.DM())[1]).ravel()
        dg_ref = np.asarray(ref.get_function("nlp_jac_g")(x, ca.DM())[1]).ravel()
        assert np.linalg.norm(dJ_ref) > 1e-3 and np.linalg.norm(dg_ref) > 0  # real gradients
        before = len(calls)
        assert float(f_cb(x)) == J_ref and float(g_cb(x)) == g_ref
        J, dJ = (np.asarray(v).ravel() for v in opts["grad_f"](x, ca.DM()))
        gv, dg = (np.asarray(v).ravel() for v in opts["jac_g"](x, ca.DM()))
        assert J[0] == J_ref and gv[0] == g_ref
        assert np.array_equal(dJ, dJ_ref) and np.array_equal(dg, dg_ref)
        assert len(calls) == before + 1  # f, g and both gradients: one evaluation of the values
    # an interrupt: every later call answers NaN at once, and the oracle says why
    note_interrupt()
    try:
        assert np.isnan(float(f_cb(prob.x0 + 0.1))) and oracle.interrupted
    finally:
        clear_interrupt()


def test_the_compiled_chunks_give_the_virtual_machines_numbers_to_the_bit():
    """With a C compiler the tuner's loop runs as a loop of compiled TUNE_CHUNK-sample chunks
    (each with its derivatives). Its costs, constraint and both gradients must be those of
    the same chunks in CasADi's virtual machine (a machine without a compiler, or --no-jit),
    to the bit, so IPOPT's path does not change. Sample by sample (a horizon that is not a
    multiple of the chunk): the same values, and gradients that sum the adjoints in another
    order, so they agree to rounding only."""
    from eha_design.numeric.cache import compiler
    from eha_design.tuning.oracle import NLPOracle
    from eha_design.tuning.tuner import TUNE_CHUNK

    if compiler() is None:
        pytest.skip("no C compiler: the tuner runs CasADi's virtual machine only")
    answers = []
    for jit, chunked in ((True, True), (False, True), (True, False)):
        cfg = TuningConfig(controller="pid", cases=(1,), short_horizon=0.0, horizon=0.05, jit=jit)
        prob = build_problem(cfg, PLANT)
        assert prob.builder.chunk is not None
        if not chunked:
            prob.builder.chunk = None
        f = prob.terms_function(0.05)
        o = NLPOracle(f, len(prob.x0))
        x = prob.x0 + 0.05
        answers.append((o.values(x), o.gradients(x), np.asarray(f(x)[0]).ravel()))
    (v1, (dJ1, dg1), c1), (v2, (dJ2, dg2), c2), (v3, (dJ3, dg3), c3) = answers
    assert np.linalg.norm(dJ1) > 1e-3  # a real gradient
    assert v1 == v2 and np.array_equal(dJ1, dJ2) and np.array_equal(dg1, dg2) and np.array_equal(c1, c2)
    assert v3 == v1 and np.array_equal(c3, c1)
    assert np.allclose(dJ3, dJ1, rtol=1e-9, atol=0) and np.allclose(dg3, dg1, rtol=1e-9, atol=0)
    # the horizon's samples are a multiple of the chunk here, so the chunks did run
    from eha_design.sim.cases import get_case

    assert get_case(1).truncated(0.05).n_samples % TUNE_CHUNK == 0


def test_the_data_inputs_are_not_differentiated_and_the_gradients_do_not_change(monkeypatch):
    """The loop step's reference, loads, noise and plants are data (``is_diff_in``): its
    reverse computes no adjoints for them, and the tuner's gradients are those of a step that
    differentiates every input, to the bit."""
    from eha_design.tuning import tuner
    from eha_design.tuning.oracle import NLPOracle

    answers = []
    for differentiable in (tuner.DIFFERENTIABLE_INPUTS, ("z", "r", "F_true", "F_meas", "w", "g", "q", "p")):
        monkeypatch.setattr(tuner, "DIFFERENTIABLE_INPUTS", differentiable)
        cfg = TuningConfig(controller="pid", cases=(1,), short_horizon=0.0, horizon=0.05, jit=False)
        prob = build_problem(cfg, PLANT)
        step = prob.builder.step
        adj = step.reverse(2)
        data = [k for k, n in enumerate(step.name_in()) if n not in differentiable]
        assert all(adj.sparsity_out(k).nnz() == 0 for k in data)
        assert all(adj.sparsity_out(step.name_in().index(n)).nnz() > 0 for n in ("z", "g"))
        f = prob.terms_function(0.05)
        o = NLPOracle(f, len(prob.x0))
        x = prob.x0 + 0.05
        answers.append((adj.n_instructions(), o.values(x), o.gradients(x)))
    (n1, v1, (dJ1, dg1)), (n2, v2, (dJ2, dg2)) = answers
    assert n1 < n2  # less arithmetic ...
    assert np.linalg.norm(dJ1) > 1e-3 and v1 == v2  # ... for the same numbers
    assert np.array_equal(dJ1, dJ2) and np.array_equal(dg1, dg2)


def test_the_oracles_bound_functions_answer_as_plain_calls():
    """The oracle evaluates its functions in memory bound once (a plain call allocates the
    work vector each time); a dense result is read in place, a structurally sparse one
    goes through CasADi's matrices. Either way: the numbers of a plain call."""
    import casadi as ca

    from eha_design.tuning.oracle import _Bound

    x = ca.MX.sym("x", 3)
    dense = ca.Function("dense", [x], [ca.sin(x) * x[0], ca.sumsqr(x)])
    sparse = ca.Function("sparse", [x], [ca.jacobian(ca.vertcat(x[0] * x[1], x[2] ** 2), x)])
    assert not sparse.sparsity_out(0).is_dense()
    for f in (dense, sparse):
        bound = _Bound(f)
        assert (bound.evaluate is None) == (f is sparse)
        for v in (np.array([0.3, -1.2, 2.0]), np.array([1.0, 2.0, 3.0])):
            got = bound(v.tobytes())
            want = f.call([v])
            assert len(got) == len(want)
            for a, b in zip(got, want):
                assert np.array_equal(np.atleast_2d(np.asarray(a)), np.atleast_2d(np.asarray(ca.densify(b))))


def test_held_out_plants_are_run_with_the_nominal_model():
    """The validation's held-out plants are plants the controller runs on, its model the
    nominal one, as in the objective's robust samples and a Monte-Carlo campaign: the shipped
    RSMC tracks held-out plant 2 of Case 1 (measured 2.99 um); told that plant as its model,
    it chatters (measured 144.7 um), because its gains place the piston mode at an absolute
    omega_h."""
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.sim.cases import get_case
    from eha_design.sim.simulation import simulate_closed_loop
    from eha_design.tuning.tuner import _validation_figures

    plant = builtin_plant()
    held = sample_plants(plant, 2, TuningConfig().seed + 1)[1]
    ctrl = get_controller("rsmc", sensors="typical")
    g = np.asarray(shipped_gains("rsmc", plant).vector(ctrl.gain_names))
    case = get_case(1)
    rms, _, _, _, runs, rated = _validation_figures(ctrl, plant, case, g, [1], TuningConfig(controller="rsmc"),
                                                    sample=held)
    assert rms is not None and rms < 10e-6, rms
    assert [m.status for m in rated] == ["ok"]  # rated at the held-out plant's own limits
    told = simulate_closed_loop(ctrl, held, case, g, seed=1)  # the model = the held-out plant
    w = case.window
    assert np.sqrt(np.mean((told.x[w, 0] - told.x_ref[w]) ** 2)) > 5 * rms


def test_cli_validation_seeds_are_used_and_recorded(tmp_path):
    """``--validation-seeds 3``: the validation says it used three fresh seeds, and the gains'
    recorded command carries the option (the validation decides whether they are written)."""
    out = tmp_path / "g.json"
    r = _cli("--controller", "pid", "--cases", "1", "--max-iter", "1", "--horizon", "0.25", "--no-jit",
             "--validation-seeds", "3", "--out", str(out))
    assert r.returncode == 0, r.stderr
    assert "3 fresh noise seed(s)" in r.stdout
    g = load_gains(out)
    assert "--validation-seeds 3" in g.metadata["source"] and g.metadata["options"]["validation_seeds"] == 3


def test_a_wide_spread_across_validation_seeds_is_warned_of():
    """Gains good on some noise realisations only: the mean over the validation's seeds hides
    it, the spread does not (measured: a tune validated on six seeds, Case 2 0.62-0.977 um)."""
    from eha_design.cli.tune import validation_warnings
    from eha_design.tuning.tuner import SEED_SPREAD, CaseReport, TuningResult

    def result(lo, hi):
        c = CaseReport(2, -8.0, -8.2, 1.2e-6, 0.78e-6, rms_after_range_m=(lo, hi))
        return TuningResult("max_iter", "", None, -8.0, -8.2, (c,), 30, 1.0)

    wide = validation_warnings(result(0.62e-6, 0.977e-6))
    assert len(wide) == 1 and "case 2" in wide[0] and "0.62-0.977 um" in wide[0]
    assert validation_warnings(result(0.61e-6, 0.61e-6 * SEED_SPREAD)) == []  # at the bound: no warning
    assert validation_warnings(result(0.61e-6, 0.71e-6)) == []  # the shipped VDC's spread on eight seeds
    assert not CaseReport(2, 0, 0, None, None).seed_sensitive  # a diverged validation has no spread

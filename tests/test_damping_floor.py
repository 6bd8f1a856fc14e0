"""The tuner's damping floor (``TuningConfig.min_damping``, ``tune --min-damping``): the
least damped loop mode's damping and its exact gradient
(:func:`eha_design.analysis.modes.damping_sensitivity`), merged into the tuning's one smooth
constraint, and binding when the floor lies above where the tuning would go."""

import math
import re
from pathlib import Path

import numpy as np
import pytest

from eha_design import CaseError, builtin_plant
from eha_design.analysis.modes import closed_loop_modes, damping_sensitivity
from eha_design.cli import main
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.gains import build_options, load_gains
from eha_design.tuning.oracle import smooth_max
from eha_design.tuning.tuner import LSE_BETA, TuningConfig, _lse, build_problem, tune

PLANT = builtin_plant()
FAST = dict(cases=(1,), short_horizon=0.0, horizon=0.25, jit=False)


def test_the_damping_gradient_is_the_eigenvalues_own_change():
    """Against central differences of the damping that closed_loop_modes reports, the ramp
    re-run at each point (so the operating point moves, which the gradient holds): measured
    to agree to 5 digits on the shipped VDC; the tolerance is 1e-3 of the largest. (Its mode:
    74.2 Hz, damping 0.57; the gains shipped before the flat rates rang at 79 Hz, 0.34.)"""
    gains = shipped_gains("vdc", PLANT)
    ctrl = get_controller("vdc", sensors="typical", **build_options(gains))
    g0 = np.asarray(gains.vector(ctrl.gain_names), dtype=float)
    analysis, grad = damping_sensitivity(ctrl, g0, PLANT)
    m = analysis.least_damped
    assert m == closed_loop_modes(ctrl, g0, PLANT).least_damped and 65 < m.f_hz < 85
    names = ("lambda", "k4", "k6", "omega_f")
    ad, fd = [], []
    for name in names:
        j = ctrl.gain_names.index(name)
        h = 1e-4 * g0[j]
        up, down = g0.copy(), g0.copy()
        up[j] += h
        down[j] -= h
        zs = [closed_loop_modes(ctrl, g, PLANT).least_damped.damping for g in (up, down)]
        fd.append((zs[0] - zs[1]) / (2 * h) * g0[j])  # per unit relative change of the gain
        ad.append(grad[j] * g0[j])
    assert max(abs(v) for v in ad) > 0.05  # a real gradient: these gains move the mode
    np.testing.assert_allclose(ad, fd, atol=1e-3 * max(abs(v) for v in fd))


def test_the_merged_constraint_is_the_tuners_smooth_maximum():
    import casadi as ca

    rng = np.random.default_rng(3)
    for _ in range(5):
        v = rng.uniform(0.2, 1.5, 2)
        assert smooth_max(v, [None, None], LSE_BETA)[0] == pytest.approx(float(_lse(ca.DM(v).T)), rel=1e-12)
    # its gradient, from the parts' gradients, against central differences of the value
    grads = [np.array([1.0, -2.0, 0.5]), np.array([0.3, 0.0, 4.0])]
    x0 = np.array([0.1, 0.2, 0.3])

    def parts(x):
        return np.array([0.9 + grads[0] @ x, 0.95 + grads[1] @ x])

    value, grad = smooth_max(parts(x0), grads, LSE_BETA)
    fd = [(smooth_max(parts(x0 + e), [None, None], LSE_BETA)[0] - smooth_max(parts(x0 - e), [None, None],
                                                                               LSE_BETA)[0]) / 2e-7
          for e in np.eye(3) * 1e-7]
    np.testing.assert_allclose(grad, fd, rtol=1e-5, atol=1e-9)
    assert value >= max(parts(x0))  # an upper bound of the maximum


@pytest.mark.parametrize("bad", [-0.1, 1.0, math.nan, True])
def test_a_floor_that_is_no_damping_ratio_is_refused(bad):
    with pytest.raises(CaseError, match="min_damping"):
        TuningConfig(controller="pid", min_damping=bad, **FAST)


def test_the_floor_binds_where_the_tuning_would_go_below_it():
    """The PID's short tuning lowers its least damped mode from 0.742 to 0.648 unconstrained
    (measured); with a floor of 0.72 it keeps it there, at a price in tracking cost."""
    floor = 0.72
    probe = build_problem(TuningConfig(controller="pid", min_damping=floor, **FAST), PLANT)
    start, _ = probe.floor.damping(probe.x0)
    runs = {}
    for f in (0.0, floor):
        r = tune(TuningConfig(controller="pid", max_iter=8, min_damping=f, **FAST), PLANT)
        x = np.log10([r.gains.values[n] for n in probe.names])
        runs[f] = (r, probe.floor.damping(x)[0])
    (free, z_free), (held, z_held) = runs[0.0], runs[floor]
    assert start > floor > z_free  # without the floor the tuning goes below it ...
    assert z_held >= floor - 5e-3  # ... with it, it stays at it (IPOPT's tolerance)
    assert held.cost_final > free.cost_final  # and pays for it in the cost
    words = held.gains.metadata["source"].split()  # the recorded command reproduces the floor
    assert words[words.index("--min-damping") + 1] == "0.72"
    assert "--min-damping" not in free.gains.metadata["source"]


def test_cli_records_the_floor_and_warns_when_the_budget_did_not_reach_it(tmp_path, capsys):
    out = tmp_path / "g.json"
    rc = main(["tune", "--controller", "pid", "--cases", "1", "--horizon", "0.25", "--max-iter", "1",
               "--no-jit", "--min-damping", "0.95", "--allow-worse", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "lies below --min-damping 0.95" in err
    assert load_gains(out).metadata["options"]["min_damping"] == 0.95 and " --min-damping 0.95" in load_gains(out).metadata["source"]
    capsys.readouterr()
    assert main(["tune", "--controller", "pid", "--min-damping", "1.5", "--out", str(tmp_path / "h.json")]) == 2
    err = capsys.readouterr().err
    assert "min_damping = 1.5" in err and len(err.strip().splitlines()) == 1
    assert not (tmp_path / "h.json").exists()


def test_a_loop_with_nothing_to_measure_counts_as_undamped_not_as_met():
    """Gains six decades up put the PID's loop at the drive's limits from the start of the ramp:
    no small-signal mode to measure. The floor counts it as a growing real mode (damping -1),
    finite, with no gradient of its own, so that IPOPT is led back by the simulations' limits."""
    floor = 0.5
    prob = build_problem(TuningConfig(controller="pid", min_damping=floor, **FAST), PLANT)
    value, grad = prob.floor(prob.x0 + 6.0)
    assert value == pytest.approx(math.exp((floor + 1.0) / floor)) and not np.any(grad)
    value, grad = prob.floor(prob.x0)  # the start: measured, below 1 (its damping 0.742 > 0.5)
    assert value < 1 and np.any(grad)


def test_a_floor_on_a_plant_whose_stroke_the_ramp_does_not_fit_is_bad_input(tmp_path, capsys):
    short = tmp_path / "short.toml"
    text = (Path(__file__).parent / "data" / "small_eha.toml").read_text()
    short.write_text(re.sub(r"(?m)^stroke\s*=.*$", "stroke = 0.004", text))
    out = tmp_path / "g.json"
    assert main(["tune", "--controller", "pid", "--plant", str(short), "--cases", "1", "--min-damping", "0.5",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and "min_damping = 0.5" in err and "stroke" in err
    assert not out.exists()


def test_the_floors_gradient_in_the_decision_variables_is_its_own_change():
    """The chain rule from the gains to the tuner's decision variables (log10 gains and the
    adaptation gains' common log10 scale) against central differences of the floor's damping
    in x, the ramp re-run at each point: tolerance 1e-3 of the largest entry."""
    prob = build_problem(TuningConfig(controller="vdc", min_damping=0.5, tune_adaptation=True, **FAST), PLANT)
    x0 = prob.x0
    zeta, grad = prob.floor.damping(x0)
    assert zeta is not None and grad.shape == x0.shape
    h = 1e-5
    fd = np.array([(prob.floor.damping(x0 + h * e)[0] - prob.floor.damping(x0 - h * e)[0]) / (2 * h)
                   for e in np.eye(len(x0))])
    assert np.max(np.abs(grad)) > 0.05
    np.testing.assert_allclose(grad, fd, atol=1e-3 * np.max(np.abs(fd)))

"""The VDC's rate shares sigma_<subsystem> (eha_design.numeric.vdc_step._required_rate): the
share of each command filter's rate beyond the flat trajectory's that its subsystem's law takes."""

import dataclasses

import numpy as np
import pytest

from eha_design import builtin_plant
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.gains import GainsError, build_options, load_gains
from eha_design.errors import CaseError
from eha_design.sim.cases import get_case
from eha_design.sim.metrics import compute_metrics
from eha_design.sim.simulation import simulate_closed_loop

PLANT = builtin_plant()
SHARES = ("sigma_cylinder", "sigma_motor_torque", "sigma_motor_electrical")


def _with(gains, **values):
    return dataclasses.replace(gains, values={**gains.values, **values})


def _run(ctrl, gains, case, seed=0):
    tr = simulate_closed_loop(ctrl, PLANT, case, gains.vector(ctrl.gain_names), sensors="typical", seed=seed)
    return tr, compute_metrics(tr, case, "vdc", PLANT)


def test_every_share_at_one_is_the_loop_without_shares():
    """Shares at 1 give the values of the step built without them (``rate_shares=False``, the graph
    the gains before them were tuned through) to the bit: ``1 * rate + 0 * flat`` is ``rate``."""
    g = _with(shipped_gains("vdc", PLANT), **{n: 1.0 for n in SHARES})
    case = get_case(2)
    with_shares = get_controller("vdc", sensors="typical", **build_options(g))
    without = get_controller("vdc", sensors="typical", **build_options(g), rate_shares=False)
    a, _ = _run(with_shares, g, case)
    b, _ = _run(without, g, case)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)


def test_a_share_below_one_takes_less_of_the_cylinders_filtered_rate():
    """The shipped gains on Case 3 (a fast load), typical sensors: the cylinder's share at 1 against
    the shipped 0.6. Measured (noise seed 0): 12.24 um at 55.7 A RMS against 11.06 um at 42.2 A; the
    current is what the share saves (the C_h-weighted rate of the load and of the errors)."""
    g = shipped_gains("vdc", PLANT)
    assert g.values["sigma_cylinder"] == 0.6
    ctrl = get_controller("vdc", sensors="typical", **build_options(g))
    case = get_case(3)
    _, full = _run(ctrl, _with(g, sigma_cylinder=1.0), case)
    _, shared = _run(ctrl, g, case)
    assert full.status == shared.status == "ok"
    assert shared.i_rms_A < 0.9 * full.i_rms_A, (shared.i_rms_A, full.i_rms_A)
    assert shared.rms_error_m < full.rms_error_m, (shared.rms_error_m, full.rms_error_m)


def test_exact_rates_take_no_share():
    """In exact mode the required values' rates are exact (no filter): the shares do not enter."""
    g = shipped_gains("vdc", PLANT)
    ctrl = get_controller("vdc", sensors="ideal", derivatives="exact")
    case = get_case(1).truncated(0.05)
    a = simulate_closed_loop(ctrl, PLANT, case, _with(g, sigma_cylinder=1.0).vector(ctrl.gain_names))
    b = simulate_closed_loop(ctrl, PLANT, case, _with(g, sigma_cylinder=0.3).vector(ctrl.gain_names))
    assert np.array_equal(a.x, b.x)


@pytest.mark.parametrize("value", [1.5, -0.1])
def test_a_share_outside_zero_one_is_refused(tmp_path, value):
    g = shipped_gains("vdc", PLANT)
    f = _with(g, sigma_motor_torque=1.0).write(tmp_path / "g.json")
    text = f.read_text().replace('"sigma_motor_torque": 1.0', f'"sigma_motor_torque": {value}')
    f.write_text(text)
    with pytest.raises(GainsError, match=r"g\.json: gains\.sigma_motor_torque = .* must be in \[0, 1\]"):
        load_gains(f)


def test_the_tuner_keeps_shares_within_one_and_unscaled():
    """``tune_shares``: the shares are decision variables whose log10 stays <= 0 (a share <= 1),
    and the scaled starts (x0.5, x2, ...) scale the loop's gains, not the shares."""
    from eha_design.tuning.tuner import TuningConfig, _shares, _tune_command, build_problem

    cfg = TuningConfig(controller="vdc", cases=(1,), tune_shares=True, max_iter=1)
    prob = build_problem(cfg, PLANT)
    mask = _shares("vdc", prob.names)
    assert [n for n, m in zip(prob.names, mask) if m] == list(SHARES)
    assert np.all(prob.ubx[mask] == 0.0) and np.all(prob.ubx[~mask] > prob.x0[~mask])
    assert np.allclose(10 ** prob.x0[mask], [0.6, 1.0, 1.0])  # the starting-gain rule's
    assert " --tune-shares" in _tune_command(cfg, PLANT)
    with pytest.raises(CaseError, match="tune_shares needs derivatives = 'filter'"):
        TuningConfig(controller="vdc", derivatives="exact", tune_shares=True)
    assert " --tune-shares" not in _tune_command(dataclasses.replace(cfg, tune_shares=False), PLANT)

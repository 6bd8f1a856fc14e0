"""The scheduled LQG reference (eha_design.analysis.scheduled): its table against the LQ's, the
band where the piston mode grows, and what it reaches on a reversal of Case 1 beside the LQ."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from eha_design.analysis import causal, scheduled
from eha_design.cli import main
from eha_design.controllers.pid import V_OP
from eha_design.controllers.estimator import OBSERVED_LOG
from eha_design.errors import CaseError
from eha_design.plant.params import PlantParams, builtin_plant
from eha_design.sim.cases import get_case

TS = 1e-4
SMALL = Path(__file__).parent / "data" / "small_eha.toml"


def test_its_gain_at_the_lqs_speed_without_the_increment_weight_is_the_lq_gain():
    # Two constructions of one design: the table's solver at V_OP with no increment weight,
    # and causal.lq_design.
    plant = builtin_plant()
    for rho, q_v in ((30.0, 0.0), (1600.0, 0.1)):
        K, radius, _ = scheduled.lq_at_speed(plant, TS, rho, q_v, V_OP, r_du=0.0)
        d = causal.lq_design(plant, TS, rho, q_v)
        np.testing.assert_allclose(K[:7], d.K, rtol=1e-9)
        assert K[7] == 0.0 and radius == pytest.approx(d.spectral_radius, rel=1e-12)


def test_the_table_holds_the_band_where_the_mode_grows():
    plant = builtin_plant()
    # On the falling branch (4 mm/s on li2018, where `piston-mode` finds the fastest growth) the
    # sampled plant has an eigenvalue outside the unit circle; at the LQ's 0.1 m/s none is.
    assert scheduled.lq_at_speed(plant, TS, 1600.0, 0.1, 4e-3)[2] > 1.01
    assert scheduled.lq_at_speed(plant, TS, 1600.0, 0.1, V_OP)[2] <= 1.0 + 1e-12
    d = scheduled.scheduled_design(plant, TS, 1600.0, 0.1)
    assert d.open_radius > 1.01 and d.spectral_radius < 1.0
    assert d.table.shape == (len(scheduled.speed_grid(plant)), 8) and np.all(np.isfinite(d.table))
    assert np.all(np.diff(d.speeds) > 0) and d.speeds[0] == -d.speeds[-1]
    # the grid spans the band where the mode grows, on a plant of other friction too
    for p in (plant, PlantParams.from_toml(SMALL)):
        band = np.array([v for v in np.linspace(0, 0.05, 501) if scheduled.lq_at_speed(p, TS, 1600.0, 0.1, v)[2] > 1])
        grid = scheduled.speed_grid(p)
        assert band.size and np.sum((grid >= band.min()) & (grid <= band.max())) >= 5


def test_it_holds_the_burst_after_a_reversal_that_the_lq_does_not():
    # Case 1's first 0.8 s hold two reversals in its window (0.25 s, 0.75 s). Typical sensors,
    # the same weights. Measured: the scheduled LQG 0.17 um, the LQ 2.77 um.
    plant = builtin_plant()
    case = get_case(1).truncated(0.8)
    lq = causal.causal_reference(plant, case, (1600.0,), (0.1,), sensors="typical", seed=0)
    # (the scheduled share alone: on this short window its run is rated chattering, 16.9 V above
    # 250 Hz, so the sweep's best rated ok would be the unscheduled one's)
    lqg = scheduled.scheduled_reference(plant, case, (1600.0,), (0.1,), sensors="typical", seed=0,
                                        blends=(scheduled.BLEND,))
    assert lq.best.rms_m > 2e-6
    assert lqg.best.rms_m < 1e-6
    # its filter estimates the velocity it is not given
    tr = lqg.trajectory
    w = case.window
    v_err = tr.extra[OBSERVED_LOG][w] - tr.x[w, 1]
    assert np.sqrt(np.mean(v_err ** 2)) < 0.1 * np.sqrt(np.mean(tr.x[w, 1] ** 2))


def test_it_says_when_its_feedforward_is_not_feasible():
    plant = builtin_plant()
    u1, i1 = scheduled.feedforward_peaks(plant, get_case(1))
    assert u1 < plant.u_max and i1 < plant.i_max and scheduled.infeasible_feedforward(plant, get_case(1)) == ""
    u4, _ = scheduled.feedforward_peaks(plant, get_case(4))
    assert u4 > plant.u_max
    assert f"{u4:.0f} V against the {plant.u_max:g} V bus" in scheduled.infeasible_feedforward(plant, get_case(4))


def test_not_with_the_mpc(tmp_path, capsys):
    with pytest.raises(CaseError, match="scheduled"):
        causal.causal_reference(builtin_plant(), get_case(1).truncated(0.05), (30.0,), (0.1,), horizon=5,
                                designer=scheduled.scheduled_design, controller_of=scheduled.scheduled_controller)
    out = tmp_path / "o"
    rc = main(["causal", "--case", "1", "--duration", "0.05", "--schedule", "--horizon", "5", "--out", str(out)])
    err = capsys.readouterr().err
    assert rc == 2 and "--schedule" in err and len(err.strip().splitlines()) == 1 and not out.exists()


def test_the_sweep_over_the_share_picks_what_the_case_needs():
    # Case 2's step decelerates through the growing band for ~100 ms (0.35-0.45 s): holding the
    # mode that long chatters, and the unscheduled share wins. Measured on this piece: blend 0
    # 0.32 um rated ok, blend 0.5 chattering.
    plant = builtin_plant()
    case = get_case(2).truncated(0.5)
    ref = scheduled.scheduled_reference(plant, case, (409600.0,), (0.1,), sensors="typical", seed=0)
    assert [r.variant for r in ref.runs] == ["blend 0", "blend 0.5"]
    held, free = ref.runs[1], ref.runs[0]
    assert free.status == "ok" and held.status != "ok"
    assert ref.deployable and ref.best == free and ref.best.rms_m < held.rms_m
    # the one share asked for is the only one run
    one = scheduled.scheduled_reference(plant, case, (409600.0,), (0.1,), sensors="typical", seed=0, blends=(0.5,))
    assert len(one.runs) == 1 and one.runs[0] == held
    with pytest.raises(CaseError, match="blend"):
        scheduled.scheduled_design(plant, TS, 400.0, 0.1, blend=1.5)

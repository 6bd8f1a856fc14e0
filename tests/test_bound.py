"""The preview optimal-control bound (eha_design.analysis.bound) on a short piece of Case 3."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from eha_design.analysis.bound import tracking_bound
from eha_design.sim.cases import get_case
from eha_design.cli import main
from eha_design.controllers import get_controller, shipped_gains
from eha_design.errors import CaseError
from eha_design.plant.params import builtin_plant
from eha_design.sim.simulation import simulate_closed_loop

# 40 ms of Case 3 (the random load from t = 0), the window over its last 20 ms.
DURATION, WINDOW = 0.04, 0.02


def _case():
    return dataclasses.replace(get_case(3).truncated(DURATION), window_start=WINDOW)


def _start(plant, case):
    ctrl = get_controller("vdc", derivatives="filter")
    return simulate_closed_loop(ctrl, plant, case, shipped_gains("vdc", plant).vector(ctrl.gain_names))


@pytest.fixture(scope="module")
def bound():
    plant, case = builtin_plant(), _case()
    return plant, case, tracking_bound(plant, case, _start(plant, case))


def test_bound_converges_below_its_start_within_the_limits(bound):
    plant, case, b = bound
    assert b.status == "optimal", b.message
    # The start is feasible for the optimiser (a run on the same plant), so a local
    # optimum from it cannot be worse.
    assert b.rms_m < b.guess_rms_m
    tr = b.trajectory
    assert np.max(np.abs(tr.u)) <= plant.u_max
    assert np.max(np.abs(tr.x[:, 4])) <= plant.i_max * (1 + 1e-6)
    assert np.max(np.abs(tr.x[:, 2])) <= plant.P_max
    # The window RMS is that of the replay, from WINDOW on.
    k0 = int(round(WINDOW / case.Ts))
    assert b.rms_m == pytest.approx(np.sqrt(np.mean((tr.x[k0:, 0] - tr.x_ref[k0:]) ** 2)), rel=1e-12)


def test_replay_through_the_exact_plant_matches_the_optimiser(bound):
    # The optimiser's plant takes the armature voltage; the replay applies the command
    # DZ^-1(u_a) through saturation and dead zone. They agree only if the inverse is exact.
    _, _, b = bound
    assert b.replay_deviation_m < 1e-9
    assert np.all(np.isfinite(b.trajectory.x))


def test_a_lower_bus_voltage_cannot_track_better(bound):
    plant, case, b = bound
    low = plant.replace(u_max=120.0)
    b_low = tracking_bound(low, case, _start(low, case))
    assert b_low.status == "optimal", b_low.message
    assert np.max(np.abs(b_low.trajectory.u)) <= 120.0
    assert b_low.rms_m > b.rms_m


def test_bad_inputs_are_reported():
    plant, case = builtin_plant(), _case()
    start = _start(plant, case)
    with pytest.raises(CaseError, match="samples"):
        tracking_bound(plant, case.truncated(0.03), start)
    with pytest.raises(CaseError, match="max_iter"):
        tracking_bound(plant, case, start, max_iter=0)


def test_cli_window_after_the_end_exits_2(capsys, tmp_path):
    out = tmp_path / "b"
    assert main(["bound", "--case", "3", "--duration", "0.1", "--window-start", "0.1",
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("eha-design: error:") and "window" in err and "\n" not in err
    assert not out.exists()


def test_cli_writes_its_files(capsys, tmp_path):
    out = tmp_path / "b"
    rc = main(["bound", "--case", "3", "--duration", str(DURATION), "--window-start", str(WINDOW),
               "--derivatives", "filter", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 0
    assert "preview optimum" in text
    assert sorted(p.name for p in out.iterdir()) == ["bound.json", "error.png", "trajectory.csv",
                                                     "voltage_current.png"]

"""The model observer (eha_design.controllers.model_observer): its gain's design, how gains files
carry it, and what it changes on a reversal of Case 1 under the typical sensors."""

from __future__ import annotations

import dataclasses
import json

import numpy as np
import pytest

from eha_design.cli import main
from eha_design.controllers import get_controller, starting_gains
from eha_design.controllers.base import MEASUREMENT_NAMES
from eha_design.controllers.estimator import OBSERVED_LOG
from eha_design.controllers.gains import GainSet, load_gains, needs_observer_gain as needs_gain
from eha_design.controllers.model_observer import (OBSERVER_GAIN_NAMES, READING_FLOOR, STATE_SCALE,
                                                   observer_gain, reading_variances)
from eha_design.controllers.sensors import load_sensors
from eha_design.errors import ControllerError, GainsError
from eha_design.plant.params import builtin_plant
from eha_design.sim.cases import get_case
from eha_design.sim.metrics import compute_metrics
from eha_design.sim.simulation import simulate_closed_loop

TS = 1e-4


def _matrix(gain: dict) -> np.ndarray:
    return np.array([gain[n] for n in OBSERVER_GAIN_NAMES]).reshape(len(MEASUREMENT_NAMES), -1)


def test_its_gain_weighs_the_readings_by_their_noise_and_leaves_the_unmeasured_out():
    plant = builtin_plant()
    typical, ideal = load_sensors("typical"), load_sensors("ideal")
    L = _matrix(observer_gain(plant, typical, TS))
    assert np.all(np.isfinite(L))
    # typical does not measure the velocity: its column is 0, every measured one is not
    assert np.all(L[:, MEASUREMENT_NAMES.index("v_e")] == 0)
    for k, name in enumerate(MEASUREMENT_NAMES):
        if name != "v_e":
            assert np.any(L[:, k] != 0), name
    # an exact reading is taken as it is: each estimate's own entry is ~1 under ideal sensors
    Li = _matrix(observer_gain(plant, ideal, TS))
    np.testing.assert_allclose(np.diag(Li), 1.0, atol=1e-3)
    # a noisier encoder is trusted less
    noisy = dataclasses.replace(typical, signals={**typical.signals, "x_e": dataclasses.replace(
        typical.signals["x_e"], noise=1e-5)})
    assert _matrix(observer_gain(plant, noisy, TS))[0, 0] < L[0, 0]
    # the variances are the profile's, with the floor where a reading is exact
    idx, var = reading_variances(typical, READING_FLOOR)
    assert idx == [0, 2, 3, 4, 5]
    assert var[1] == pytest.approx(3e4 ** 2 + 2.5e3 ** 2 / 12)
    assert len(STATE_SCALE) == len(MEASUREMENT_NAMES)


def test_it_refuses_sensors_that_give_it_nothing_and_an_unknown_observer():
    plant = builtin_plant()
    typical = load_sensors("typical")
    blind = dataclasses.replace(typical, signals={n: dataclasses.replace(s, measured=False)
                                                  for n, s in typical.signals.items()})
    with pytest.raises(ControllerError, match="at least one measured signal"):
        observer_gain(plant, blind, TS)
    with pytest.raises(ControllerError, match="observer = 'kalman' is not one of: model"):
        get_controller("vdc", sensors="typical", observer="kalman")
    with pytest.raises(ControllerError, match="has no option 'colour'"):
        get_controller("pid", sensors="typical", observer="model", colour=1)


def test_a_gains_file_carries_the_gain_only_when_it_has_one(tmp_path):
    plant = builtin_plant()
    start = starting_gains("vdc", plant)
    assert needs_gain(start.values)
    text = json.loads(start.to_json())
    assert not any(k.startswith("L_") for k in text["gains"])  # no file lists 36 zeros
    designed = start.replace(**observer_gain(plant, load_sensors("typical"), TS))
    assert not needs_gain(designed.values)
    back = load_gains(designed.write(tmp_path / "g.json"))
    assert back == designed and all(back.values[n] == designed.values[n] for n in OBSERVER_GAIN_NAMES)
    # an L entry of a mistyped name is refused like any unknown gain, naming it
    with pytest.raises(GainsError, match="gains.L_x_e_q_e is not a gain"):
        GainSet("vdc", {**start.values, "L_x_e_q_e": 1.0})


def test_on_a_reversal_it_holds_the_piston_mode_that_the_readings_do_not():
    # Case 1's first 0.8 s (two reversals in the window), typical sensors, the same gains: the
    # starting rule's, exact derivatives. Measured (2026-12-18): reading the sensors (with the
    # velocity observer) 29.4 um, rated chattering at 161 V RMS increments; reading the model
    # observer 0.081 um, rated ok at 3.6 V, its velocity estimate 0.26 % RMS off.
    plant = builtin_plant()
    case = get_case(1).truncated(0.8)
    start = starting_gains("vdc", plant)
    runs = {}
    for observer in (None, "model"):
        ctrl = get_controller("vdc", sensors="typical", derivatives="exact",
                              **({"observer": observer} if observer else {}))
        g = start.replace(**observer_gain(plant, ctrl.sensors, ctrl.Ts)) if observer else start
        tr = simulate_closed_loop(ctrl, plant, case, np.asarray(g.vector(ctrl.gain_names)), seed=0)
        runs[observer] = (tr, compute_metrics(tr, case, "vdc", plant))
    (tr, m), (_, m0) = runs["model"], runs[None]
    assert m.status == "ok" and m.rms_error_m < 0.2e-6 and m.du_rms_V < 5.0
    assert m0.status != "ok" and m0.rms_error_m > 10 * m.rms_error_m
    w = tr.t >= case.window_start
    err = tr.extra[OBSERVED_LOG][w] - tr.x[w, 1]
    assert np.sqrt(np.mean(err ** 2)) < 0.01 * np.sqrt(np.mean(tr.x[w, 1] ** 2))
    assert tr.c0 is not None and len(tr.c0) == len(ctrl.state_names)


def test_the_command_line_takes_it_and_refuses_it_without_a_case(capsys):
    assert main(["simulate", "--observer", "model"]) == 2
    assert "--observer needs --case N" in capsys.readouterr().err


def test_a_gains_file_that_names_the_observer_runs_with_it():
    # tests/data/vdc_model_observer_hand.json says options.observer = "model" and carries no gain:
    # the command line's controller reads the observer, its gain designed for the run's sensors.
    from pathlib import Path

    from eha_design.cli.common import controller_and_gains

    path = Path(__file__).parent / "data" / "vdc_model_observer_hand.json"
    plant = builtin_plant()
    ctrl, gains, options = controller_and_gains("vdc", path, plant, None, load_sensors("typical"))
    assert options == {"derivatives": "exact", "observer": "model"} and ctrl.options["observer"] == "model"
    assert set(OBSERVER_GAIN_NAMES) <= set(ctrl.gain_names) and not needs_gain(gains.values)
    assert gains.values == {**load_gains(path).values, **observer_gain(plant, load_sensors("typical"), TS)}


def test_the_export_carries_the_observer_and_replays_it(tmp_path):
    # A gains file that names the observer exports the controller with it (its states, its
    # designed gain), and the generated Python replays the recorded loops.
    from pathlib import Path

    from eha_design.export import ExportSpec, export

    path = Path(__file__).parent / "data" / "vdc_model_observer_hand.json"
    res = export(ExportSpec(load_gains(path), builtin_plant(), "python", cases=(1,), duration=0.05),
                 tmp_path / "py", check=True)
    assert res.status == "ok", res.message
    interface = json.loads((tmp_path / "py" / "eha_vdc_interface.json").read_text())
    text = json.dumps(interface)
    assert "obs_x_e" in text and "L_x_e_x_e" in text
    assert res.check.passed and res.check.max_dev_u <= 1e-9


def test_a_gains_file_naming_an_unknown_observer_is_refused_with_its_name(tmp_path, capsys):
    from pathlib import Path

    text = json.loads((Path(__file__).parent / "data" / "vdc_model_observer_hand.json").read_text())
    text["options"]["observer"] = "kalman"
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps(text))
    with pytest.raises(GainsError, match=r"bad.json: options.observer = 'kalman' must be one of model"):
        load_gains(bad)
    assert main(["simulate", "--case", "1", "--controller", "vdc", "--gains", str(bad), "--out",
                 str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "options.observer = 'kalman'" in err[0] and not (tmp_path / "o").exists()

"""Misuse of the public Python API: each raises one of the package's own exceptions (a
ValueError, so callers can catch it) at the entry point, before any work, with one line that
names the argument and the value; not an AttributeError / TypeError / IndexError from deep
inside CasADi, NumPy or pathlib."""

import pytest

from eha_design.errors import (CaseError, ControllerError, EHAInputError, GainsError, OutputError,
                               ParameterError)
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.sensors import SensorError
from eha_design.plant.params import builtin_plant
from eha_design.sim.cases import get_case

PLANT = builtin_plant()


def _raises(exc_type, call, *words):
    """``call()`` raises ``exc_type`` (one of the package's, a ValueError), in one line naming ``words``."""
    with pytest.raises(exc_type) as info:
        call()
    err = info.value
    assert type(err) is exc_type, repr(err)
    assert isinstance(err, EHAInputError) and isinstance(err, (ValueError, TypeError))
    msg = str(err)
    assert "\n" not in msg, msg
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


@pytest.fixture(scope="module")
def pid():
    return get_controller("pid"), shipped_gains("pid")


# --- 1. TuningConfig.cases -------------------------------------------------------------------
@pytest.mark.parametrize("cases, shown", [((1.5,), "1.5"), ("1", "'1'"), ("12", "'12'"), ((True,), "True"),
                                          (("1",), "'1'"), (3, "3"), ((1, None), "None"), ((9,), "9")])
def test_tuning_config_cases(cases, shown):
    from eha_design.tuning.tuner import TuningConfig

    _raises(CaseError, lambda: TuningConfig(cases=cases), "cases", shown)


def test_tuning_config_cases_valid_unchanged():
    import numpy as np

    from eha_design.tuning.tuner import TuningConfig

    assert TuningConfig(cases=(1, 3)).cases == (1, 3)
    assert TuningConfig(cases=[2]).cases == (2,)
    assert TuningConfig(cases=np.array([4, 5])).cases == (4, 5)
    assert TuningConfig(controller="pid").cases == (1, 2, 3, 4)
    assert all(type(c) is int for c in TuningConfig(cases=np.array([4, 5])).cases)


# --- 2. simulate_closed_loop, simulate_open_loop -----------------------------------------
def test_simulate_closed_loop_case_not_a_case(pid):
    from eha_design.sim.simulation import simulate_closed_loop

    ctrl, gains = pid
    _raises(CaseError, lambda: simulate_closed_loop(ctrl, PLANT, 1, gains), "simulate_closed_loop", "case = 1",
            "get_case")


@pytest.mark.parametrize("plant", [None, "li2018", 1])
def test_simulate_closed_loop_plant_not_a_plant(pid, plant):
    from eha_design.sim.simulation import simulate_closed_loop

    ctrl, gains = pid
    _raises(ParameterError, lambda: simulate_closed_loop(ctrl, plant, get_case(1), gains),
            "simulate_closed_loop", f"plant_true = {plant!r}", "PlantParams")


@pytest.mark.parametrize("plant", ["li2018", 1])
def test_simulate_closed_loop_nominal_not_a_plant(pid, plant):
    from eha_design.sim.simulation import simulate_closed_loop

    ctrl, gains = pid
    _raises(ParameterError, lambda: simulate_closed_loop(ctrl, PLANT, get_case(1), gains, plant_nominal=plant),
            "simulate_closed_loop", f"plant_nominal = {plant!r}", "PlantParams")


@pytest.mark.parametrize("controller", ["pid", None, 3])
def test_simulate_closed_loop_controller_not_a_controller(pid, controller):
    from eha_design.sim.simulation import simulate_closed_loop

    _, gains = pid
    _raises(ControllerError, lambda: simulate_closed_loop(controller, PLANT, get_case(1), gains),
            "simulate_closed_loop", f"controller = {controller!r}", "SampledController")


@pytest.mark.parametrize("plant", [None, "li2018"])
def test_simulate_open_loop_plant_not_a_plant(plant):
    from eha_design.sim.simulation import simulate_open_loop

    _raises(ParameterError, lambda: simulate_open_loop(plant, 10.0, 0.01), "simulate_open_loop",
            f"plant = {plant!r}", "PlantParams")


@pytest.mark.parametrize("voltage", ["10", None])
def test_simulate_open_loop_voltage_not_a_number(voltage):
    from eha_design.sim.simulation import simulate_open_loop

    _raises(CaseError, lambda: simulate_open_loop(PLANT, voltage, 0.01), "voltage", repr(voltage))


@pytest.mark.parametrize("duration", ["0.1", None])
def test_simulate_open_loop_duration_not_a_number(duration):
    from eha_design.sim.simulation import simulate_open_loop

    _raises(CaseError, lambda: simulate_open_loop(PLANT, 10.0, duration), "duration", repr(duration))


def test_simulate_open_loop_x0_wrong_shape():
    from eha_design.sim.simulation import simulate_open_loop

    _raises(CaseError, lambda: simulate_open_loop(PLANT, 10.0, 0.01, x0=[0.0, 0.0]), "x0", "[0.0, 0.0]")


# --- 3. tune ---------------------------------------------------------------------------------
@pytest.mark.parametrize("plant", [None, "li2018"])
def test_tune_plant_not_a_plant(plant):
    from eha_design.tuning.tuner import TuningConfig, tune

    _raises(ParameterError, lambda: tune(TuningConfig(controller="pid", cases=(1,), max_iter=1), plant),
            "tune", f"plant = {plant!r}", "PlantParams")


def test_tune_config_and_start_checked():
    from eha_design.tuning.tuner import TuningConfig, tune

    _raises(CaseError, lambda: tune("pid", PLANT), "tune", "config = 'pid'", "TuningConfig")
    _raises(GainsError, lambda: tune(TuningConfig(controller="pid", cases=(1,), max_iter=1), PLANT, start="pid.json"),
            "tune", "start = 'pid.json'", "GainSet")


# --- 4. shipped_gains, get_controller ---------------------------------------------------------
@pytest.mark.parametrize("plant", ["li2018", 5])
def test_shipped_gains_plant_not_a_plant(plant):
    _raises(ParameterError, lambda: shipped_gains("vdc", plant), "shipped_gains", f"plant = {plant!r}",
            "PlantParams")


@pytest.mark.parametrize("sensors", [5, 1.5, ["typical"]])
def test_get_controller_sensors_not_a_profile(sensors):
    _raises(SensorError, lambda: get_controller("pid", sensors=sensors), "get_controller",
            f"sensors = {sensors!r}")
    _raises(SensorError, lambda: get_controller("pid", sensors=sensors, observer="model"), "get_controller",
            f"sensors = {sensors!r}")


def test_get_controller_sensors_valid_unchanged(tmp_path):
    from pathlib import Path

    from eha_design.controllers.sensors import load_sensors

    assert get_controller("pid", sensors="ideal").sensors.name == "ideal"
    assert get_controller("pid", sensors=load_sensors("typical")).sensors.name == "typical"
    import eha_design

    shipped = Path(eha_design.__file__).parent / "data" / "sensors_typical.toml"
    assert get_controller("pid", sensors=shipped).sensors.name == "sensors_typical"


# --- 5. closed_loop_modes ---------------------------------------------------------------------
@pytest.mark.parametrize("plant", [None, "li2018"])
def test_closed_loop_modes_plant_not_a_plant(pid, plant):
    from eha_design.analysis.modes import closed_loop_modes

    ctrl, gains = pid
    _raises(ParameterError, lambda: closed_loop_modes(ctrl, gains, plant), "closed_loop_modes",
            f"plant = {plant!r}", "PlantParams")


def test_damping_sensitivity_checks_its_arguments_as_closed_loop_modes_does(pid):
    from eha_design.analysis.modes import damping_sensitivity

    ctrl, gains = pid
    _raises(ParameterError, lambda: damping_sensitivity(ctrl, gains, None), "damping_sensitivity",
            "plant = None", "PlantParams")


def test_closed_loop_modes_controller_and_profile_checked(pid):
    from eha_design.analysis.modes import closed_loop_modes

    ctrl, gains = pid
    _raises(ControllerError, lambda: closed_loop_modes("pid", gains, PLANT), "closed_loop_modes",
            "controller = 'pid'", "SampledController")
    _raises(SensorError, lambda: closed_loop_modes(ctrl, gains, PLANT, profile=3), "closed_loop_modes",
            "profile = 3")


# --- 6. GainSet.write -------------------------------------------------------------------------
def test_gainset_write_to_a_folder(tmp_path):
    gains = shipped_gains("pid")
    folder = tmp_path / "somedir"
    folder.mkdir()
    msg = _raises(OutputError, lambda: gains.write(folder), "GainSet.write", str(folder), "folder")
    assert ".tmp" not in msg
    assert list(folder.iterdir()) == []
    _raises(OutputError, lambda: gains.write(str(folder)), "GainSet.write", str(folder))


def test_gainset_write_under_a_file(tmp_path):
    gains = shipped_gains("pid")
    (tmp_path / "f").write_text("x")
    _raises(OutputError, lambda: gains.write(tmp_path / "f" / "g.json"), "GainSet.write", str(tmp_path / "f"))
    _raises(OutputError, lambda: gains.write(5), "GainSet.write", "path = 5")


def test_gainset_write_valid_unchanged(tmp_path):
    from eha_design.controllers.gains import load_gains

    gains = shipped_gains("pid")
    out = gains.write(tmp_path / "new" / "g.json")
    assert out == tmp_path / "new" / "g.json"
    assert load_gains(out) == gains or load_gains(out).values == gains.values
    assert sorted(p.name for p in (tmp_path / "new").iterdir()) == ["g.json"]


# --- 7. loop_analysis ------------------------------------------------------------------------
@pytest.mark.parametrize("n", [0, 1, -5, 2.5, "800", True])
def test_loop_analysis_n_points(n):
    from eha_design.analysis.interop import loop_analysis

    _raises(CaseError, lambda: loop_analysis("pid", n_points=n), "loop_analysis", f"n_points = {n!r}")


def test_loop_analysis_plant_not_a_plant():
    from eha_design.analysis.interop import loop_analysis

    _raises(ParameterError, lambda: loop_analysis("pid", "li2018"), "loop_analysis", "plant = 'li2018'", "PlantParams")


def test_tuning_config_cases_not_a_sequence():
    from eha_design.tuning.tuner import TuningConfig

    _raises(CaseError, lambda: TuningConfig(cases={1: 2}), "cases = {1: 2}")
    _raises(CaseError, lambda: TuningConfig(cases=b"1"), "cases = b'1'")
    import numpy as np

    _raises(CaseError, lambda: TuningConfig(cases=np.array(3)), "cases = array(3)")
    assert TuningConfig(cases=(c for c in (2, 1))).cases == (2, 1)

"""The stability proof's stated premise, checked where gains meet a plant: every true value of
the VDC's uncertain parameters lies within the gains' projection bounds
(:func:`eha_design.controllers.vdc.outside_bounds`). ``simulate``, ``tune``, ``montecarlo``
and the report say when it does not."""

import json
from pathlib import Path

import pytest

from eha_design.cli import main
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.sensors import load_sensors
from eha_design.controllers.vdc import outside_bounds, true_parameter_values
from eha_design.plant.params import PlantParams, builtin_plant
from eha_design.sim import montecarlo as mc
from eha_design.sim.cases import get_case
from eha_design.tuning.tuner import TuningConfig, start_bounds_warnings

SMALL = Path(__file__).parent / "data" / "small_eha.toml"


@pytest.fixture(scope="module")
def li():
    plant = builtin_plant()
    return plant, shipped_gains("vdc", plant)


def test_the_shipped_bounds_bracket_li2018_and_its_uncertain_plant(li):
    plant, gains = li
    assert outside_bounds(gains, plant) == []
    assert outside_bounds(gains, get_case(5).true_plant(plant)) == []


def test_gains_made_for_another_plant_are_named_parameter_by_parameter(li):
    _, gains = li
    small = PlantParams.from_toml(SMALL)
    items = outside_bounds(gains, small)
    named = {n for n, *_ in items}
    # small_eha's piston area is 1.2e-3 m^2, its mass 8 kg: far below li2018's [6e-3, 8e-3] and [10, 100]
    assert ("A_e", small.A_e, gains.values["a_A_e"], gains.values["b_A_e"]) in items
    assert "m_e" in named and small.m_e < gains.values["a_m_e"]
    for key, v in true_parameter_values(small).items():
        n = key[:-len("_hat")]
        inside = gains.values[f"a_{n}"] <= v <= gains.values[f"b_{n}"]
        assert inside == (n not in named), n
    # the gains the starting-gain rule makes for that plant bracket it (a mapping works too)
    own = shipped_gains("vdc", small)
    assert outside_bounds(dict(own.values), small) == []


def test_one_bound_moved_past_the_true_value_is_the_one_named(li):
    plant, gains = li
    moved = gains.replace(a_m_e=plant.m_e * 1.01)
    assert outside_bounds(moved, plant) == [("m_e", plant.m_e, plant.m_e * 1.01, gains.values["b_m_e"])]
    # a true value on a bound is within it
    assert outside_bounds(gains.replace(a_m_e=plant.m_e), plant) == []


def test_simulate_warns_and_records_the_parameters_outside(li, tmp_path, capsys):
    _, gains = li
    gains.write(tmp_path / "li_vdc.json")
    out = tmp_path / "run"
    assert main(["simulate", "--case", "1", "--duration", "0.05", "--controller", "vdc", "--plant", str(SMALL),
                 "--gains", str(tmp_path / "li_vdc.json"), "--no-figures", "--out", str(out)]) == 0
    err = capsys.readouterr().err
    line = next(ln for ln in err.splitlines() if "projection bounds" in ln)
    assert line.startswith(f"warning: plant {SMALL}: ") and "A_e = 0.0012 outside [0.006, 0.008]" in line
    rec = json.loads((out / "metrics.json").read_text())["outside_projection_bounds"]
    assert {"parameter": "A_e", "true_value": 0.0012, "a": 0.006, "b": 0.008} in rec
    # the shipped gains on their own plant: nothing to say, an empty record
    ok = tmp_path / "ok"
    assert main(["simulate", "--case", "1", "--duration", "0.05", "--controller", "vdc", "--no-figures",
                 "--out", str(ok)]) == 0
    assert "projection bounds" not in capsys.readouterr().err
    assert json.loads((ok / "metrics.json").read_text())["outside_projection_bounds"] == []


def test_tune_warns_before_compiling_for_each_plant_the_cases_run(li):
    plant, gains = li
    small = PlantParams.from_toml(SMALL)
    lines = start_bounds_warnings(TuningConfig(controller="vdc", cases=(1, 5)), small, gains)
    assert len(lines) == 2
    assert lines[0].startswith(f"warning: plant {small.source}: ")
    assert lines[1].startswith(f"warning: plant {small.source} (case 5 true plant): ")
    assert all("without --start" in ln for ln in lines)
    assert len(start_bounds_warnings(TuningConfig(controller="vdc", cases=(1,)), small, gains)) == 1
    assert start_bounds_warnings(TuningConfig(controller="vdc", cases=(1, 5)), plant, gains) == []
    pid = shipped_gains("pid", plant)  # no projection bounds: nothing to check
    assert start_bounds_warnings(TuningConfig(controller="pid", cases=(1,)), small, pid) == []


def test_a_campaign_marks_the_samples_drawn_outside(li):
    plant, gains = li
    ctrl = get_controller("vdc", sensors="typical", derivatives="filter")
    spread = mc.parse_spread({"m_e": {"dist": "uniform", "low": 2.0, "high": 60.0}}, plant)
    c = mc.Campaign(get_case(1).truncated(0.01), "vdc", dict(zip(ctrl.gain_names, gains.vector(ctrl.gain_names))),
                    load_sensors("typical"), plant, spread, 6, seed=2, chunk=6, options={"derivatives": "filter"},
                    jit=False)
    rows = mc._chunk_rows(c, 0)
    a = gains.values["a_m_e"]
    marks = [r[mc.BOUNDS_COLUMN] for r in rows]
    assert marks == ["m_e" if r["m_e"] < a else "" for r in rows]
    assert "m_e" in marks and "" in marks  # this seed draws both kinds
    assert mc.BOUNDS_COLUMN in mc.columns(c, rows)
    summary = mc.summarise(c, rows)
    assert summary["outside_projection_bounds"]["count"] == marks.count("m_e")


def test_export_warns_before_it_writes_a_controller_for_another_plant(li, tmp_path, capsys):
    _, gains = li
    gains.write(tmp_path / "li_vdc.json")
    assert main(["export", "--gains", str(tmp_path / "li_vdc.json"), "--plant", str(SMALL), "--target", "python",
                 "--cases", "1", "--duration", "0.01", "--out", str(tmp_path / "ex")]) == 0
    err = capsys.readouterr().err
    assert f"warning: plant {SMALL}: " in err and "eha-design tune --plant" in err
    assert main(["export", "--gains", str(tmp_path / "li_vdc.json"), "--target", "python",
                 "--cases", "1", "--duration", "0.01", "--out", str(tmp_path / "ex_li")]) == 0
    assert "projection bounds" not in capsys.readouterr().err


def test_the_parameters_taken_as_exact_are_the_designs_known_ones_and_the_dead_zone():
    from eha_design.controllers.vdc import DEAD_ZONE_PARAMETERS, differs_from_model, exact_parameters
    from eha_design.vdc.design import load_design

    known = {str(s) for sub in load_design().subsystems for s in sub.known}
    assert known == {"A_e", "alpha", "beta", "V_p", "K_m"}  # design_eha5.toml's `known` lists
    assert set(exact_parameters()) == known | set(DEAD_ZONE_PARAMETERS)
    assert set(exact_parameters(dead_zone=False)) == known
    plant = builtin_plant()
    assert differs_from_model(plant, get_case(5).true_plant(plant), exact_parameters()) == []  # Case 5 moves none
    assert differs_from_model(plant, plant.replace(K_m=plant.K_m * 1.05, m_e=40.0), exact_parameters()) == ["K_m"]


def test_a_campaign_marks_the_samples_that_move_a_parameter_taken_as_exact(li):
    plant, gains = li
    ctrl = get_controller("vdc", sensors="typical", derivatives="filter")
    g = dict(zip(ctrl.gain_names, gains.vector(ctrl.gain_names)))
    spread = mc.parse_spread({"K_m": {"dist": "uniform", "rel": 0.1}}, plant)
    c = mc.Campaign(get_case(1).truncated(0.01), "vdc", g, load_sensors("typical"), plant, spread, 3, seed=0,
                    chunk=3, options={"derivatives": "filter"}, jit=False)
    rows = mc._chunk_rows(c, 0)
    assert [r[mc.EXACT_COLUMN] for r in rows] == ["K_m"] * 3 and all(r[mc.BOUNDS_COLUMN] == "" for r in rows)
    assert mc.summarise(c, rows)["exact_parameters_differ"]["count"] == 3
    # the default spread (the uncertain plant's ranges) moves none of them
    d = mc.Campaign(get_case(1).truncated(0.01), "vdc", g, load_sensors("typical"), plant, mc.default_spread(plant),
                    2, seed=0, chunk=2, options={"derivatives": "filter"}, jit=False)
    assert [r[mc.EXACT_COLUMN] for r in mc._chunk_rows(d, 0)] == ["", ""]


def test_bounds_from_the_starting_gain_rule_that_miss_the_plant_do_not_point_back_to_it(tmp_path, capsys):
    """F_s < F_c makes F_sc negative, which the rule's bounds (li2018's scaled by each nominal
    value) cannot bracket; the warning pointed to that rule as the remedy."""
    from eha_design import builtin_plant

    plant = tmp_path / "fs500.toml"
    plant.write_text(builtin_plant().replace(F_s=500.0).to_toml())
    assert main(["simulate", "--case", "1", "--duration", "0.05", "--controller", "vdc", "--plant", str(plant),
                 "--no-figures", "--out", str(tmp_path / "run")]) == 0
    line = next(ln for ln in capsys.readouterr().err.splitlines() if "projection bounds" in ln)
    assert "F_sc = -500 outside [0, 5000]" in line and "these are the starting-gain rule's" in line
    assert "without --gains" not in line

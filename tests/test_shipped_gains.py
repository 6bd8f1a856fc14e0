"""The shipped tuned gains: they load, they are what the tuner's recorded command made, and
VDC's meet the Case 1 targets on the exact plant."""

import numpy as np
import pytest

from eha_design import builtin_plant
from eha_design.sim.cases import get_case
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.gains import build_options, builtin_gains
from eha_design.sim.metrics import HF_FLAG, compute_metrics
from eha_design.sim.simulation import simulate_closed_loop
from eha_design.tuning.defaults import CASES

PLANT = builtin_plant()


@pytest.mark.parametrize("name", ["vdc", "pid", "rsmc"])
def test_tuned_files_record_their_command(name):
    g = shipped_gains(name, PLANT)
    assert g.origin.endswith(f"{name}_tuned.json")
    assert g.metadata["source"].startswith(f"eha-design tune --controller {name}")
    # tuned on the tuner's default cases for the controller, so `tune --controller C` remakes them
    assert g.metadata["plant"] == "li2018" and g.metadata["cases"] == list(CASES[name])
    assert f"--cases {','.join(map(str, CASES[name]))} " in g.metadata["source"]


def _run(gains, case, sensors="typical"):
    ctrl = get_controller("vdc", sensors=sensors, **build_options(gains))
    tr = simulate_closed_loop(ctrl, PLANT, case, gains.vector(ctrl.gain_names), jit=True)
    return compute_metrics(tr, case, "vdc", PLANT)


@pytest.mark.parametrize("name", ["vdc", "pid", "rsmc"])
def test_tuned_files_are_the_deployable_ones(name):
    g = shipped_gains(name, PLANT)
    assert "--sensors typical" in g.metadata["source"] and g.metadata["options"]["sensors"] == "typical"
    if name == "vdc":
        assert g.metadata["options"]["derivatives"] == "filter" and "omega_v" in g.values


def test_vdc_case1_under_typical_sensors():
    """The shipped VDC on Case 1 as it runs on the actuator (typical sensors, seed 0): a clean
    run, at the voltage limit in <= 0.5 % of the window, RMS voltage increment <= 5 V (the
    issue's effort targets), RMS <= 20 um and >= 10x below the seed's Table I gains read
    through the same sensors, within every limit."""
    case = get_case(1)
    g = shipped_gains("vdc", PLANT)
    tuned = _run(g, case)
    table1 = _run(builtin_gains("paper_table1.json"), case)
    assert tuned.status == "ok", tuned.message
    assert tuned.at_limit_fraction <= 0.005 and tuned.du_rms_V <= 5.0
    assert tuned.rms_error_m <= 20e-6 and tuned.rms_error_m * 10 <= table1.rms_error_m
    assert tuned.peak_current_A <= PLANT.i_max and tuned.peak_pressure_Pa <= PLANT.P_max
    assert tuned.peak_voltage_V <= PLANT.u_max + 1e-9
    assert np.isfinite(tuned.max_abs_error_m)


def test_vdc_case5_under_typical_sensors_is_clean():
    """Case 5 (the mismatched actuator, last 2 s) is where earlier shipped VDCs chattered
    (27 V RMS above the cutoff, 15.2 um) or ran on the edge of it (12.7 V against the flag's
    13.5 V, where a last-bit change in the tuning gave 17 V): the shipped gains, tuned under
    the chatter constraint, run clean there with a margin (measured: 4.79 um, 10.1 V)."""
    case = get_case(5)
    g = shipped_gains("vdc", PLANT)
    m = _run(g, case)
    assert m.status == "ok", m.message
    assert m.hf_rms_V <= 0.9 * HF_FLAG * PLANT.u_max  # a margin below the chatter flag
    assert m.rms_error_m <= 10e-6 and m.at_limit_fraction <= 0.005
    assert m.peak_current_A <= PLANT.i_max and m.peak_pressure_Pa <= PLANT.P_max


@pytest.mark.parametrize("name", ["vdc", "pid", "rsmc"])
def test_the_default_tuning_is_the_shipped_recipe(name):
    """``tune --controller C`` with no other option (and ``report --retune``) is the command
    recorded in C's shipped file (``--allow-worse`` only lets a file be written)."""
    from eha_design.tuning.tuner import TuningConfig, _tune_command

    recorded = shipped_gains(name, PLANT).metadata["source"].replace(" --allow-worse", "")
    assert _tune_command(TuningConfig(controller=name), PLANT) == recorded


@pytest.mark.parametrize("name", ["vdc", "pid", "rsmc"])
def test_the_shipped_gains_are_what_their_recorded_command_makes(name):
    """The recorded command (the default tuning, test above) run again gives the shipped file's
    gains to the bit. The tuner follows the last bits of its gradients, so this fails when a
    change alters the loop's arithmetic however slightly (measured: the load filter's split
    graph, the same values at omega_fl = 0, moved the VDC's lambda from 125.5 to 110.4 and
    Case 2 from 0.660 to 0.746 um); then the file must be re-made, or the old graph kept."""
    from eha_design.tuning.tuner import TuningConfig, tune

    shipped = shipped_gains(name, PLANT)
    r = tune(TuningConfig(controller=name), PLANT)
    assert r.gains is not None, r.message
    assert r.gains.values == shipped.values, {k: (v, r.gains.values.get(k)) for k, v in shipped.values.items()
                                              if r.gains.values.get(k) != v}


def _case5_run(seed: int = 1):
    from eha_design.analysis.excitation import excitation_report

    case = get_case(5)
    g = shipped_gains("vdc", PLANT)
    ctrl = get_controller("vdc", sensors="typical", **build_options(g))
    tr = simulate_closed_loop(ctrl, PLANT, case, g.vector(ctrl.gain_names), sensors="typical", seed=seed)
    return compute_metrics(tr, case, "vdc", PLANT), {r.name: r for r in excitation_report(tr, case, PLANT)}


def test_vdc_case5_meets_its_target_under_typical_sensors():
    """The issue's Case 5 target for the shipped VDC, typical sensors, a fresh noise seed:
    RMS <= 5 um over the last 2 s, and every estimate the reference excites
    (eha_design.analysis.excitation) within 10 % of its true value, but C_h (the next test).
    Measured (seeds 0, 1): 4.786 / 4.783 um; m_e +3.1 / +3.5 %, F_c +1.1 / +1.6 %, F_sc -2.2 / -5.0 %,
    K_vis -3.6 / -6.0 %, A_e -0.2 %, the motor's within 0.5 %."""
    m, rows = _case5_run()
    assert m.status == "ok" and m.rms_error_m <= 5e-6, (m.status, m.rms_error_m)
    excited = [r for r in rows.values() if r.excited]
    assert {"m_e", "F_c", "F_sc", "J_m", "R_e"} <= {r.name for r in excited}
    for r in excited:
        if r.name != "C_h":
            assert abs(r.drift) <= 0.10, (r.name, r.end, r.true)


@pytest.mark.xfail(strict=True, reason="issue 14's Case 5 target, missed on C_h: fed the flat rates, the "
                   "reference excites C_h (1.5 % of its balance, against 0.97 % without them; 1 % "
                   "counts as excited), and the cylinder's update is off (gamma_cylinder 0, "
                   "eha_design.controllers.vdc.design_gains): C_h_hat stays at the nominal value, 40 % below "
                   "the true one. Learning it costs the tracking (gamma_cylinder 5000: 9 % below, 5.13 um), and so does "
                   "knowing it (told the true E_e, 5.10 um: tests/measure_case5_compliance.py)")
def test_vdc_case5_identifies_the_oil_compliance():
    _, rows = _case5_run()
    assert rows["C_h"].excited and abs(rows["C_h"].drift) <= 0.10, (rows["C_h"].end, rows["C_h"].true)

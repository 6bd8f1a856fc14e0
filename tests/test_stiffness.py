"""Dynamic stiffness (eha_design.analysis.stiffness, eha-design stiffness)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eha_design import CaseError, builtin_plant
from eha_design.analysis import stiffness as st
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.gains import build_options, load_gains
from eha_design.controllers.sensors import load_sensors

PLANT = builtin_plant()


def _pid():
    ctrl = get_controller("pid", sensors=load_sensors("ideal"))
    return ctrl, shipped_gains("pid", PLANT).vector(ctrl.gain_names)


def test_projection_reads_a_sinusoids_amplitude_and_phase():
    t = np.arange(0, 0.5, 1e-4)
    z = st.projection(3.0 * np.cos(2 * np.pi * 40 * t + 0.7) + 0.5, t, 40.0)
    assert abs(z) == pytest.approx(3.0, rel=1e-9) and np.angle(z) == pytest.approx(0.7, abs=1e-9)


def test_locked_pump_is_the_mass_on_its_oil_column():
    """Between the leakage's creep and the piston mode, the cylinder with the motor still is
    a spring: ``|x/F| -> 1/K_h`` with ``K_h = A_e^2 / C_h``, the oil column of hydraulic
    capacitance ``C_h = V_e / (4 E_e)`` (the model's pressure balance), the closed form this
    linearisation must give."""
    p = PLANT
    K_h = p.A_e**2 * 4 * p.E_e / p.V_e
    assert st.locked_pump_compliance(p, 40.0) == pytest.approx(1 / K_h, rel=0.02)
    # and at the piston mode (sqrt(K_h / m_e)) it is lightly damped: far more compliant
    f_mode = math.sqrt(K_h / p.m_e) / (2 * math.pi)
    assert st.locked_pump_compliance(p, f_mode) > 20 / K_h


def test_above_the_loops_bandwidth_the_compliance_is_the_locked_pumps():
    """A controller cannot act at 300-500 Hz: the simulated response must be the locked
    pump's linearised one (measured 0.4 % and 0.2 % apart for the PID: the loop still acts a
    little; 2 % leaves room for that, not for a wrong sign, scale or phase reference)."""
    ctrl, g = _pid()
    sweep = st.dynamic_stiffness(ctrl, g, PLANT, (300.0, 500.0), sensors="ideal")
    for p in sweep.points:
        assert p.compliance_m_per_N == pytest.approx(p.locked_pump_m_per_N, rel=0.02), p
        assert abs(abs(p.phase_deg) - 175) < 10  # the load pushes, the piston gives way: near 180 deg
        assert 0.5 < p.amplification < 1.5
    # and the response is linear in the load: half the amplitude, the same compliance
    half = st.dynamic_stiffness(ctrl, g, PLANT, (300.0,), amplitude=500.0, sensors="ideal")
    assert half.points[0].compliance_m_per_N == pytest.approx(sweep.points[0].compliance_m_per_N, rel=1e-3)


def test_a_diverged_run_is_a_point_of_none(monkeypatch):
    import eha_design.sim.simulation as simulation

    real = simulation.simulate_closed_loop

    def diverging(*a, **k):
        import dataclasses

        return dataclasses.replace(real(*a, **k), status="diverged")

    monkeypatch.setattr(simulation, "simulate_closed_loop", diverging)
    ctrl, g = _pid()
    sweep = st.dynamic_stiffness(ctrl, g, PLANT, (300.0,), sensors="ideal")
    p = sweep.points[0]
    assert p.compliance_m_per_N is None and p.amplification is None and p.locked_pump_m_per_N > 0
    assert sweep.most_amplified is None and "diverged" in sweep.summary()


@pytest.mark.parametrize("freqs, amplitude, velocity, what", [
    ((), 1000.0, 0.05, "at least one"),
    ((-5.0,), 1000.0, 0.05, "frequency"),
    ((2000.0,), 1000.0, 0.05, "Nyquist"),
    ((float("nan"),), 1000.0, 0.05, "frequency"),
    ((10.0,), 0.0, 0.05, "amplitude"),
    ((10.0,), 1000.0, float("inf"), "velocity"),
])
def test_bad_sweeps_are_refused(freqs, amplitude, velocity, what):
    with pytest.raises(CaseError, match=what):
        st.check_sweep(freqs, amplitude, velocity, 1e-4)


def test_a_load_beyond_what_the_cylinder_holds_is_refused():
    """1e6 N on li2018 (P_max A_e = 1.97e5 N) ran and was rated stiffer than the locked oil."""
    with pytest.raises(CaseError, match="more than the cylinder of plant li2018 holds"):
        st.check_sweep((50.0,), 1e6, 0.01, 1e-4, plant=PLANT)
    assert st.check_sweep((50.0,), 1e5, 0.01, 1e-4, plant=PLANT) == (50.0,)


def _cli(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "eha_design", "stiffness", *argv], capture_output=True,
                          text=True, cwd=cwd)


def test_cli_writes_the_sweep(tmp_path):
    r = _cli("--controller", "pid,vdc", "--frequencies", "80,300", "--sensors", "ideal", "--out", "st",
             cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "st"
    assert sorted(p.name for p in out.iterdir()) == ["stiffness.csv", "stiffness.json", "stiffness.png"]
    data = json.loads((out / "stiffness.json").read_text())
    assert list(data["controllers"]) == ["pid", "vdc"] and data["sensors"]["name"] == "ideal"
    pts = data["controllers"]["vdc"]["points"]
    assert [p["f_hz"] for p in pts] == [80.0, 300.0]
    rows = (out / "stiffness.csv").read_text().splitlines()
    assert rows[0].startswith("f_hz,locked_pump_m_per_N,pid_compliance_m_per_N") and len(rows) == 3
    assert float(rows[2].split(",")[5]) == pytest.approx(pts[1]["compliance_m_per_N"], rel=1e-9)
    assert "80" in r.stdout and "locked pump" in r.stdout


@pytest.mark.parametrize("argv, words", [
    (["--controller", "lqr"], "--controller 'lqr' is not known"),
    (["--controller", "pid,pid"], "twice"),
    (["--controller", "pid,vdc", "--gains", "x.json"], "exactly one --controller"),
    (["--frequencies", "10,-3"], "frequency -3.0 Hz"),
    (["--amplitude", "-1"], "amplitude"),
    (["--noise-seed", "-1"], "--noise-seed"),
    (["--sensors", "nosuch"], "nosuch"),
])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, argv, words):
    """Bad values: one line naming the option and value, exit 2, nothing written (argparse's
    own type errors add its usage above the line: ``test_cli_unparsable_list_exits_2``)."""
    r = _cli(*argv, "--out", "st", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "st").exists()


def test_cli_unparsable_list_exits_2(tmp_path):
    r = _cli("--frequencies", "a,b", "--out", "st", cwd=tmp_path)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    (line,) = r.stderr.strip().splitlines()
    assert line.startswith("eha-design stiffness: error: ") and \
        "--frequencies: 'a,b' is not a comma-separated list of numbers" in line
    assert not (tmp_path / "st").exists()


def test_a_frequency_the_stroke_cannot_hold_is_refused():
    """One period must fit in the ramp's travel: li2018's +-40 mm at 0.05 m/s leaves
    1.14 s after the start-up, so 0.5 Hz (2 s) is refused and 1 Hz runs one period."""
    assert st.available_s(PLANT, 0.05) == pytest.approx(2 * 0.9 * PLANT.stroke / 0.05 - st.SETTLE_S)
    with pytest.raises(CaseError, match="0.5 Hz"):
        st.check_sweep((0.5,), 1000.0, 0.05, 1e-4, PLANT)
    assert st.periods_at(1.0, PLANT, 0.05) == 1 and st.periods_at(100.0, PLANT, 0.05) == 20
    with pytest.raises(CaseError, match="crosses"):
        st.check_sweep((10.0,), 1000.0, 1.0, 1e-4, PLANT)
    # the ramp starts near one end of the stroke and stays within it
    case = st.ramp_case(PLANT, -0.05, st.SETTLE_S + 1 / 1.0, np.zeros_like, 1e-4)
    assert case.x0[0] == pytest.approx(0.9 * PLANT.stroke) and np.max(np.abs(case.reference[:, 0])) <= PLANT.stroke


def test_a_load_that_drives_the_loop_to_its_limits_is_flagged():
    """The figure is a small-signal one: where the loaded run reaches the bus voltage or the
    drive's current protection, the point says so. Measured, the VDC that rings at 80 Hz
    (``tests/data/vdc_ringing_79hz.json``, the one shipped before the flat rates; typical
    sensors): 1 kN peaks at 74 A, 5 kN at 144 A (the protection holds it at 0.95 i_max),
    and its compliance reads 6.6 instead of 10.3 um/kN."""
    gains = load_gains(Path(__file__).parent / "data" / "vdc_ringing_79hz.json")
    ctrl = get_controller("vdc", sensors=load_sensors("typical"), **build_options(gains))
    g = gains.vector(ctrl.gain_names)
    small = st.dynamic_stiffness(ctrl, g, PLANT, (80.0,), amplitude=1000.0)
    large = st.dynamic_stiffness(ctrl, g, PLANT, (80.0,), amplitude=5000.0)
    assert not small.points[0].limited and small.limited == ()
    assert large.points[0].limited and large.limited == (80.0,)
    assert large.points[0].compliance_m_per_N < 0.8 * small.points[0].compliance_m_per_N

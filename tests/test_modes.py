"""Closed-loop modes (eha_design.analysis.modes, eha-design modes)."""

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eha_design import builtin_plant
from eha_design.analysis import modes as md
from eha_design.analysis import stiffness as st
from eha_design.analysis.piston_mode import piston_mode_sweep
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.gains import build_options, load_gains
from eha_design.controllers.sensors import load_sensors

PLANT = builtin_plant()
#: The VDC shipped before the flat rates, whose loop rings (79 Hz, damping 0.34); the shipped
#: one's least damped mode is damped (74.2 Hz, 0.57).
RINGING_VDC = Path(__file__).parent / "data" / "vdc_ringing_79hz.json"


def _analysis(name: str, sensors: str = "typical", scale: dict | None = None, gains=None):
    gains = gains or shipped_gains(name, PLANT)
    ctrl = get_controller(name, sensors=load_sensors(sensors), **build_options(gains))
    g = np.array(gains.vector(ctrl.gain_names))
    for k, f in (scale or {}).items():
        g[ctrl.gain_names.index(k)] *= f
    return ctrl, g, md.closed_loop_modes(ctrl, g, PLANT, load_sensors(sensors))


@pytest.mark.parametrize("name", ["vdc", "pid", "rsmc"])
def test_the_piston_mode_is_the_plants_own(name):
    """The cylinder's mass on its oil column rings at ~553 Hz whatever the controller: the motor
    cannot move the pump that fast. The closed loop's mode must be the plant's, linearised on
    its own at the same speed (:func:`piston_mode_sweep`, another code path: the continuous
    plant's Jacobian, no sampling, no controller). Measured 0.04 % apart in frequency and up to
    5 % in damping (the loop still acts a little through the motor); 0.2 % and 10 % tell a
    wrong sample period, logarithm or pairing apart."""
    a = _analysis(name)[2]
    plant_mode = piston_mode_sweep(PLANT, [st.VELOCITY_M_PER_S]).points[0]
    w, sigma = 2 * math.pi * plant_mode.frequency_hz, plant_mode.growth_rate
    mode = min(a.modes, key=lambda m: abs(m.f_hz - plant_mode.frequency_hz))
    assert mode.f_hz == pytest.approx(plant_mode.frequency_hz, rel=2e-3)
    assert mode.damping == pytest.approx(-sigma / math.hypot(w, sigma), rel=0.1)
    assert mode.plant_own and mode.controller_share < 0.01  # the loop leaves it where it is
    assert {n for n, _ in mode.states[:2]} == {"v_e", "P_e"}
    assert a.least_damped is not mode  # the loop's least damped mode is another


def test_the_vdcs_lightly_damped_mode_is_where_its_stiffness_rings():
    """The linearisation predicts what the simulation measures: a VDC's lightly damped loop
    mode (its motor speed and current) lies where the simulated dynamic stiffness, with the
    sensors' quantisation and noise, amplifies the load most (measured on the ringing gains:
    79 Hz, damping 0.34; the sweep's peak at 80 Hz)."""
    ctrl, g, a = _analysis("vdc", gains=load_gains(RINGING_VDC))
    m = a.least_damped
    assert a.stable and m is not None and m.damping < md.LIGHT_DAMPING and not m.plant_own
    assert {"w_e", "i_e"} <= {n for n, _ in m.states}
    sweep = st.dynamic_stiffness(ctrl, g, PLANT, (40.0, 60.0, 80.0, 100.0, 150.0), sensors="typical")
    peak = sweep.most_amplified.f_hz
    assert peak == 80.0 and 60.0 < m.f_hz < 100.0


def test_the_adaptation_is_frozen_and_only_it():
    """The VDC's estimates and composite-update states are held (they move over seconds), every
    other state is linearised; a controller without a layout freezes nothing."""
    ctrl, _, a = _analysis("vdc")
    layout = ctrl.aux["layouts"]["c"]
    want = [n for b, ns in layout.blocks if b == "theta_hat" or b.startswith("composite_") for n in ns]
    assert list(a.frozen) == want and "m_e_hat" in a.frozen and "P_ed_f" not in a.frozen
    assert _analysis("pid")[2].frozen == ()
    # and the listed modes' states are the loop's, named in the loop state's order
    names = md.loop_state_names(ctrl, load_sensors("typical"))
    assert names[:5] == ("x_e", "v_e", "P_e", "w_e", "i_e") and names[-1] == "u_delay_0"
    assert all(n in names and n not in a.frozen for m in a.modes for n, _ in m.states)


def test_the_participations_of_a_mode_sum_to_one():
    for m in _analysis("pid")[2].modes:
        assert 0.0 <= m.controller_share <= 1.0 + 1e-12
        assert sum(p for _, p in m.states) <= 1.0 + 1e-12


def test_a_current_loop_too_hot_for_its_delay_is_unstable():
    """30 times the PID's current gain: with the drive's sample of delay the current loop rings
    at the sampling's scale and grows (simulated: rail to rail, 77 % of the time at the
    limits). The loop never settles off the limits, so the analysis linearises it at its last
    sample between the rails, and the mode it finds grows."""
    a = _analysis("pid", scale={"Kp_i": 30.0})[2]
    assert not a.settled and not a.stable
    grow = a.growing
    assert grow is not None and grow.magnitude > 1.1 and grow.f_hz > 1000
    assert {"i_e", "u_delay_0"} <= {n for n, _ in grow.states}
    assert "UNSTABLE" in a.summary()
    # the shipped one is stable, and it says so
    ok = _analysis("pid")[2]
    assert ok.settled and ok.stable and "stable" in ok.summary() and ok.growing is None


def test_quantisation_and_noise_are_left_out_and_the_rest_kept():
    prof = load_sensors("typical")
    lin = md.linearisation_profile(prof)
    assert lin.delay == prof.delay and lin.lowpass_signals == prof.lowpass_signals
    for n, s in lin.signals.items():
        assert s.quantum == 0 and s.noise == 0
        assert (s.measured, s.bias, s.lowpass_hz) == (prof.signals[n].measured, prof.signals[n].bias,
                                                      prof.signals[n].lowpass_hz)


def test_a_ramp_that_leaves_the_stroke_is_refused():
    from eha_design import CaseError

    ctrl = get_controller("pid", sensors=load_sensors("ideal"))
    with pytest.raises(CaseError, match="stroke"):
        md.closed_loop_modes(ctrl, shipped_gains("pid", PLANT), PLANT, "ideal", velocity=10.0)


def test_cli_writes_its_files_and_json_is_the_only_output(tmp_path):
    r = subprocess.run([sys.executable, "-m", "eha_design", "modes", "--controller", "pid", "--json"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)["controllers"]["pid"]
    assert data["stable"] and data["least_damped"]["f_hz"] > 0 and list(tmp_path.iterdir()) == []
    # which gain damps the least damped mode, and which way: the largest d zeta / d ln g first,
    # its sign and size those of the mode's damping when that gain moves by 1 %
    steer = data["damping_per_log_gain"]
    name, d = next(iter(steer.items()))
    assert abs(d) == max(abs(v) for v in steer.values()) > 0.01
    ctrl = get_controller("pid", sensors=load_sensors("typical"))
    gains = shipped_gains("pid", PLANT)
    moved = md.closed_loop_modes(ctrl, gains.replace(**{name: gains.values[name] * 1.01}), PLANT).least_damped
    assert moved.damping - data["least_damped"]["damping"] == pytest.approx(d * math.log(1.01), rel=0.02)
    r = subprocess.run([sys.executable, "-m", "eha_design", "modes", "--controller", "pid,rsmc", "--out", "m"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in (tmp_path / "m").iterdir()) == ["modes.csv", "modes.json", "modes.png"]
    rows = (tmp_path / "m" / "modes.csv").read_text().splitlines()
    assert rows[0].startswith("controller,f_hz,damping") and {r.split(",")[0] for r in rows[1:]} == {"pid", "rsmc"}
    assert "pid: stable" in r.stdout and "rsmc: stable" in r.stdout


@pytest.mark.parametrize("argv, words", [
    (["--controller", "foo"], "--controller 'foo' is not known"),
    (["--controller", "pid,vdc", "--gains", "g.json"], "needs exactly one --controller"),
    (["--velocity", "nan"], "not a finite number"),
    (["--velocity", "5"], "stroke"),
    (["--sensors", "nosuch"], "nosuch"),
])
def test_cli_bad_input_is_one_line_and_exit_2(tmp_path, argv, words):
    r = subprocess.run([sys.executable, "-m", "eha_design", "modes", *argv], capture_output=True, text=True,
                       cwd=tmp_path)
    assert r.returncode == 2 and words in r.stderr and len(r.stderr.strip().splitlines()) == 1, r.stderr
    assert "Traceback" not in r.stderr and list(tmp_path.iterdir()) == []


def test_cli_exit_1_for_an_unstable_loop(tmp_path):
    from importlib import resources

    g = json.loads(resources.files("eha_design").joinpath("data", "pid_tuned.json").read_text())
    g["gains"]["Kp_i"] *= 30
    (tmp_path / "hot.json").write_text(json.dumps(g))
    r = subprocess.run([sys.executable, "-m", "eha_design", "modes", "--controller", "pid", "--gains", "hot.json"],
                       capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 1 and "pid: UNSTABLE" in r.stdout and "not stable" in r.stderr, (r.stdout, r.stderr)


def test_a_static_controller_moves_the_plants_modes_without_states_of_its_own():
    """The exact-rate VDC with ideal sensors has no dynamic state in its loop (its filters run
    but feed nothing back), so every mode's participation lies in the plant's states; yet it
    damps the piston mode (measured 0.010 -> 0.035). Whether a mode is the plant's own is told
    by comparing it with the plant alone, not by the participation."""
    ctrl = get_controller("vdc", sensors=load_sensors("ideal"), derivatives="exact")
    a = md.closed_loop_modes(ctrl, shipped_gains("vdc", PLANT), PLANT, "ideal")
    def piston(modes):
        return min(modes, key=lambda m: abs(m.f_hz - 553.0))

    moved, left = piston(a.modes), piston(_analysis("pid", "ideal")[2].modes)
    assert moved.controller_share < 0.01 and not moved.plant_own
    assert left.plant_own and moved.damping > 2 * left.damping  # the PID leaves it where it is
    assert a.least_damped is moved and a.stable


def test_a_small_signal_instability_a_nonlinearity_holds_is_reported_with_its_size():
    """Two samples of delay and a 2 kHz low-pass on the current: the RSMC's current loop grows in
    the small (measured 868 Hz, 1.2 % a sample), and its switching law's boundary layer holds it
    to a limit cycle that never reaches the rails. The analysis must say both. The time domain
    confirms it: the same loop on the ramp, noise-free, oscillates near that frequency at a size
    that stays put (measured 851 Hz, 0.107 A RMS from 0.5 s to 1.1 s)."""
    from dataclasses import replace

    from eha_design.analysis.stiffness import ramp_case
    from eha_design.controllers.sensors import NOISE_ROWS, SensorProfile
    from eha_design.sim.simulation import closed_loop_step_function, initial_loop_state, run_chunked

    typical = load_sensors("typical")
    signals = dict(typical.signals, i_e=replace(typical.signals["i_e"], lowpass_hz=2000.0))
    prof = SensorProfile("typical, delay 2, current low-pass", signals, 2)
    ctrl = get_controller("rsmc", sensors=prof)
    g = np.array(shipped_gains("rsmc", PLANT).vector(ctrl.gain_names))
    a = md.closed_loop_modes(ctrl, g, PLANT, prof)
    grow = a.growing
    assert a.settled and not a.stable and grow is not None and 600 < grow.f_hz < 1200
    assert 0 < a.ripple_A < 1 and "limit cycle" in a.summary()

    lin = md.linearisation_profile(prof)
    N = 11000
    case = ramp_case(PLANT, st.VELOCITY_M_PER_S, 1.2, lambda t: 0 * t, ctrl.Ts)
    step = closed_loop_step_function(ctrl, sensors=lin)
    z0 = initial_loop_state(ctrl, lin, case.x0, 0.0, case.reference[0], g, PLANT.as_vector())
    Z = run_chunked(step, z0, case.reference[:N].T, np.zeros((1, N)), np.zeros((1, N)), np.zeros((NOISE_ROWS, N)),
                    g, PLANT.as_vector(), PLANT.as_vector())[0]
    sizes, peaks = [], []
    for k0 in (5000, 10000):  # 0.5-0.6 s and 1.0-1.1 s
        i = Z[4, k0:k0 + 1000] - Z[4, k0:k0 + 1000].mean()
        spectrum = np.abs(np.fft.rfft(i))
        peaks.append(np.fft.rfftfreq(i.size, ctrl.Ts)[np.argmax(spectrum)])
        sizes.append(i.std())
    assert all(abs(f - grow.f_hz) < 0.1 * grow.f_hz for f in peaks)  # near the mode
    assert sizes[1] == pytest.approx(sizes[0], rel=0.05) and sizes[0] > 0.01  # held, neither growing nor gone

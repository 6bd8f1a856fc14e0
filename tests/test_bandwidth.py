"""Tracking frequency response (eha_design.analysis.bandwidth, eha-design bandwidth)."""

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from eha_design import CaseError, builtin_plant
from eha_design.analysis import bandwidth as bw
from eha_design.analysis import stiffness as st
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.sensors import load_sensors

PLANT = builtin_plant()


def test_the_reference_carries_the_sinusoids_rates():
    """Each column of the reference is the rate of the one before, ramp and sinusoid together:
    central differences agree to their own error, (w Ts)^2 / 6 = 1.05e-4 of the sinusoid's
    rate at 40 Hz (a wrong sign or order would be off by the whole rate)."""
    A, f, Ts = 1e-4, 40.0, 1e-4
    case = st.ramp_case(PLANT, 0.05, 0.5, np.zeros_like, Ts, wobble=(A, f))
    ref = case.reference
    for k in range(5):
        d = (ref[2:, k] - ref[:-2, k]) / (2 * Ts)
        scale = A * (2 * np.pi * f) ** (k + 1)
        assert np.max(np.abs(d - ref[1:-1, k + 1])) < 2e-4 * scale, k
    assert ref[0, 1] == pytest.approx(0.05 + A * 2 * np.pi * f)


def test_the_bandwidth_is_the_interpolated_half_power_crossing():
    pts = tuple(bw.BandwidthPoint(f, 1e-4, g, ph, 1.0) for f, g, ph in
                ((10.0, 1.0, -10.0), (20.0, 0.9, -60.0), (40.0, 0.5, -120.0)))
    s = bw.BandwidthSweep("x", "p", "ideal", 0, 0.05, pts)
    t = (0.9 - bw.HALF_POWER) / (0.9 - 0.5)
    assert s.bandwidth_hz == pytest.approx(20.0 * 2.0**t, rel=1e-12)
    assert s.lag90_hz == pytest.approx(20.0 * 2.0**0.5, rel=1e-12)  # -60 -> -120: halfway in log f
    assert s.peak.f_hz == 10.0 and "-3 dB at" in s.summary()
    flat = bw.BandwidthSweep("x", "p", "ideal", 0, 0.05, pts[:1])
    assert flat.bandwidth_hz is None and "not reached up to 10 Hz" in flat.summary()


def test_phases_unwrap_along_the_sweep():
    pts = tuple(bw.BandwidthPoint(f, 1e-4, 0.5, ph, 1.0) for f, ph in ((10.0, -150.0), (20.0, 170.0), (40.0, 150.0)))
    assert [p.phase_deg for p in st.unwrapped(pts)] == pytest.approx([-150.0, -190.0, -210.0])
    assert st.unwrapped(pts[::-1]) == pts[::-1]  # not ascending: left as it is


def test_a_tracking_loop_follows_a_slow_sinusoid_and_the_amplitude_keeps_the_loop_small_signal():
    """At 1 Hz (Case 1's frequency, tracked to a few um on 20 mm) the gain is 1 and the phase
    0 to within 1 % and 1 degree. The amplitude shrinks where 2 pi f A would pass half the
    ramp's speed (with 1/f) and where the current to accelerate the motor would pass its share
    of i_max (with 1/f^2), whichever is less; then the loop stays off the drive's limits."""
    ctrl = get_controller("pid", sensors=load_sensors("ideal"))
    s = bw.tracking_response(ctrl, shipped_gains("pid", PLANT).vector(ctrl.gain_names), PLANT, (1.0, 20.0, 100.0),
                             sensors="ideal")
    slow, mid, fast = s.points
    assert slow.gain == pytest.approx(1.0, abs=0.01) and abs(slow.phase_deg) < 1.0 and not slow.limited
    assert slow.amplitude_m == bw.AMPLITUDE_M
    for p in (mid, fast):  # on li2018 at 0.05 m/s the current decides
        assert p.amplitude_m == pytest.approx(bw.CURRENT_SHARE * PLANT.i_max / bw.inertia_current_per_m(PLANT, p.f_hz))
        assert p.amplitude_m < bw.VELOCITY_SHARE * 0.05 / (2 * math.pi * p.f_hz)
    assert not any(p.limited for p in s.points)
    # on a slow ramp the speed decides
    slow_ramp = bw.amplitude_at(100.0, bw.AMPLITUDE_M, 0.001, PLANT)
    assert slow_ramp == pytest.approx(bw.VELOCITY_SHARE * 0.001 / (2 * math.pi * 100.0))
    assert slow_ramp < fast.amplitude_m


def test_a_sinusoid_that_does_not_fit_is_refused():
    with pytest.raises(CaseError, match="tenth of the"):
        bw.check_amplitude(0.2 * PLANT.stroke, PLANT)
    with pytest.raises(CaseError, match="amplitude"):
        st.check_sweep((10.0,), -1e-4, 0.05, plant=PLANT, unit="m")


def _cli(*argv, cwd=None):
    return subprocess.run([sys.executable, "-m", "eha_design", "bandwidth", *argv], capture_output=True,
                          text=True, cwd=cwd)


def test_cli_writes_the_sweep(tmp_path):
    r = _cli("--controller", "pid", "--frequencies", "1,60", "--sensors", "ideal", "--out", "bw", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    out = tmp_path / "bw"
    assert sorted(p.name for p in out.iterdir()) == ["bandwidth.csv", "bandwidth.json", "bandwidth.png"]
    data = json.loads((out / "bandwidth.json").read_text())
    pts = data["controllers"]["pid"]["points"]
    assert [p["f_hz"] for p in pts] == [1.0, 60.0] and data["amplitude_m"] == bw.AMPLITUDE_M
    rows = (out / "bandwidth.csv").read_text().splitlines()
    assert rows[0] == "f_hz,amplitude_m,pid_gain,pid_phase_deg,pid_current_A_per_mm,pid_limited" and len(rows) == 3
    assert float(rows[1].split(",")[2]) == pytest.approx(pts[0]["gain"], rel=1e-9)
    assert "pid:" in r.stdout


@pytest.mark.parametrize("argv, words", [
    (["--amplitude", "0.01"], "tenth of the"),
    (["--amplitude=-1e-4"], "amplitude = -0.0001 m"),
    (["--frequencies", "0.5"], "0.5 Hz"),
    (["--controller", "lqr"], "not known"),
])
def test_cli_bad_input_exits_2_with_one_line(tmp_path, argv, words):
    r = _cli(*argv, "--out", "bw", cwd=tmp_path)
    assert r.returncode == 2, r.stderr
    assert words in r.stderr and "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "bw").exists()


def test_the_current_per_mm_is_the_motor_accelerating_the_pump():
    """Below the drive's limits the current follows from the inertias alone: moving the piston
    by ``x`` turns the pump by ``A_e x / V_p`` and loads it with ``m_e``'s pressure, so
    ``i/x = (J_m A_e / V_p + V_p m_e / A_e) (2 pi f)^2 / K_m``. Measured on li2018: 0.006 %
    apart at 10 Hz (0.13 % at 5 Hz and 0.9 % at 20 Hz, where friction and the oil's
    compressibility show); 2 % tells a wrong scale, unit or frequency apart."""
    p = PLANT
    ctrl = get_controller("pid", sensors=load_sensors("ideal"))
    s = bw.tracking_response(ctrl, shipped_gains("pid", p).vector(ctrl.gain_names), p, (10.0,), sensors="ideal")
    closed = (p.J_m * p.A_e / p.V_p + p.V_p * p.m_e / p.A_e) * (2 * math.pi * 10.0) ** 2 / p.K_m
    assert not s.points[0].limited
    assert s.points[0].current_A_per_mm * 1e3 == pytest.approx(closed, rel=0.02)


@pytest.mark.parametrize("command", ["bandwidth", "stiffness"])
def test_cli_json_is_the_only_output(tmp_path, command):
    """``--json``: one JSON object on stdout, nothing else there (for scripts)."""
    r = subprocess.run([sys.executable, "-m", "eha_design", command, "--controller", "pid", "--frequencies", "300",
                        "--sensors", "ideal", "--json"], capture_output=True, text=True, cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)
    assert list(data["controllers"]) == ["pid"] and data["controllers"]["pid"]["points"][0]["f_hz"] == 300.0
    assert list(tmp_path.iterdir()) == []  # no --out: nothing written


def test_a_sweep_that_starts_past_the_level_says_so_not_that_it_is_not_reached():
    """Seen: gains of -10.6 and -25.5 dB at 800 and 1250 Hz summarised as "-3 dB not reached
    up to 1250 Hz"."""
    from eha_design.analysis.bandwidth import BandwidthPoint, BandwidthSweep

    def sweep(*gain_phase):
        pts = tuple(BandwidthPoint(f, 1e-4, g, ph, 1.0) for f, (g, ph) in zip((800.0, 1250.0), gain_phase))
        return BandwidthSweep("pid", "li2018", "typical", 0, 0.01, pts).summary()

    text = sweep((0.294, -120.0), (0.053, -160.0))
    assert "-3 dB below the sweep's first frequency, 800 Hz" in text
    assert "90 deg of lag below the sweep's first frequency, 800 Hz" in text and "not reached" not in text
    assert "-3 dB not reached up to 1250 Hz" in sweep((1.0, -10.0), (0.9, -20.0))


def test_the_default_sweep_leaves_out_what_does_not_fit_a_shorter_stroke(tmp_path):
    """The default grid (1-200 Hz) is li2018's: on the small EHA one period at 1 Hz does not fit
    its stroke, and the default command was refused outright."""
    import subprocess
    import sys
    from pathlib import Path

    small = Path(__file__).parent / "data" / "small_eha.toml"
    r = subprocess.run([sys.executable, "-m", "eha_design", "bandwidth", "--controller", "pid", "--plant", str(small),
                        "--json", "--out", str(tmp_path / "bw")], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert "note: 1 Hz left out of the default sweep" in r.stderr
    import json

    freqs = [p["f_hz"] for p in json.loads(r.stdout)["controllers"]["pid"]["points"]]
    assert 1.0 not in freqs and freqs[-1] == 200.0

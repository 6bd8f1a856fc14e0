"""Sensor profiles: files, validation, the statistics of the readings, seeding, the drive's
delay, the velocity observer, and the effort and chatter metrics with their flags."""

import dataclasses
import math

import casadi as ca
import numpy as np
import pytest

from eha_design import builtin_plant
from eha_design.sim.cases import get_case
from eha_design.controllers import get_controller, shipped_gains, starting_gains
from eha_design.controllers.estimator import OBSERVER_STATES, observer_gains

from eha_design.sim.metrics import (
    AT_LIMIT_FLAG,
    HF_FLAG,
    OSC_AMPLITUDE,
    HF_CUTOFF_HZ,
    compute_metrics,
    effort_metrics,
    error_hf_share,
    oscillation,
)
from eha_design.controllers.sensors import (
    SIGNALS,
    SensorError,
    SensorProfile,
    SignalSensor,
    load_sensors,
    measure,
    noise_inputs,
)
from eha_design.sim.simulation import Trajectory, plant_sample_function, simulate_closed_loop

PLANT = builtin_plant()


def test_builtin_profiles_and_round_trip(tmp_path):
    typ = load_sensors("typical")
    assert typ.unmeasured == ("v_e",) and typ.delay == 1
    # no more favourable than the datasheet floor
    s = typ.signals
    assert s["x_e"].quantum >= 1e-6 and s["P_e"].noise >= 0.03e6 and s["w_e"].noise >= 0.1
    assert s["i_e"].noise >= 0.2 and s["F_e"].noise >= 10.0
    assert load_sensors("ideal").ideal and not typ.ideal
    f = tmp_path / "mine.toml"
    f.write_text(typ.to_toml())
    back = load_sensors(f)
    assert back == dataclasses.replace(typ, name="mine")
    assert back.signals == typ.signals and back.delay == typ.delay


@pytest.mark.parametrize("text, words", [
    ("[P_e]\nnoise = -1.0\n", "P_e.noise = -1.0 must be >= 0"),
    ("[p_e]\nnoise = 1.0\n", "unknown key 'p_e'"),
    ("delay = 1.5\n", "delay = 1.5 must be a whole number"),
    ("delay = 11\n", "delay = 11 must be within 0..10"),
    ("[x_e]\nquantum = nan\n", "x_e.quantum = nan is not a finite number"),
    ("[x_e]\nresolution = 1e-6\n", "unknown key x_e.resolution"),
    ("[x_e]\nmeasured = 1\n", "x_e.measured = 1 must be true or false"),
    ("delay = [\n", "not valid TOML"),
    ("# nothing but a comment\n", "the sensor profile is empty"),
])
def test_bad_profiles_exit_2_with_one_line(tmp_path, capsys, text, words):
    from eha_design.cli import main

    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(SensorError, match="bad.toml"):
        load_sensors(f)
    rc = main(["simulate", "--case", "1", "--controller", "pid", "--duration", "0.01", "--sensors", str(f),
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and words in err and str(f) in err and "\n" not in err and "Traceback" not in err
    assert not (tmp_path / "o").exists()  # nothing written


def test_the_drive_applies_no_voltage_beyond_its_bus():
    """The current protection's window can lie wholly beyond the bus (a current far past its
    limit): the bus wins. Seen with 10 samples of delay: the VDC applied -712 V on 270 V."""
    from eha_design.numeric.functions import within_drive

    for u, lo, hi, want in [(50.0, -100.0, 100.0, 50.0),  # inside everything: the command
                            (-500.0, -100.0, 100.0, -100.0), (500.0, -100.0, 100.0, 100.0),  # the window
                            (0.0, -900.0, -700.0, -270.0), (0.0, 700.0, 900.0, 270.0),  # window beyond the bus
                            (-900.0, -900.0, 900.0, -270.0)]:  # the bus inside the window
        assert float(within_drive(u, lo, hi, 270.0)) == want
    ctrl = get_controller("vdc", sensors=dataclasses.replace(load_sensors("ideal"), delay=10))
    tr = simulate_closed_loop(ctrl, PLANT, get_case(1).truncated(0.01), shipped_gains("vdc"))
    assert np.max(np.abs(tr.x[:, 4])) > PLANT.i_max  # the case: the current past the drive's limit
    assert np.max(np.abs(tr.u)) <= PLANT.u_max


@pytest.mark.parametrize("controller, signal", [("pid", "x_e"), ("vdc", "i_e"), ("rsmc", "P_e")])
def test_a_profile_without_a_signal_the_controller_reads_is_refused_naming_its_file(tmp_path, capsys, controller,
                                                                                  signal):
    """Only v_e has an estimator: without another signal the controller reads, the profile is
    refused at once, one line naming the file and the key (once an API hint, no file)."""
    from eha_design.cli import main

    f = tmp_path / "s.toml"
    f.write_text(f"[{signal}]\nmeasured = false\n")
    rc = main(["simulate", "--case", "1", "--controller", controller, "--duration", "0.01", "--sensors", str(f),
               "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "\n" not in err and err.startswith(f"eha-design: error: {f}: {signal}.measured = false")
    assert f"controller {controller!r} reads" in err and "get_controller" not in err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_unknown_builtin_name_is_refused():
    with pytest.raises(SensorError, match="not a built-in profile"):
        load_sensors("typicall")


def _readings(profile: SensorProfile, y: np.ndarray, n: int, seed: int = 3, smooth: bool = False) -> np.ndarray:
    ys, s, w = ca.SX.sym("y", 6), ca.SX.sym("s", len(profile.lowpass_signals)), ca.SX.sym("w", 12)
    out, _ = measure(profile, ys, s, w, 1e-4, smooth)
    f = ca.Function("m", [ys, s, w], [out]).map(n)
    W = noise_inputs(n, seed)
    S = np.repeat(np.asarray(y)[[SIGNALS.index(k) for k in profile.lowpass_signals]][:, None], n, axis=1)
    return np.asarray(f(np.repeat(np.asarray(y)[:, None], n, axis=1), S, W))


def test_noise_draw_is_the_recorded_one():
    """A seed's noise is standard normals then uniforms on [-1/2, 1/2], drawn in that order
    from numpy's default generator: what every recorded seed in a metrics file ran with."""
    for n, seed in ((1, 0), (5001, 0), (777, 12345)):
        rng = np.random.default_rng(seed)
        h = len(SIGNALS)
        expected = np.vstack([rng.standard_normal((h, n)), rng.uniform(-0.5, 0.5, (h, n))])
        assert np.array_equal(noise_inputs(n, seed), expected)


def test_noise_and_quantisation_statistics_match_the_profile():
    prof = SensorProfile("t", {"P_e": SignalSensor(noise=3e4, bias=1e3), "x_e": SignalSensor(quantum=1e-6),
                               "v_e": SignalSensor(measured=False)})
    n = 40000
    y = np.array([1.2343e-3, 0.1, 2e6, 10.0, 5.0, 100.0])
    r = _readings(prof, y, n)
    dP = r[2] - y[2]
    # mean = bias, sd = noise: the sampling error of the sd of n normals is sd / sqrt(2n) (0.35 %)
    assert abs(np.mean(dP) - 1e3) < 4 * 3e4 / math.sqrt(n)
    assert np.std(dP) == pytest.approx(3e4, rel=0.02)
    q = r[0] / 1e-6
    assert np.allclose(q, np.round(q), atol=1e-6)  # readings on the grid ...
    assert r[0][0] == pytest.approx(1.234e-3, abs=1e-15)  # ... the nearest grid point
    assert np.all(r[1] == 0.0)  # unmeasured
    assert np.array_equal(r[3:], np.repeat(y[3:, None], n, axis=1))  # exact signals untouched
    # the tuner's surrogate: a uniform error one step wide, sd q / sqrt(12)
    rs = _readings(prof, y, n, smooth=True)
    assert np.std(rs[0] - y[0]) == pytest.approx(1e-6 / math.sqrt(12), rel=0.02)
    assert np.max(np.abs(rs[0] - y[0])) <= 0.5e-6


def test_lowpass_settles_on_a_step_with_its_corner():
    prof = SensorProfile("lp", {"F_e": SignalSensor(lowpass_hz=100.0)})
    ys, s, w = ca.SX.sym("y", 6), ca.SX.sym("s", 1), ca.SX.sym("w", 12)
    out, s_next = measure(prof, ys, s, w, 1e-4)
    f = ca.Function("m", [ys, s, w], [out[5], s_next])
    state, y = 0.0, np.array([0, 0, 0, 0, 0, 1.0])
    tau = 1 / (2 * math.pi * 100.0)
    n = int(round(tau / 1e-4))
    for _ in range(n):
        reading, state = (float(v) for v in f(y, state, np.zeros(12)))
    assert reading == pytest.approx(1 - math.exp(-1), rel=0.01)  # one time constant: 63 %


def test_same_seed_same_run_other_seed_other_run():
    ctrl = get_controller("pid", sensors="typical")
    case = get_case(1).truncated(0.02)
    g = starting_gains("pid", PLANT)
    a = simulate_closed_loop(ctrl, PLANT, case, g, seed=5)
    b = simulate_closed_loop(ctrl, PLANT, case, g, seed=5)
    c = simulate_closed_loop(ctrl, PLANT, case, g, seed=6)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert not np.array_equal(a.u, c.u)
    assert a.seed == 5 and a.sensors == "typical"
    m = compute_metrics(a, case, "pid", PLANT)
    assert m.seed == 5 and m.sensors == "typical" and m.to_dict()["seed"] == 5


def _manual_loop(ctrl, case, g, delay: int):
    """The loop written out sample by sample: exact readings, the command applied ``delay``
    samples later (0 V before the first)."""
    step = plant_sample_function()
    q = np.asarray(PLANT.as_vector())
    x = np.asarray(case.x0, dtype=float)
    y0 = np.concatenate([x, [case.F_load[0]]])
    c = np.asarray(ctrl.initial_state(q, g, y0, case.reference[0])).ravel()
    line = [0.0] * delay
    us = []
    for k in range(case.n_samples):
        y = np.concatenate([x, [case.F_load[k]]])
        u, c, _ = ctrl.step(c, y, case.reference[k], g, q)
        u = float(u)
        us.append(u)
        line.append(u)
        x = np.asarray(step(x, line.pop(0), case.F_load[k], q)).ravel()
    return np.array(us), x


@pytest.mark.parametrize("delay", [0, 1, 2])
def test_ideal_and_delayed_loops_equal_the_loop_written_out(delay):
    ctrl = get_controller("pid")
    case = get_case(1).truncated(0.01)
    g = np.asarray(starting_gains("pid", PLANT).vector(ctrl.gain_names))
    prof = dataclasses.replace(load_sensors("ideal"), delay=delay)
    tr = simulate_closed_loop(ctrl, PLANT, case, g, sensors=prof)
    u, xN = _manual_loop(ctrl, case, g, delay)
    assert np.array_equal(tr.u[:-1], u) and np.array_equal(tr.x[-1], xN)


def test_a_controller_reading_an_unmeasured_signal_is_refused():
    from eha_design.errors import ControllerError

    ctrl = get_controller("vdc")  # reads v_e
    with pytest.raises(ControllerError, match="v_e"):
        simulate_closed_loop(ctrl, PLANT, get_case(1).truncated(0.01), starting_gains("vdc", PLANT),
                             sensors="typical")
    pid = get_controller("pid", sensors="typical")  # does not read v_e: no observer added
    assert "v_hat" not in pid.state_names


def test_velocity_observer_tracks_the_piston():
    """Every other signal exact: the observer's v_hat follows v_e to a few per cent of its RMS
    after the start-up (it knows the nominal plant, which is the true one here)."""
    prof = dataclasses.replace(load_sensors("ideal"),
                               signals={**load_sensors("ideal").signals, "v_e": SignalSensor(measured=False)})
    ctrl = get_controller("vdc", sensors=prof)
    assert ctrl.state_names[-len(OBSERVER_STATES):] == OBSERVER_STATES and ctrl.gain_names[-1] == "omega_v"
    case = get_case(1).truncated(0.5)
    tr = simulate_closed_loop(ctrl, PLANT, case, starting_gains("vdc", PLANT).vector(ctrl.gain_names), jit=True)
    w = case.window
    v, vh = tr.x[w, 1], tr.extra["v_e_observed"][w]
    assert "v_e_observed" not in compute_metrics(tr, case, "vdc", PLANT).estimates  # a signal, not a parameter
    assert not tr.diverged
    assert np.sqrt(np.mean((vh - v) ** 2)) < 0.05 * np.sqrt(np.mean(v**2))


def _traj(u, i=None, x_ref=None, Ts=1e-4, x=None):
    """A constructed run: command ``u``, current ``i``, the piston at ``x`` (default on the
    reference: the effort's flags alone)."""
    n = u.size
    x_ref = np.zeros(n) if x_ref is None else x_ref
    states = np.zeros((n, 5))
    states[:, 0] = x_ref if x is None else x
    if i is not None:
        states[:, 4] = i
    return Trajectory(t=np.arange(n) * Ts, x=states, u=u, x_ref=x_ref, F_load=np.zeros(n))


def test_a_loop_that_does_not_follow_the_reference_is_flagged():
    """The piston still while the reference moves: not clean (a plant whose motor never turned
    was rated ok); an error just below TRACKING_FLAG of the half range is not flagged, just
    above it is, and an effort flag keeps its status first."""
    from eha_design.sim.metrics import TRACKING_FLAG

    case = get_case(1)
    x_ref = 1e-3 * np.sin(2 * np.pi * case.t)
    u = 50 * np.sin(2 * np.pi * case.t)
    m = compute_metrics(_traj(u, x_ref=x_ref, x=np.zeros(case.t.size)), case, "x", PLANT)
    assert m.status == "not_tracking" and "of the reference's half range 1 mm" in m.flags[0]
    for share, flagged in ((0.9, False), (1.1, True)):
        # a constant offset: its RMS is the offset itself
        x = x_ref + share * TRACKING_FLAG * 1e-3
        assert (compute_metrics(_traj(u, x_ref=x_ref, x=x), case, "x", PLANT).status == "not_tracking") == flagged
    bang = np.where(np.arange(case.t.size) % 2 == 0, 1.0, -1.0) * PLANT.u_max
    m = compute_metrics(_traj(bang, x_ref=x_ref, x=np.zeros(case.t.size)), case, "x", PLANT)
    assert m.status == "chattering" and any("half range" in f for f in m.flags)


def test_effort_metrics_on_constructed_signals():
    case = get_case(1)
    n = case.n_samples + 1
    u = np.full(n, 100.0)
    w = np.flatnonzero(case.window)
    u[w[:200]] = PLANT.u_max  # 200 samples at the limit ...
    u[w[200:400]] = -PLANT.u_max
    e = effort_metrics(_traj(u), case, PLANT.u_max)
    assert e["at_limit_fraction"] == pytest.approx(400 / w.size)
    # ... increments within the window (it opens at the limit): 270 -> -270 -> 100, nothing else
    assert e["du_rms_V"] == pytest.approx(math.sqrt((540**2 + 370**2) / (w.size - 1)))
    ramp = effort_metrics(_traj(np.linspace(0, 10, n)), case, PLANT.u_max)
    assert ramp["du_rms_V"] == pytest.approx(10 / (n - 1)) and ramp["at_limit_fraction"] == 0.0
    i = np.full(n, 3.0)
    assert effort_metrics(_traj(u, i), case, PLANT.u_max)["i_rms_A"] == pytest.approx(3.0)


def test_error_hf_share_on_constructed_errors():
    """The share of the error's power above the cutoff: a whole number of periods of a slow
    and of a fast sine of known amplitudes (powers a^2/2 each), an offset, and no error."""
    Ts, n = 1e-4, 10000  # 1 s: 10 Hz and 550 Hz fit whole periods, no leakage
    t = np.arange(n) * Ts
    slow, fast = 3e-6 * np.sin(2 * np.pi * 10 * t), 1e-6 * np.sin(2 * np.pi * 550 * t)
    assert error_hf_share(slow, Ts) == pytest.approx(0.0, abs=1e-12)
    assert error_hf_share(fast, Ts) == pytest.approx(1.0, abs=1e-12)
    assert error_hf_share(slow + fast, Ts) == pytest.approx(1.0 / (9.0 + 1.0), rel=1e-9)
    # an offset is error below the cutoff: 1e-6 offset (power 1e-12) beside the fast sine (0.5e-12)
    assert error_hf_share(1e-6 + fast, Ts) == pytest.approx(0.5 / 1.5, rel=1e-9)
    assert error_hf_share(np.zeros(n), Ts) == 0.0
    assert HF_CUTOFF_HZ < 550  # (the case the metric is for: the piston mode lies above it)
    # through compute_metrics, over the case's window
    case = get_case(1)
    ref = 1e-3 * np.sin(2 * np.pi * case.t)
    traj = _traj(np.zeros(case.t.size), x_ref=ref)
    traj.x[:, 0] = ref + 1e-6 * np.sin(2 * np.pi * 550 * case.t)
    m = compute_metrics(traj, case, "x", PLANT)
    assert m.error_hf_share == pytest.approx(1.0, abs=1e-3) and m.to_dict()["error_hf_share"] == m.error_hf_share


def test_a_chattering_run_is_flagged_and_a_smooth_one_is_not():
    case = get_case(1)
    t = case.t
    smooth = 50 * np.sin(2 * np.pi * 1.0 * t)
    m = compute_metrics(_traj(smooth, x_ref=1e-3 * np.sin(2 * np.pi * t)), case, "x", PLANT)
    assert m.status == "ok" and m.hf_share < 0.01
    bang = np.where(np.arange(t.size) % 2 == 0, 1.0, -1.0) * PLANT.u_max  # rail to rail every sample
    m = compute_metrics(_traj(bang, x_ref=1e-3 * np.sin(2 * np.pi * t)), case, "x", PLANT)
    assert m.status == "chattering" and m.hf_share > 0.99 and m.at_limit_fraction == 1.0
    assert any("at its limit" in f for f in m.flags) and "chattering" in m.message or m.flags
    # high-frequency content just below the flag is not flagged, just above it is
    for amp, flagged in ((0.9, False), (1.1, True)):
        ripple = smooth + amp * HF_FLAG * PLANT.u_max * math.sqrt(2) * np.sin(2 * np.pi * 1000 * t)
        st = compute_metrics(_traj(ripple, x_ref=1e-3 * np.sin(2 * np.pi * t)), case, "x", PLANT).status
        assert (st == "chattering") == flagged, amp
    # at the limit just above the flag's share
    sat = smooth.copy()
    w = np.flatnonzero(case.window)
    sat[w[: int(1.5 * AT_LIMIT_FLAG * w.size)]] = PLANT.u_max
    assert compute_metrics(_traj(sat), case, "x", PLANT).status == "saturating"


def test_a_limit_cycle_of_the_current_is_flagged():
    case = get_case(1)
    t = case.t
    x_ref = 1e-3 * np.sin(2 * np.pi * 1.0 * t)
    cycle = 57.0 * np.sin(2 * np.pi * 40.0 * t)  # the +-57 A, ~40 Hz cycle of the issue
    osc = oscillation(_traj(np.zeros(t.size), cycle, x_ref), case, PLANT.i_max)
    assert osc is not None and osc[0] == pytest.approx(40.0, abs=1.0) and osc[1] == pytest.approx(57.0, rel=0.05)
    m = compute_metrics(_traj(np.zeros(t.size), cycle, x_ref), case, "x", PLANT)
    assert m.status == "oscillating" and "40" in m.flags[0]
    # a current at the reference's own frequency is tracking, not a limit cycle
    follow = 57.0 * np.sin(2 * np.pi * 1.0 * t)
    assert oscillation(_traj(np.zeros(t.size), follow, x_ref), case, PLANT.i_max) is None
    # below the amplitude threshold: not flagged
    small = 0.5 * OSC_AMPLITUDE * PLANT.i_max * np.sin(2 * np.pi * 40.0 * t)
    assert oscillation(_traj(np.zeros(t.size), small, x_ref), case, PLANT.i_max) is None


def test_observer_gains_place_the_error_poles_at_the_sampled_bandwidth():
    """The current form's error transition (I - l c) A, stated here from the observer's
    equations (constant acceleration error over a sample), has its three eigenvalues at
    exp(-omega_v Ts); a wrong gain moves them."""
    Ts = 1e-4
    A = np.array([[1, Ts, Ts**2 / 2], [0, 1, Ts], [0, 0, 1]])
    for omega in (300.0, 1000.0, 3000.0):
        l = np.array(observer_gains(omega, Ts))
        M = (np.eye(3) - np.outer(l, [1, 0, 0])) @ A
        np.testing.assert_allclose(np.poly(M), np.poly([math.exp(-omega * Ts)] * 3), atol=1e-12)
        # the symbolic form (the CasADi graph's) gives the same numbers
        np.testing.assert_allclose([float(ca.DM(v)) for v in observer_gains(ca.DM(omega), Ts)], l, rtol=1e-14)
    l = np.array(observer_gains(1000.0, Ts)) * [1, 1.1, 1]
    M = (np.eye(3) - np.outer(l, [1, 0, 0])) @ A
    assert np.max(np.abs(np.poly(M) - np.poly([math.exp(-1000.0 * Ts)] * 3))) > 1e-6


def test_velocity_observer_follows_the_oil_column_mode():
    """Every other signal exact, Case 1: the observer follows the piston's ~550 Hz oil-column
    mode. Measured on this run: 0.40 mm/s RMS error, and 2.9 % of the mode's velocity
    (400-700 Hz) left as error; the predictor form it replaced: 3.2 mm/s and 26 %."""
    prof = dataclasses.replace(load_sensors("ideal"),
                               signals={**load_sensors("ideal").signals, "v_e": SignalSensor(measured=False)})
    ctrl = get_controller("vdc", sensors=prof)
    case = get_case(1).truncated(0.5)
    tr = simulate_closed_loop(ctrl, PLANT, case, shipped_gains("vdc").vector(ctrl.gain_names), jit=True)
    w = case.window
    v = tr.x[w, 1]
    err = tr.extra["v_e_observed"][w] - v
    f = np.fft.rfftfreq(err.size, case.Ts)
    band = (f >= 400) & (f <= 700)
    ratio = math.sqrt((np.abs(np.fft.rfft(err)[band]) ** 2).sum() / (np.abs(np.fft.rfft(v)[band]) ** 2).sum())
    assert np.sqrt(np.mean(err**2)) < 1e-3  # [m/s]
    assert ratio < 0.1


def test_velocity_observer_is_unbiased_on_a_mismatched_actuator():
    """Case 5's true actuator differs from the nominal one the observer's model uses (m_e x 1.3,
    F_c x 1.5, ...): the extended state d_hat takes up the model's error, so v_hat has no bias,
    where a constant acceleration error d would leave 2 d / omega_v with x_hat and v_hat alone."""
    prof = dataclasses.replace(load_sensors("ideal"),
                               signals={**load_sensors("ideal").signals, "v_e": SignalSensor(measured=False)})
    ctrl = get_controller("vdc", sensors=prof, derivatives="filter")
    case = get_case(5).truncated(1.0)
    g = shipped_gains("vdc").vector(ctrl.gain_names)
    tr = simulate_closed_loop(ctrl, PLANT, case, g, jit=True)
    assert not tr.diverged
    w = case.t >= 0.5
    v, vh = tr.x[w, 1], tr.extra["v_e_observed"][w]
    rms_v = np.sqrt(np.mean(v**2))
    # measured with the shipped gains: bias 0.07 % and RMS error 25 % of the velocity's RMS
    # (the friction's error at each reversal, taken up within ~3/omega_v); the two-state
    # observer with the gains shipped before these: 3.4 % and 88 %
    assert abs(np.mean(vh - v)) < 0.01 * rms_v
    assert np.sqrt(np.mean((vh - v) ** 2)) < 0.5 * rms_v

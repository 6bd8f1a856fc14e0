"""``eha-design simulate --case``: files, exit codes, one-line errors, nothing written on bad input."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from eha_design import builtin_plant
from eha_design.sim.trajectory import CSV_HEADER
from eha_design.cli.simulate import TIMING_FIELD

ROOT = Path(__file__).resolve().parents[1]


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "eha_design", "simulate", *map(str, args)],
                          capture_output=True, text=True, cwd=cwd or ROOT,
                          env={**os.environ, "PYTHONPATH": str(ROOT)})


def _one_line_error(r):
    assert r.returncode == 2, (r.returncode, r.stdout, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("eha-design: error: "), r.stderr
    assert "Traceback" not in r.stderr
    return lines[0]


def test_case1_pid_writes_the_files(tmp_path):
    out = tmp_path / "run"
    r = _cli("--case", 1, "--controller", "pid", "--out", out)
    assert r.returncode == 0, r.stderr
    assert {p.name for p in out.iterdir()} == {"metrics.json", "trajectory.csv", "error.png",
                                               "voltage_current.png", "pressure.png"}
    m = json.loads((out / "metrics.json").read_text())
    assert m["case"] == 1 and m["controller"] == "pid" and m["diverged"] is False
    assert m["sensors"] == "typical" and m["seed"] == 0 and m["sensor_profile"]["delay"] == 1
    # the same run through the library (the defaults: typical sensors, seed 0, shipped gains)
    from eha_design.sim.cases import get_case
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.sim.metrics import compute_metrics
    from eha_design.sim.simulation import simulate_closed_loop

    case, plant = get_case(1), builtin_plant()
    ctrl = get_controller("pid", sensors="typical")
    lib = compute_metrics(simulate_closed_loop(ctrl, plant, case, shipped_gains("pid", plant), jit=True), case, "pid",
                          plant)
    assert m["rms_error_m"] == pytest.approx(lib.rms_error_m, rel=1e-9)
    assert m["du_rms_V"] == pytest.approx(lib.du_rms_V, rel=1e-9) and m["status"] == lib.status
    assert m["peak_voltage_V"] <= plant.u_max and m["peak_current_A"] <= plant.i_max
    assert m["gains_origin"].endswith("pid_tuned.json")  # the default: shipped tuned gains
    lines = (out / "trajectory.csv").read_text().splitlines()
    assert lines[0] == ",".join(CSV_HEADER + ("w_ref", "i_ref"))
    assert len(lines) == 1 + 20001
    for f in ("error.png", "voltage_current.png", "pressure.png"):
        assert (out / f).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "rms error" in r.stdout and f"{lib.rms_error_m * 1e6:.4g} um" in r.stdout
    assert "at limit" in r.stdout and "rms du" in r.stdout and "rms i_e" in r.stdout
    # the error's share above the cutoff, and what it means when it is most of the error
    assert m["error_hf_share"] == pytest.approx(lib.error_hf_share, rel=1e-9)
    assert f"{lib.error_hf_share * 100:.4g} %" in r.stdout
    assert ("piston mode ringing" in r.stdout) == (lib.error_hf_share > 0.5)


def test_json_output_and_default_folder(tmp_path):
    r = _cli("--case", 2, "--controller", "rsmc", "--duration", 0.3, "--json", cwd=tmp_path)
    assert r.returncode == 0, r.stderr
    report = json.loads(r.stdout)  # one JSON object, nothing else on stdout
    assert report["case"] == 2 and report["controller"] == "rsmc" and report["duration_s"] == pytest.approx(0.3)
    assert (tmp_path / "out" / "case2_rsmc" / "metrics.json").is_file()


def test_diverged_run_exits_1(tmp_path):
    # A 1 mm half stroke: tracking 20 mm leaves 10 x stroke, which counts as diverged.
    plant = tmp_path / "short.toml"
    plant.write_text(builtin_plant().replace(stroke=0.001).to_toml())
    out = tmp_path / "run"
    r = _cli("--case", 1, "--controller", "pid", "--plant", plant, "--duration", 0.3, "--out", out)
    assert r.returncode == 1, r.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["diverged"] is True and m["rms_error_m"] is None and "stroke" in m["message"]


@pytest.mark.parametrize("case", ["9", "0", "abc"])
def test_bad_case_exits_2_and_writes_nothing(tmp_path, case):
    out = tmp_path / "run"
    msg = _one_line_error(_cli("--case", case, "--controller", "pid", "--out", out))
    assert "unknown case" in msg
    assert not out.exists()


def _existing(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    (out / "metrics.json").write_text("old")
    return out


def test_bad_gains_file_exits_2_and_keeps_old_files(tmp_path):
    out = _existing(tmp_path)
    bad = tmp_path / "bad.json"
    bad.write_text('{"controller": "pid", "gains": {"Kp_x": -1}}')
    msg = _one_line_error(_cli("--case", 1, "--controller", "pid", "--gains", bad, "--out", out))
    assert str(bad) in msg
    assert [p.name for p in out.iterdir()] == ["metrics.json"] and (out / "metrics.json").read_text() == "old"


def test_gains_for_another_controller_exit_2(tmp_path):
    out = _existing(tmp_path)
    gains = ROOT / "eha_design" / "data" / "rsmc_default.json"
    msg = _one_line_error(_cli("--case", 1, "--controller", "pid", "--gains", gains, "--out", out))
    assert "'rsmc', not 'pid'" in msg
    assert (out / "metrics.json").read_text() == "old"


def test_other_bad_inputs_exit_2(tmp_path):
    _one_line_error(_cli("--case", 1, "--controller", "pid", "--plant", tmp_path / "nope.toml",
                         "--out", tmp_path / "o"))
    _one_line_error(_cli("--case", 1, "--controller", "pid", "--n-sub", 0, "--out", tmp_path / "o"))
    _one_line_error(_cli("--controller", "pid", "--voltage", 5))  # a controller needs a case
    assert not (tmp_path / "o").exists()


def test_vdc_unavailable_is_an_input_error(monkeypatch):
    """Without its plug-in module, 'vdc' is a one-line input error, not a crash."""
    from eha_design import controllers
    from eha_design.errors import ControllerError, EHAInputError

    monkeypatch.setitem(controllers.PLUGIN_MODULES, "vdc", "eha_design._no_such_vdc_module")
    monkeypatch.delitem(controllers.registry._REGISTRY, "vdc", raising=False)
    with pytest.raises(ControllerError) as exc:
        controllers.get_controller("vdc")
    assert isinstance(exc.value, EHAInputError)
    assert str(exc.value).startswith("controller 'vdc' is not available")


def test_an_unknown_controller_lists_the_plugins_too():
    """In a fresh process (the vdc plug-in not yet imported) the list names vdc: it said
    "available: pid, rsmc"."""
    r = subprocess.run([sys.executable, "-c", "from eha_design.controllers import get_controller; get_controller('foo')"],
                       capture_output=True, text=True, cwd=ROOT, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert "controller 'foo' is not available (available: pid, rsmc, vdc)" in r.stderr, r.stderr


def test_registering_a_controller_needs_no_cli_change(monkeypatch, tmp_path):
    """A controller registered under a CLI name runs through simulate --case unchanged."""
    from eha_design import controllers
    from eha_design.cli import main
    from eha_design.controllers._entry import ControllerEntry
    from eha_design.controllers.gains import GainSpec

    entry = controllers.controller_entry("pid")
    # The real plug-in registered first, so that undoing the fake puts it back: registered by
    # the run below instead (simulate imports the vdc module for its bounds check), it was
    # removed with the fake, and the tests after this one in the process found no vdc.
    controllers.controller_entry("vdc")
    fake = ControllerEntry("vdc", lambda derivatives=None: controllers.pid.pid_controller(),
                           GainSpec("vdc", entry.gain_spec.names, default_file="pid_default.json"))
    monkeypatch.setitem(controllers.registry._REGISTRY, "vdc", fake)
    import eha_design.controllers.gains as gains_mod

    monkeypatch.setitem(gains_mod._SPECS, "vdc", fake.gain_spec)
    gfile = tmp_path / "g.json"
    text = (ROOT / "eha_design" / "data" / "pid_default.json").read_text().replace('"pid"', '"vdc"', 1)
    gfile.write_text(text)
    rc = main(["simulate", "--case", "1", "--controller", "vdc", "--duration", "0.05",
               "--derivatives", "exact", "--gains", str(gfile), "--out", str(tmp_path / "o")])
    assert rc == 0 and (tmp_path / "o" / "metrics.json").is_file()


def test_only_the_cli_imports_plots():
    """DESIGN: the drivers (the CLI and the report it runs) use the plots; nothing else
    imports plots, the report or the CLI."""
    pkg = ROOT / "eha_design"
    for f in pkg.rglob("*.py"):
        if f.parent.name in ("cli", "report") or f.name == "__main__.py":
            continue
        text = f.read_text()
        assert "import plots" not in text and ".plots" not in text, f
        assert ".report import" not in text and "from .cli" not in text and "from ..cli" not in text, f


def test_reproducible_runs_write_byte_identical_files(tmp_path):
    """Identical commands, identical files: with --reproducible no timing goes into a file
    (it is still printed); without it metrics.json carries its one timing field too, whose
    value no test reads."""
    args = ("--case", 2, "--controller", "pid", "--duration", 0.05)
    outs = []
    for k in range(2):
        out = tmp_path / f"run{k}"
        r = _cli(*args, "--reproducible", "--out", out)
        assert r.returncode == 0, r.stderr
        assert " s)" in r.stdout.splitlines()[0]  # the run's time, printed
        outs.append(out)
    names = sorted(p.name for p in outs[0].iterdir())
    assert names == sorted(p.name for p in outs[1].iterdir()) and "metrics.json" in names
    for n in names:
        assert (outs[0] / n).read_bytes() == (outs[1] / n).read_bytes(), n
    # without the flag the same run writes the same metrics plus its one timing field
    r = _cli(*args, "--out", tmp_path / "timed")
    assert r.returncode == 0, r.stderr
    timed = json.loads((tmp_path / "timed" / "metrics.json").read_text())
    untimed = json.loads((outs[0] / "metrics.json").read_text())
    assert set(timed) - set(untimed) == {TIMING_FIELD} and set(untimed) <= set(timed)
    assert {k: timed[k] for k in untimed} == untimed


def test_no_figures_writes_the_data_only_and_removes_older_figures(tmp_path):
    """``--no-figures``: metrics.json and trajectory.csv, which list only themselves; a figure
    of an earlier run in the folder does not survive beside the new data."""
    out = tmp_path / "o"
    out.mkdir()
    (out / "error.png").write_bytes(b"an earlier run")
    r = _cli("--case", 2, "--controller", "pid", "--duration", 0.05, "--no-figures", "--out", out)
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in out.iterdir()) == ["metrics.json", "trajectory.csv"]
    assert json.loads((out / "metrics.json").read_text())["files"] == ["metrics.json", "trajectory.csv"]
    bad = _cli("--no-figures")  # open loop: nothing to leave out
    assert bad.returncode == 2 and "--no-figures needs --case" in bad.stderr


def test_the_figures_process_needs_no_casadi():
    """``simulate`` forks the process that draws its figures before it imports CasADi, and hands
    it plain data: the figures' module, the run's record and everything else it receives import
    no CasADi (measured: that import was 0.2 s on the command's critical path)."""
    import subprocess
    import sys

    code = ("import sys; import eha_design.report.plots, eha_design.sim.trajectory, eha_design.sim.cases, "
            "eha_design.plant.params, eha_design.cli.simulate; print('casadi' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("args, words", [
    (["--case", "1", "--controller", "nosuch"], "invalid choice: 'nosuch'"),
    (["--case", "1", "--duration", "nan"], "'nan' is not a finite number"),
    (["--case"], "expected one argument"),
])
def test_bad_arguments_are_one_line_too(args, words):
    """The argument parser's refusals: one line (no usage block), naming the argument and
    pointing to the command's help, exit 2."""
    r = _cli(*args)
    assert r.returncode == 2, (r.returncode, r.stderr)
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("eha-design simulate: error: "), r.stderr
    assert words in lines[0] and lines[0].endswith("(see eha-design simulate --help)")


def test_an_unknown_flag_is_one_line():
    """(argparse leaves unknown flags to the top-level parser; the CLI hands them back to the
    command's, so the line names the command and its own help.)"""
    r = _cli("--no-such-flag")
    assert r.returncode == 2 and r.stderr.strip() == (
        "eha-design simulate: error: unrecognized arguments: --no-such-flag (see eha-design simulate --help)"), r.stderr


def test_a_case_without_controller_runs_the_shipped_vdc(tmp_path):
    """``simulate --case N`` alone runs the deployable VDC: it ran the open loop, rated "ok"
    beside a 2.4e4 um error."""
    r = _cli("--case", 2, "--duration", 0.3, "--no-figures", "--json", "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    m = json.loads(r.stdout)
    assert m["controller"] == "vdc" and m["gains_origin"].endswith("vdc_tuned.json") and m["status"] == "ok"


def test_output_to_a_closed_pipe_is_no_traceback(tmp_path):
    """The reader gone (``| head``, a pager quit) before the output: status 141 (SIGPIPE's),
    no traceback (it printed BrokenPipeError's and exited 1)."""
    p = subprocess.Popen([sys.executable, "-m", "eha_design", "simulate", "--case", "2", "--controller", "pid",
                          "--duration", "0.3", "--no-figures", "--out", str(tmp_path / "o")],
                         stdout=subprocess.PIPE, stderr=subprocess.PIPE, cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": str(ROOT)})
    p.stdout.close()  # before the command prints anything
    err = p.stderr.read().decode()
    assert p.wait(timeout=600) == 141, err
    assert "Traceback" not in err and "BrokenPipe" not in err, err
    assert (tmp_path / "o" / "metrics.json").is_file()  # the files were written before the output


@pytest.mark.parametrize("key, value, words", [
    ("L_e", 1e-12, "use --integrator ros3"),   # it left the piston still, rated ok
    ("V_e", 1e-9, "use --n-sub 88 or --integrator ros3"),  # it "diverged" at sample 8, no reason given
])
def test_a_plant_faster_than_the_integrator_is_refused(tmp_path, key, value, words):
    """A plant mode RK4's step cannot follow is bad input (its run would be the integrator's
    instability), named with the fix; the Rosenbrock option runs it."""
    f = tmp_path / "p.toml"
    f.write_text(builtin_plant().replace(**{key: value}).to_toml())
    line = _one_line_error(_cli("--case", 1, "--controller", "pid", "--plant", f, "--out", tmp_path / "o"))
    assert str(f) in line and "is beyond RK4 at 10 steps a sample" in line and words in line
    assert sorted(p.name for p in tmp_path.iterdir()) == ["p.toml"]
    from eha_design.sim.simulation import check_step

    check_step(builtin_plant().replace(**{key: value}), 1e-4, 10, "ros3")  # (L-stable: not checked)
    check_step(builtin_plant(), 1e-4, 10, "rk4")  # li2018: |h lambda| 0.50


def test_gains_made_for_another_plant_are_named(tmp_path):
    """Gains whose file records another plant than --plant get a warning naming both (PID and
    RSMC gains ran on another plant without a word); on their own plant, none."""
    gains = ROOT / "eha_design" / "data" / "pid_tuned.json"
    small = ROOT / "tests" / "data" / "small_eha.toml"
    r = _cli("--case", 2, "--controller", "pid", "--gains", gains, "--plant", small, "--duration", 0.3,
             "--no-figures", "--out", tmp_path / "a")
    assert r.returncode == 0, r.stderr
    assert f"warning: {gains}: the gains were made for plant li2018, not {small}" in r.stderr
    r = _cli("--case", 2, "--controller", "pid", "--gains", gains, "--duration", 0.3, "--no-figures",
             "--out", tmp_path / "b")
    assert r.returncode == 0 and "made for plant" not in r.stderr, r.stderr


def test_the_starting_gain_rule_is_named_and_a_flagged_run_points_to_tune(tmp_path):
    """On a plant of one's own without --gains: metrics.json names the rule that made the gains
    (it said "<python>"), and a flagged run says how to tune them."""
    f = tmp_path / "var.toml"
    f.write_text(builtin_plant().replace(m_e=80.0, A_e=5e-3, V_e=2.5e-4, F_c=400.0, F_s=600.0, i_max=80.0).to_toml())
    r = _cli("--case", 3, "--controller", "vdc", "--plant", f, "--no-figures", "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    m = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert m["gains_origin"] == f"the vdc starting-gain rule for {f}"
    assert (m["status"] != "ok") == ("eha-design tune --controller vdc --plant FILE" in r.stderr)


def test_what_passed_the_actuators_limits_is_noted(tmp_path):
    """Case 3's load on the small EHA is beyond the force its cylinder can make: the run says so
    (it blamed the controller alone), in metrics.json and on stderr; li2018's Case 2 notes nothing."""
    small = ROOT / "tests" / "data" / "small_eha.toml"
    r = _cli("--case", 3, "--controller", "pid", "--plant", small, "--no-figures", "--out", tmp_path / "a")
    assert r.returncode == 0, r.stderr
    notes = json.loads((tmp_path / "a" / "metrics.json").read_text())["limit_notes"]
    assert any("beyond the force P_max A_e" in n for n in notes), notes
    assert all(f"note: {n}" in r.stderr for n in notes)
    r = _cli("--case", 2, "--controller", "pid", "--duration", 0.3, "--no-figures", "--out", tmp_path / "b")
    assert json.loads((tmp_path / "b" / "metrics.json").read_text())["limit_notes"] == []


def test_modes_warns_of_projection_bounds_that_miss_the_plant(tmp_path):
    small = ROOT / "tests" / "data" / "small_eha.toml"
    r = subprocess.run([sys.executable, "-m", "eha_design", "modes", "--controller", "vdc", "--gains",
                        str(ROOT / "eha_design" / "data" / "vdc_tuned.json"), "--plant", str(small),
                        "--out", str(tmp_path / "m")], capture_output=True, text=True, cwd=ROOT,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert f"warning: plant {small}: m_e = 8 outside" in r.stderr, r.stderr


def test_a_run_off_the_default_integrator_says_its_figures_are_not_the_accurate_ones(tmp_path):
    """Seen: ros2 at 1 step gave Case 1's VDC 0.537 um "ok", against 2.892 um by RK4 x 10."""
    r = _cli("--case", 1, "--integrator", "ros2", "--n-sub", 1, "--duration", 0.02, "--no-figures",
             "--out", tmp_path / "o")
    assert r.returncode == 0, r.stderr
    assert "note: the plant was integrated by ros2 x 1, not the default rk4 x 10" in r.stderr


def test_a_flagged_run_names_its_rating_once_and_each_flag_in_its_own_words(tmp_path):
    """Each flag was prefixed by the run's status: a saturation and a tracking miss read
    "warning: chattering: ..." (Case 5 cut to 10 ms)."""
    r = _cli("--case", 5, "--duration", 0.01, "--no-figures", "--out", tmp_path / "o")
    warns = [ln for ln in r.stderr.splitlines() if ln.startswith("warning: ")]
    assert r.returncode == 0 and len(warns) == 1, r.stderr
    status = json.loads((tmp_path / "o" / "metrics.json").read_text())
    assert warns[0].startswith(f"warning: rated {status['status']}, not a controller to deploy: ")
    assert all(words in warns[0] for words in status["flags"]) and len(status["flags"]) > 1

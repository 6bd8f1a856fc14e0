"""Input files that are not text: a one-line error and exit 2 from every reader (plant,
design, gains), nothing written."""

import subprocess
import sys

import pytest


@pytest.mark.parametrize("args, what", [
    (["simulate", "--case", "1", "--controller", "pid", "--plant", "{f}"], "plant file"),
    (["verify", "--design", "{f}"], "design file"),
    (["simulate", "--case", "1", "--controller", "pid", "--gains", "{f}"], "gains file"),
])
def test_binary_input_file_exits_2(tmp_path, args, what):
    f = tmp_path / "bin.toml"
    f.write_bytes(bytes([0x8a, 0xff, 0x00, 0xfe]) * 50)  # not UTF-8
    out = tmp_path / "out"
    cmd = [a.format(f=f) for a in args] + (["--out", str(out)] if args[0] == "simulate" else [])
    r = subprocess.run([sys.executable, "-m", "eha_design", *cmd], capture_output=True, text=True)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    assert r.stderr.strip().splitlines() == [f"eha-design: error: {f}: not a text file (the {what} must be UTF-8)"]
    assert not out.exists()


# --- output paths: refused before any work, nothing written ---------------------------------
import os  # noqa: E402
from pathlib import Path  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
AS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
#: root writes into a chmod-read-only folder: the read-only case cannot be staged as root
#: (the checker's write probe, not only os.access, decides there).
READ_ONLY_SKIP = pytest.mark.skipif(AS_ROOT, reason="root writes into read-only folders")
#: The work each command would start; the tests replace them so that reaching one fails.
WORK = ("eha_design.sim.simulation.simulate_closed_loop", "eha_design.sim.simulation.simulate_open_loop",
        "eha_design.tuning.tuner.tune", "eha_design.vdc.documents.render_derivations", "eha_design.report.writer.write_report",
        "eha_design.analysis.bound.tracking_bound", "eha_design.analysis.causal.causal_reference",
        "eha_design.export.consistent.make_consistent")


@pytest.fixture
def no_work(monkeypatch):
    """Any of :data:`WORK` called fails the test: an input error must come first.

    Every module is imported before any is patched: a module first imported while another's
    function is patched binds the patch for good (``from ..sim.simulation import
    simulate_closed_loop`` in the tuner), and a later test in the same worker (the README's
    example, which tunes) then ran into it."""
    import importlib

    targets = [(importlib.import_module(module), name) for module, name in (d.rsplit(".", 1) for d in WORK)]
    for dotted, (module, name) in zip(WORK, targets):
        def started(*a, _name=dotted, **k):
            raise AssertionError(f"{_name} started before the input was refused")

        monkeypatch.setattr(module, name, started)


def _main_exit_2(argv, capsys):
    from eha_design.cli import main

    assert main([str(a) for a in argv]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("eha-design: error: "), lines
    return lines[0]


#: Commands writing a folder of outputs (``--out DIR``), cut short; none reaches its work.
FOLDER_COMMANDS = {
    "simulate": ["simulate", "--case", "1", "--controller", "pid", "--duration", "0.01"],
    "derive": ["derive"],
    "report": ["report", "--duration", "0.01", "--no-export"],
    "bound": ["bound", "--case", "1", "--controller", "pid", "--duration", "0.01"],
    "causal": ["causal", "--case", "1", "--controller", "pid", "--duration", "0.01"],
    "export": ["export", "--gains", ROOT / "eha_design" / "data" / "vdc_tuned.json", "--target", "c",
               "--duration", "0.01"],
}
#: Commands writing one file: (arguments, the option naming it).
FILE_COMMANDS = {
    "simulate --csv": (["simulate", "--duration", "0.01"], "--csv"),
    "tune": (["tune", "--controller", "pid", "--max-iter", "1", "--cases", "1"], "--out"),
}


def _stage(tmp_path, kind):
    """A bad output path of class ``kind`` and the file that must survive it untouched."""
    old = tmp_path / "old.txt"
    old.write_text("old")
    if kind == "existing file":
        return old, old
    if kind == "parent is a file":
        return old / "sub" / "x", old
    if kind == "existing folder":
        return tmp_path, old
    if kind == "name too long":  # (an OSError traceback from Path.exists)
        return tmp_path / ("x" * 300), old
    if kind == "name too long below a new folder":  # (ENOENT first: the run made new/, then failed)
        return tmp_path / "new" / ("x" * 300) / "sub", old
    if kind == "read-only folder":
        ro = tmp_path / "ro"
        ro.mkdir()
        ro.chmod(0o555)
        return ro / "x", old
    raise ValueError(kind)


@pytest.mark.parametrize("kind", ["existing file", "parent is a file", "name too long",
                                  "name too long below a new folder",
                                  pytest.param("read-only folder", marks=READ_ONLY_SKIP)])
@pytest.mark.parametrize("command", list(FOLDER_COMMANDS))
def test_bad_out_folder_is_refused_before_work(tmp_path, capsys, no_work, command, kind):
    out, old = _stage(tmp_path, kind)
    msg = _main_exit_2([*FOLDER_COMMANDS[command], "--out", out], capsys)
    assert f"--out {out}" in msg
    assert old.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir() if p.name != "ro") == ["old.txt"]


@pytest.mark.parametrize("kind", ["existing folder", "parent is a file", "name too long",
                                  "name too long below a new folder",
                                  pytest.param("read-only folder", marks=READ_ONLY_SKIP)])
@pytest.mark.parametrize("command", list(FILE_COMMANDS))
def test_bad_out_file_is_refused_before_work(tmp_path, capsys, no_work, command, kind):
    args, option = FILE_COMMANDS[command]
    out, old = _stage(tmp_path, kind)
    msg = _main_exit_2([*args, option, out], capsys)
    assert f"{option} {out}" in msg
    assert old.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir() if p.name != "ro") == ["old.txt"]


@pytest.mark.parametrize("argv", [["simulate", "--case", "1", "--out", ""], ["causal", "--case", "1", "--out", ""],
                                  ["tune", "--controller", "pid", "--out", ""], ["export", "--target", "c", "--out", " "]])
def test_an_empty_path_option_is_refused(capsys, no_work, argv):
    """``--out ''`` (an unset shell variable) wrote into the current folder."""
    from eha_design.cli import main

    with pytest.raises(SystemExit) as stop:  # (argparse's exit, as for any bad argument)
        main(argv)
    assert stop.value.code == 2 and "argument --out: is empty; give a path" in capsys.readouterr().err


def test_write_probe_catches_what_os_access_allows(tmp_path, monkeypatch):
    """A folder that os.access calls writable but where no file can be made (read-only
    mount, root on a read-only folder) is refused by the probe."""
    from eha_design import io
    from eha_design.errors import OutputError
    from eha_design.io import check_output_file, check_output_folder

    def refuse(*a, **k):
        raise OSError(30, "Read-only file system")

    monkeypatch.setattr(io, "_create", refuse)
    for check in (check_output_folder, check_output_file):
        with pytest.raises(OutputError, match="cannot write in .*Read-only file system"):
            check(tmp_path / "x", "--out x")


@pytest.mark.parametrize("argv", [
    ["simulate", "--case", "1", "--controller", "pid", "--out", "{old}"],
    ["simulate", "--duration", "0.01", "--csv", "{old}/x.csv"],
])
def test_bad_output_path_one_line_from_the_command(tmp_path, argv):
    """The real command: exit 2, one line, no traceback (timeout only a hang guard)."""
    old = tmp_path / "old.txt"
    old.write_text("old")
    r = subprocess.run([sys.executable, "-m", "eha_design", *(a.format(old=old) for a in argv)],
                       capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 2 and "Traceback" not in r.stderr and r.stdout == ""
    assert len(r.stderr.strip().splitlines()) == 1 and str(old) in r.stderr
    assert old.read_text() == "old"


# --- bounded work -----------------------------------------------------------------------------
@pytest.mark.parametrize("argv, words", [
    (["simulate", "--duration", "60.5"], "duration = 60.5 s is longer than the 60 s"),
    (["simulate", "--case", "1", "--n-sub", "101", "--out", "{tmp}/o"], "--n-sub = 101 must be an integer in 1..100"),
    (["simulate", "--voltage", "1e9", "--csv", "{tmp}/o.csv"], "--voltage = 1e+09 V is beyond the plant's u_max = 270 V"),
    (["simulate", "--case", "1", "--controller", "pid", "--voltage", "50", "--out", "{tmp}/o"],
     "--voltage is the open loop's step"),
    (["tune", "--max-iter", "1001", "--out", "{tmp}/g.json"], "max_iter = 1001 must be at most 1000"),
    (["tune", "--robust", "17", "--out", "{tmp}/g.json"], "robust = 17 must be at most 16"),
    (["tune", "--noise-seeds", "17", "--out", "{tmp}/g.json"], "noise_seeds = 17 must be at most 16"),
    (["bound", "--case", "1", "--controller", "pid", "--max-iter", "2001"], "max_iter = 2001 must be an integer in 1..2000"),
    (["causal", "--case", "1", "--controller", "pid", "--horizon", "501"], "MPC horizon = 501 must be an integer in 1..500"),
])
def test_work_beyond_the_bounds_is_bad_input(tmp_path, capsys, no_work, argv, words):
    msg = _main_exit_2([a.format(tmp=tmp_path) for a in argv], capsys)
    assert words in msg
    assert list(tmp_path.iterdir()) == []


def test_bounds_are_documented_where_they_are_stated():
    """Each bound of eha_design.limits is in its command's --help and the README's table."""
    from eha_design import limits
    from eha_design.cli import build_parser

    sub = next(a for a in build_parser()._actions if a.dest == "command").choices
    readme = (ROOT / "README.md").read_text()
    for command, option, value in [("simulate", "--duration", f"{limits.MAX_DURATION_S:g}"),
                                   ("simulate", "--n-sub", limits.MAX_N_SUB),
                                   ("tune", "--max-iter", limits.MAX_TUNE_ITER),
                                   ("tune", "--robust", limits.MAX_ROBUST),
                                   ("tune", "--noise-seeds", limits.MAX_NOISE_SEEDS),
                                   ("bound", "--max-iter", limits.MAX_BOUND_ITER),
                                   ("causal", "--horizon", limits.MPC_HORIZON_MAX),
                                   ("montecarlo", "--samples", limits.MAX_MC_SAMPLES),
                                   ("montecarlo", "--workers", limits.MAX_MC_WORKERS),
                                   ("montecarlo", "--chunk", limits.MAX_MC_CHUNK)]:
        action = next(a for a in sub[command]._actions if option in a.option_strings)
        assert f"at most {value}" in action.help, (command, option)
        row = next(line for line in readme.splitlines() if line.startswith(f"| `{command} ") and option in line)
        assert f"{value}" in row.rsplit("` | ", 1)[1], (command, option)  # the description cell


# --- absurd but well-formed input: one line naming the file and the key ----------------------
def _vdc_gains_with(**changes):
    import json

    data = json.loads((ROOT / "eha_design" / "data" / "vdc_default.json").read_text())
    for k, v in changes.items():
        (data if k == "options" else data["gains"])[k] = v
    return json.dumps(data)


def _plant_with(**changes):
    from eha_design import builtin_plant

    return builtin_plant().replace(**changes).to_toml()


#: class of bad input -> (file name, its text, arguments ({f}: the file), words the line must hold)
ABSURD_FILES = {
    "projection bounds a > b": (
        "ab.json", _vdc_gains_with(a_m_e=100.0, b_m_e=10.0),
        ["simulate", "--case", "1", "--controller", "vdc", "--gains", "{f}"],
        ["gains.a_m_e = 100.0", "gains.b_m_e = 10.0"]),
    "projection bounds a = b": (
        "ab.json", _vdc_gains_with(a_m_e=10.0, b_m_e=10.0),
        ["export", "--gains", "{f}", "--target", "c", "--out", "{tmp}/x"], ["gains.a_m_e = 10.0", "gains.b_m_e"]),
    "bad options.derivatives": (
        "opt.json", _vdc_gains_with(options={"derivatives": "bogus"}),
        ["simulate", "--case", "1", "--controller", "vdc", "--gains", "{f}"], ["options.derivatives = 'bogus'"]),
    "misspelt option": (  # seen: ignored, the run built in the other derivative mode, rated ok
        "opt.json", _vdc_gains_with(options={"derivative": "exact"}),
        ["simulate", "--case", "1", "--controller", "vdc", "--gains", "{f}"],
        ["unknown key options.derivative", "did you mean options.derivatives?"]),
    "a design file saved with a byte-order mark": (
        "design.toml", "\ufeff" + (ROOT / "eha_design" / "data" / "design_eha5.toml").read_text(),
        ["verify", "--design", "{f}"], ["starts with a byte-order mark"]),
    "design bounds not numbers": (  # (was "need [a, b] with a < b")
        "design.toml", (ROOT / "eha_design" / "data" / "design_eha5.toml").read_text().replace(
            "bounds = [10.0,", 'bounds = ["10",', 1), ["verify", "--design", "{f}"], ["a = '10' is not a number"]),
    "duplicate gains key": (  # JSON keeps the last one, silently
        "dup.json", _vdc_gains_with()[:-1] + ', "controller": "pid"}',
        ["export", "--gains", "{f}", "--target", "c", "--out", "{tmp}/x"], ["key 'controller' is given twice"]),
    "nested gains JSON": ("deep.json", "[" * 100_000, ["simulate", "--case", "1", "--controller", "pid",
                                                       "--gains", "{f}"], ["nested too deeply", "gains file"]),
    "nested plant TOML": ("deep.toml", "x = " + "[" * 100_000, ["simulate", "--case", "1", "--controller", "pid",
                                                                "--plant", "{f}"], ["nested too deeply"]),
    "nested design TOML": ("deep.toml", "x = " + "[" * 100_000, ["verify", "--design", "{f}"],
                           ["nested too deeply", "design file"]),
    "nested sensors TOML": ("deep.toml", "x = " + "[" * 100_000, ["simulate", "--case", "1", "--controller", "pid",
                                                                  "--sensors", "{f}"], ["nested too deeply"]),
    "duplicate plant key": ("dup.toml", _plant_with() + "m_e = 5.0\n",
                            ["simulate", "--case", "1", "--controller", "pid", "--plant", "{f}"], ["key 'm_e'"]),
    "bad control_input": (
        "design.toml", (ROOT / "eha_design" / "data" / "design_eha5.toml").read_text().replace(
            'control_input = "u_e"', 'control_input = "zz"'), ["verify", "--design", "{f}"],
        ["control_input = 'zz'"]),
}


@pytest.mark.parametrize("kind", list(ABSURD_FILES))
def test_absurd_input_file_gives_one_line_naming_file_and_key(tmp_path, capsys, no_work, kind):
    name, text, args, words = ABSURD_FILES[kind]
    f = tmp_path / name
    f.write_text(text)
    msg = _main_exit_2([a.format(f=f, tmp=tmp_path) for a in args], capsys)
    assert str(f) in msg and all(w in msg for w in words), msg
    assert sorted(p.name for p in tmp_path.iterdir()) == [name]


@pytest.mark.parametrize("controller, change, key", [
    ("pid", {"m_e": 1e12}, "m_e"),      # no crossover meets the margins
    ("vdc", {"E_e": 1e300}, "E_e"),     # a derived starting gain underflows to 0
    ("vdc", {"E_e": 1e-300}, "E_e"),    # ... or overflows (a RuntimeWarning inside)
    ("rsmc", {"J_m": 1e300}, "J_m"),    # the linearisation is not finite
])
def test_absurd_plant_gives_one_line_naming_the_plant(tmp_path, controller, change, key):
    """The starting-gain rules fail on such plants: one line (no warning lines, no
    traceback) against the plant file and the key, not an internal gain."""
    plant = tmp_path / "plant.toml"
    plant.write_text(_plant_with(**change))
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "eha_design", "simulate", "--case", "1", "--controller", controller,
                        "--plant", str(plant), "--out", str(out)], capture_output=True, text=True, timeout=600,
                       env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert r.returncode == 2, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"eha-design: error: {plant}: "), lines
    assert f"{key} = {change[key]!r}" in lines[0] and "<python>" not in lines[0] and "np.float64" not in lines[0]
    assert not out.exists()


def test_a_folder_with_another_commands_run_is_refused(tmp_path, capsys, no_work):
    """simulate, bound and causal share trajectory.csv and their figures' names: a causal run
    into a bound's folder replaced the 13-minute bound's trajectory beside its bound.json."""
    (tmp_path / "bound.json").write_text("{}")
    msg = _main_exit_2([*FOLDER_COMMANDS["causal"], "--out", tmp_path], capsys)
    assert "holds a bound run (bound.json)" in msg and "this causal would replace" in msg
    assert sorted(p.name for p in tmp_path.iterdir()) == ["bound.json"]

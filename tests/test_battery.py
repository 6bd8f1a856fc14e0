"""The bad-input battery of issue 15 (``tools/battery.py``), a handful of cases of each class.

The cases and the promises checked (:func:`battery.judge`: exit status, the one error line
naming file, key and value, no traceback, no warning, the working directory and TMPDIR
unchanged, the previous result byte for byte) are the battery's own, imported from the
tool. Cases run in-process through :func:`eha_design.cli.main`; the signal cases need
processes of their own and run as the battery runs them.
The whole battery: ``python3 tools/battery.py --jobs 2`` (minutes).
"""

import importlib.util
import os
import sys
import tempfile
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "eha_design" / "data"


def _load_battery():
    spec = importlib.util.spec_from_file_location("eha_battery", ROOT / "tools" / "battery.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # its dataclasses look their module up
    spec.loader.exec_module(module)
    return module


battery = _load_battery()

#: class -> the cases run here: the issue's own cases and one of each kind of reader or path.
HANDFUL = {
    "malformed-files": ["plant: binary", "design: deep nesting", "gains: truncated", "sensors: duplicate key",
                        "spread: empty", "tune start: a folder", "plant: duplicate m_e"],
    "unknown-keys": ["plant key", "gain name", "design subsystem field", "sensors unknown field",
                     "spread unknown parameter"],
    "non-finite": ["plant m_e = nan", 'plant E_e = "inf"', "gains Kp_x = Infinity", "sensors noise = inf",
                   "simulate --duration nan", "design k = inf"],
    "nonpositive-physical": ["plant m_e = 0.0", "plant E_e = -1.0", "plant R_e = 0.0", "plant C_el = -1.0",
                             "tune: plant m_e = -1.0", "sensors noise = -1"],
    "absurd-plants": ["simulate pid m_e = 1e12", "simulate vdc E_e = 1e300", "tune pid m_e = 1e12"],
    "bad-gains": ["a_m_e > b_m_e", "options.derivatives bogus", "missing k1", "tune pid from all gains 1e30",
                  "export: a_m_e > b_m_e"],
    "bad-designs": ["control_input unknown", "huge power 0*9**9**9", "syntax error", "python code",
                    "mismatched balance (friction dropped)"],
    "bad-sensors": ["negative noise", "non-integer delay", "unknown signal", "huge delay"],
    "bad-arguments": ["simulate --case '6'", "montecarlo --case 'abc'", "open loop --duration 1e9",
                      "tune --max-iter 1001", "montecarlo --samples 100001", "causal --horizon 501"],
    "output-paths": ["simulate --out: existing file", "tune --out: under a file", "derive --out: unwritable parent",
                     "report --out: under a file", "simulate --csv: existing folder", "export --out: non-empty folder"],
    "unstable-designs": ["required velocity sign flipped (positive position feedback)", "shipped eha5 holds"],
    "signals": ["SIGTERM export --check while building", "SIGINT report while writing"],
    "minor": ["pid run into a vdc run's folder"],
}
#: Cases that need a process of their own (a signal sent mid-run).
SUBPROCESS = {"signals"}


def _cases(cls):
    by_name = {c.name: c for c in battery.CLASSES[cls]()}
    missing = [n for n in HANDFUL[cls] if n not in by_name]
    assert not missing, f"no such cases in class {cls}: {missing}"
    return [by_name[n] for n in HANDFUL[cls]]


def _in_process(case, tmp_path, capsys, monkeypatch):
    """The promises ``case`` breaks, run through ``main`` in a fresh working directory."""
    from eha_design.cli import main

    work, tmp = tmp_path / case.name.replace("/", "_"), tmp_path / (case.name.replace("/", "_") + ".tmp")
    work.mkdir()
    tmp.mkdir()
    ro_dirs = battery.stage(case, ROOT, work)
    try:
        monkeypatch.chdir(work)
        monkeypatch.setattr(tempfile, "tempdir", str(tmp))
        monkeypatch.setenv("TMPDIR", str(tmp))
        for argv in case.setup:  # the earlier run the case builds on
            assert main([battery._fill(a, DATA) for a in argv]) in case.setup_ok, argv
        before = battery.snapshot(work)
        capsys.readouterr()
        with warnings.catch_warnings(record=True) as caught:
            # what a fresh interpreter shows (its default filters)
            warnings.simplefilter("default")
            for category in (DeprecationWarning, PendingDeprecationWarning, ImportWarning, ResourceWarning):
                warnings.filterwarnings("ignore", category=category)
            try:
                rc = main([battery._fill(a, DATA) for a in case.argv])
            except SystemExit as exc:  # argparse's refusals
                rc = exc.code
        out = capsys.readouterr()
        failures = battery.judge(case, rc, out.out, out.err, work, before, tmp, DATA)
        failures += [f"warning: {w.category.__name__}: {w.message}" for w in caught]
        return failures
    finally:
        for d in ro_dirs:
            d.chmod(0o755)


@pytest.mark.parametrize("cls", list(HANDFUL))
def test_battery_class_holds(cls, tmp_path, capsys, monkeypatch):
    failures = {}
    for case in _cases(cls):
        if cls in SUBPROCESS:
            r = battery.run_case(case, ROOT, Path(os.environ["EHA_DESIGN_CACHE_DIR"]))
            assert r["status"] != "n/a", r
            found = r["failures"]
        else:
            found = _in_process(case, tmp_path, capsys, monkeypatch)
        if found:
            failures[case.name] = found
    assert not failures, failures


def test_every_class_has_cases_and_a_handful_here():
    assert set(HANDFUL) == set(battery.CLASSES)
    cases = battery.all_cases()
    assert len(cases) >= 150 and len({c.id for c in cases}) == len(cases)
    quick = battery.all_cases(quick=True)
    assert {c.cls for c in quick} == set(battery.CLASSES) - {"minor"}


def test_judge_catches_broken_promises(tmp_path):
    """The battery's checks can fail: each broken promise is named."""
    case = next(c for c in battery.CLASSES["bad-gains"]() if c.name == "a_m_e > b_m_e")
    (tmp_path / "w").mkdir()
    (tmp_path / "t").mkdir()
    (tmp_path / "w" / "g.json").write_text("old")
    before = battery.snapshot(tmp_path / "w")
    good = "eha-design: error: g.json: gains.a_m_e = 100.0 must be below gains.b_m_e = 10.0\n"
    judge = lambda rc, out, err: battery.judge(case, rc, out, err, tmp_path / "w", before, tmp_path / "t", DATA)
    assert judge(2, "", good) == []
    assert any("exit status 0" in f for f in judge(0, "", good))
    assert any("not one error line" in f for f in judge(2, "", good + "more\n"))
    assert any("lacks" in f for f in judge(2, "", "eha-design: error: bad gains\n"))
    assert any("traceback" in f for f in judge(2, "", "Traceback (most recent call last):\n" + good))
    assert any("warning" in f for f in judge(2, "", "x.py:3: RuntimeWarning: overflow\n" + good))
    assert any("stdout before" in f for f in judge(2, "tuning ...\n", good))
    (tmp_path / "w" / "o").mkdir()
    assert any("left in the working directory" in f for f in judge(2, "", good))
    (tmp_path / "w" / "o").rmdir()
    (tmp_path / "w" / "g.json").write_text("half")
    assert any("changed or removed" in f for f in judge(2, "", good))
    (tmp_path / "w" / "g.json").write_text("old")
    (tmp_path / "t" / "jit_tmp0.c").write_text("")
    assert any("TMPDIR" in f for f in judge(2, "", good))
    assert any("no exit" in f for f in judge(None, "", ""))

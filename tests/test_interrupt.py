"""Compiling runs leave nothing behind, finished or interrupted (SIGINT, SIGTERM)."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _env(tmp: Path) -> dict:
    # a private temporary folder: whatever the run leaves there is its own
    return {**os.environ, "TMPDIR": str(tmp), "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def test_a_compiled_run_leaves_no_compiler_files(tmp_path):
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    r = subprocess.run([sys.executable, "-m", "eha_design", "simulate", "--case", "1", "--controller", "pid",
                        "--duration", "0.05", "--out", "o"], cwd=work, env=_env(tmp), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    assert sorted(p.name for p in work.iterdir()) == ["o"]
    assert list(tmp.iterdir()) == []


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_an_interrupted_tune_keeps_the_previous_result_and_leaves_nothing(tmp_path, sig):
    work, tmp = tmp_path / "work", tmp_path / "tmp"
    work.mkdir()
    tmp.mkdir()
    previous = work / "g.json"
    previous.write_text("the previous result\n")
    p = subprocess.Popen([sys.executable, "-u", "-m", "eha_design", "tune", "--controller", "pid", "--cases", "1",
                          "--horizon", "0.2", "--max-iter", "200", "--out", "g.json"],
                         cwd=work, env=_env(tmp), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        seen = ""
        deadline = time.monotonic() + 600  # a hang guard only: nothing is asserted about time
        while "iter" not in seen and time.monotonic() < deadline and p.poll() is None:
            seen += p.stdout.readline()
        assert "iter" in seen, "the tuner never reached its iterations"
        p.send_signal(sig)
        _, err = p.communicate(timeout=120)
    finally:
        if p.poll() is None:
            p.kill()
    assert p.returncode == 130 and "interrupted" in err and "Traceback" not in err, err[-3000:]
    assert previous.read_text() == "the previous result\n"
    assert sorted(x.name for x in work.iterdir()) == ["g.json"]
    assert list(tmp.iterdir()) == []

"""The main job's report: every piece present, linked, and the export check run."""

import csv
import os
import re
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_report_quick(tmp_path):
    out = tmp_path / "rep"
    # a relative --out from another working directory, as a user types it
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    r = subprocess.run([sys.executable, "-m", "eha_design", "report", "--out", "rep", "--duration", "0.25"],
                       capture_output=True, text=True, cwd=tmp_path, env=env)
    assert r.returncode == 0, r.stderr[-2000:]
    md = (out / "report.md").read_text()
    assert "The proof holds" in md and "(28)" in md
    for link in re.findall(r"\]\(([^)]+)\)", md):
        assert (out / link).exists(), link  # every link resolves
    rows = list(csv.DictReader((out / "comparison.csv").open()))
    got = {(row["controller"], row["case"]) for row in rows}
    for c in ("vdc", "pid", "rsmc"):
        for n in "12345":
            assert (c, n) in got
    assert "**pass**" in md  # the C replay check ran and passed
    # Case 3 beside both causal LQ references, each with a number (not "diverged")
    for lm in ("spectrum", "persistent"):
        assert re.search(rf"\| causal LQ, {lm} load model \(rho [0-9.]+, q_v [0-9.]+[^)]*\) \| [0-9.]+ \|", md), lm
    # the VDC beside the reference on every case: a row each, with the VDC's own RMS error and
    # current from the table
    for n in (1, 2, 3, 4, 5):
        vdc = next(row for row in rows
                   if row["controller"] == "vdc" and row["case"] == str(n) and row["sensors"] == "typical")
        err, cur = float(vdc["rms_error_m"]) * 1e6, float(vdc["i_rms_A"])
        assert re.search(rf"^\| {n} \| {err:.4g} \| {cur:.4g} \| ", md, re.M), n
    # the dynamic stiffness: a row per frequency, each controller's figure beside the locked pump's
    from eha_design.analysis.stiffness import FREQUENCIES_HZ

    assert "### Dynamic stiffness" in md and "![dynamic stiffness](stiffness.png)" in md
    for f in FREQUENCIES_HZ:
        assert re.search(rf"^\| {f:g} \| [0-9.]+ \| [0-9.]+", md, re.M), f
    assert md.count("the load moves the piston most against the locked pump at") == 3
    assert "### Tracking frequency response" in md and md.count("-3 dB ") >= 3
    # the closed-loop modes: each controller's least damped loop mode, with its damping
    assert "### Closed-loop modes" in md and "![closed-loop modes](modes.png)" in md
    for label in ("VDC (adaptive)", "cascade PID", "sliding mode (RSMC)"):
        assert re.search(rf"^\| {re.escape(label)} \| [0-9.]+ \| [0-9.]+ \| .* \| [0-9.]+( \(Nyquist\))? \| [0-9.]+ \|$", md, re.M), label
    # the LQ held to the PID's current on Cases 1, 3, 5: a row each with the PID's figures from the table
    assert "### Error against current" in md and "![error against current](tradeoff.png)" in md
    for n in (1, 3, 5):
        pid = next(row for row in rows
                   if row["controller"] == "pid" and row["case"] == str(n) and row["sensors"] == "typical")
        err, cur = float(pid["rms_error_m"]) * 1e6, float(pid["i_rms_A"])
        assert re.search(rf"^\| {n} \| {err:.4g} \| {cur:.3g} \| {err / 3:.4g} \| ", md, re.M), n
    # why the error bursts: the piston-mode section, with the sweep's numbers for both plants
    from eha_design.analysis.piston_mode import piston_mode_sweep
    from eha_design.plant.params import builtin_plant

    assert "### Why the error bursts after every velocity reversal" in md
    assert piston_mode_sweep(builtin_plant()).summary() in md
    assert md.count("a mode grows for piston speeds") == 2  # nominal and Case 5 true plant
    # ... and the scheduled LQG's run on Case 1 beside the VDC's figure from the table
    vdc1 = next(row for row in rows if row["controller"] == "vdc" and row["case"] == "1" and row["sensors"] == "typical")
    m = re.search(r"reaches on Case 1 \(typical sensors\) ([0-9.e+-]+) um RMS, against the VDC's "
                  r"([0-9.e+-]+) um\. Its command: ([0-9.e+-]+) V RMS increments", md)
    assert m and m.group(2) == f"{float(vdc1['rms_error_m']) * 1e6:.3g}" and float(m.group(1)) > 0
    # the same run beside the LQ's table: the VDC's error as a multiple of it
    m2 = re.search(r"it reaches ([0-9.e+-]+) um on Case 1, rated [a-z]+: the VDC's error is ([0-9.e+-]+) times", md)
    assert m2 and m2.group(1) == m.group(1)
    # an interrupted or failed run must not touch an existing report: here a second run replaces it whole
    before = (out / "report.md").stat().st_mtime_ns
    r2 = subprocess.run([sys.executable, "-m", "eha_design", "report", "--out", str(out), "--duration", "0.21",
                         "--no-export"], capture_output=True, text=True)
    assert r2.returncode == 0 and (out / "report.md").stat().st_mtime_ns != before
    assert not (out / "vdc_c").exists()  # the new report, not a mixture of both


def test_report_bad_out(tmp_path):
    f = tmp_path / "file"
    f.write_text("x")
    r = subprocess.run([sys.executable, "-m", "eha_design", "report", "--out", str(f)], capture_output=True, text=True)
    assert r.returncode == 2 and "not a folder" in r.stderr and f.read_text() == "x"

"""``eha-design export``: bad input exits 2 with one line and writes nothing; good input works."""

import json
import shutil
from pathlib import Path

import pytest

from eha_design.cli import main

ROOT = Path(__file__).resolve().parents[1]
GAINS = ROOT / "eha_design" / "data" / "vdc_default.json"


def _bad(tmp_path, capsys, argv, match):
    out = tmp_path / "out"
    status = main(["export", *argv, "--out", str(out)] if "--out" not in argv else ["export", *argv])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2
    assert len(err) == 1 and err[0].startswith("eha-design: error:") and match in err[0], err
    assert not out.exists()
    assert [p.name for p in tmp_path.iterdir() if p.name.startswith(".")] == []  # no temporary leftovers


def test_missing_gains_file(tmp_path, capsys):
    _bad(tmp_path, capsys, ["--gains", str(tmp_path / "nope.json"), "--target", "c"], "cannot read")


def test_malformed_gains_file(tmp_path, capsys):
    f = tmp_path / "g.json"
    f.write_text("{not json")
    _bad(tmp_path, capsys, ["--gains", str(f), "--target", "c"], "not valid JSON")
    data = json.loads(GAINS.read_text())
    data["gains"]["k1"] = "fast"
    f.write_text(json.dumps(data))
    _bad(tmp_path, capsys, ["--gains", str(f), "--target", "c"], "gains.k1")


def test_gains_of_another_controller(tmp_path, capsys):
    from eha_design.controllers.gains import default_gains

    f = default_gains("pid").write(tmp_path / "pid.json")
    _bad(tmp_path, capsys, ["--gains", str(f), "--target", "c"], "'pid'")


def test_unknown_target_derivatives_case_plant(tmp_path, capsys):
    _bad(tmp_path, capsys, ["--gains", str(GAINS), "--target", "fortran"], "target = 'fortran'")
    _bad(tmp_path, capsys, ["--gains", str(GAINS), "--target", "c", "--derivatives", "sideways"], "sideways")
    _bad(tmp_path, capsys, ["--gains", str(GAINS), "--target", "c", "--cases", "1,9"], "9")
    _bad(tmp_path, capsys, ["--gains", str(GAINS), "--target", "c", "--plant", str(tmp_path / "p.toml")],
         "p.toml")


def test_derivative_mode_contradicting_the_gains_file(tmp_path, capsys):
    data = json.loads(GAINS.read_text())
    data["options"] = {"derivatives": "filter", "robust": True}
    f = tmp_path / "tuned.json"
    f.write_text(json.dumps(data))
    _bad(tmp_path, capsys, ["--gains", str(f), "--target", "c", "--derivatives", "exact"], "contradicts")


def test_a_gain_that_makes_the_initial_state_infinite(tmp_path, capsys, recwarn):
    """Seen: a NumPy warning, then "differs ... by nan", naming neither the file nor a gain."""
    data = json.loads((ROOT / "eha_design" / "data" / "vdc_tuned.json").read_text())  # (the shipped VDC's)
    data["gains"]["k1"] = 1e300
    f = tmp_path / "huge.json"
    f.write_text(json.dumps(data))
    status = main(["export", "--gains", str(f), "--target", "c", "--out", str(tmp_path / "out")])
    err = [line for line in capsys.readouterr().err.strip().splitlines() if not line.startswith("export: ")]
    assert status == 2 and len(err) == 1 and f"{f}: the controller's initial state is not finite" in err[0], err
    assert not (tmp_path / "out").exists()  # (the progress lines, "export: ...", aside)
    assert not [w for w in recwarn if issubclass(w.category, RuntimeWarning)]


def test_output_directory_not_empty_is_left_alone(tmp_path, capsys):
    out = tmp_path / "out"
    out.mkdir()
    (out / "mine.txt").write_text("keep")
    status = main(["export", "--gains", str(GAINS), "--target", "c", "--out", str(out)])
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and "not empty" in err[0]
    assert [p.name for p in out.iterdir()] == ["mine.txt"]


@pytest.mark.parametrize("target", ["c", "python"])
def test_export_with_check_in_exact_mode(tmp_path, capsys, monkeypatch, target):
    """A short recording (0.05 s) of the exact-derivative controller, built and replayed.
    ``--out`` relative, as a user types it (the C check program was once run by a path
    relative to the folder it runs in: a traceback)."""
    if target == "c" and shutil.which("cc") is None and shutil.which("gcc") is None:
        pytest.skip("no C compiler")
    monkeypatch.chdir(tmp_path)
    out = tmp_path / "lib"
    status = main(["export", "--gains", str(GAINS), "--target", target, "--derivatives", "exact",
                   "--duration", "0.05", "--out", "lib", "--check"])
    text = capsys.readouterr()
    assert status == 0, text.err
    assert "replay: command deviation" in text.out
    desc = json.loads((out / "eha_vdc_interface.json").read_text())
    assert desc["controller"]["options"]["derivatives"] == "exact"
    assert [v["samples"] for v in desc["vectors"]] == [501, 501]
    assert (out / ("eha_vdc.c" if target == "c" else "eha_vdc.py")).is_file()


def test_a_diverged_recording_is_a_failed_result_and_writes_nothing(tmp_path, capsys, monkeypatch):
    import dataclasses

    from eha_design.sim import simulation

    real = simulation.simulate_closed_loop

    def diverging(*args, **kwargs):
        return dataclasses.replace(real(*args, **kwargs), status="diverged", message="state not finite at sample 7")

    monkeypatch.setattr(simulation, "simulate_closed_loop", diverging)
    out = tmp_path / "lib"
    status = main(["export", "--gains", str(GAINS), "--target", "python", "--duration", "0.01", "--out", str(out)])
    err = capsys.readouterr().err
    assert status == 1 and "diverged" in err and "sample 7" in err
    assert not out.exists() and list(tmp_path.iterdir()) == []


def test_without_gains_the_shipped_vdc_is_exported(tmp_path, capsys):
    """``export`` without ``--gains`` exports the deployable VDC (it was required, and the README's
    example named the file by a path into the source tree)."""
    out = tmp_path / "c"
    assert main(["export", "--target", "python", "--cases", "1", "--duration", "0.05", "--out", str(out)]) == 0
    desc = json.loads((out / "eha_vdc_interface.json").read_text())
    assert desc["sources"]["gains"].endswith("vdc_tuned.json")

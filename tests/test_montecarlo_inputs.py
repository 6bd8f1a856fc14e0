"""``eha-design montecarlo``: an interrupt while the local cluster starts, spreads that can only
draw impossible plants (or sometimes draw one), and an --out folder that is not a campaign's."""

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from eha_design.cli import main
from eha_design.plant.params import builtin_plant
from eha_design.sim import montecarlo as mc

ROOT = Path(__file__).resolve().parents[1]
CLI_ARGS = ["montecarlo", "--case", "1", "--duration", "0.03", "--controller", "pid",
            "--samples", "4", "--chunk", "2", "--seed", "3"]


# --- defect A: a Ctrl-C while the local cluster starts ------------------------------------------
def _group_alive(pgid: int) -> bool:
    """Whether a process of group ``pgid`` still runs (zombies aside: a container's init may
    never reap an orphan)."""
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except (OSError, IndexError):
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":
            return True
    return False


def test_ctrl_c_while_the_local_cluster_starts_stops_the_campaign(tmp_path):
    """A process group's SIGINT sent once the cluster's scratch folder exists (it is made
    just before the cluster starts, with SIGINT ignored for the workers' sake): status 130,
    no traceback, no campaign folder (no chunk was finished), nothing left running."""
    scratch_root = tmp_path / "tmp"  # a private TMPDIR: the scratch folder is the marker
    scratch_root.mkdir()
    out = tmp_path / "mc"
    env = {**os.environ, "TMPDIR": str(scratch_root),
           "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    # long enough (old code: tens of seconds) that it cannot finish before the signal lands
    cmd = [sys.executable, "-c", "from eha_design.cli import run; run()", "montecarlo", "--case", "1",
           "--duration", "0.2", "--controller", "pid", "--samples", "64", "--chunk", "4",
           "--workers", "1", "--out", str(out)]
    proc = subprocess.Popen(cmd, env=env, cwd=tmp_path, start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 180  # (a loaded machine imports slowly)
        while not any(scratch_root.glob("eha_design_dask_*")):
            if proc.poll() is not None or time.monotonic() > deadline:
                _, err = proc.communicate()
                pytest.fail(f"the cluster did not start (status {proc.returncode}): {err}")
            time.sleep(0.005)
        if proc.poll() is not None:
            pytest.skip("the campaign ended before the interrupt could be sent")
        os.killpg(proc.pid, signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=300)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    if proc.returncode == 130 and "chunk 1/" in stderr:
        pytest.skip("the interrupt arrived after a chunk was finished, not while the cluster started")
    # the old code ignored this Ctrl-C: the campaign ran to its end, status 0
    assert proc.returncode == 130, (proc.returncode, stdout, stderr)
    assert "eha-design: interrupted" in stderr and "Traceback" not in stderr, stderr
    assert not out.exists()
    # the workers and the interrupt's watcher are gone with the command
    deadline = time.monotonic() + 60
    while _group_alive(proc.pid) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = _group_alive(proc.pid)
    if left:
        os.killpg(proc.pid, signal.SIGKILL)
    assert not left, "processes of the command's group outlived it"
    assert not list(scratch_root.iterdir())  # the workers' scratch folder removed too


# --- defect B: spreads that draw impossible plants ----------------------------------------------
@pytest.fixture(scope="module")
def pid():
    from eha_design.controllers import get_controller, shipped_gains

    plant = builtin_plant()
    ctrl = get_controller("pid", sensors="typical")
    gains = shipped_gains("pid", plant)
    return plant, dict(zip(ctrl.gain_names, gains.vector(ctrl.gain_names)))


def _campaign(pid, spread, samples=6, seed=0):
    from eha_design.controllers.sensors import load_sensors
    from eha_design.sim.cases import get_case

    plant, gains = pid
    return mc.Campaign(get_case(1).truncated(0.03), "pid", gains, load_sensors("typical"), plant,
                       spread, samples, seed=seed, chunk=2)


IMPOSSIBLE_SPREADS = [  # (only impossible plants, or a mean outside the domain: the file is wrong)
    ('[m_e]\ndist = "normal"\nmean = -30\nstd = 0\n', ("[m_e] mean = -30", "must be positive")),
    ('[B_e]\ndist = "normal"\nmean = -1.5\nrel_std = 0.1\n', ("[B_e] mean = -1.5", ">= 0")),
    # the friction's factor 0 at the low end makes the (positive) Stribeck velocity 0
    ('[F_c]\ndist = "uniform"\nlow = 0.0\nhigh = 10.0\ntogether = ["alpha"]\n', ("alpha = 0.0", "F_c = 0.0")),
]


@pytest.mark.parametrize("text, named", IMPOSSIBLE_SPREADS)
def test_a_spread_outside_the_parameters_domain_exit_2_one_line(tmp_path, capsys, text, named):
    f = tmp_path / "spread.toml"
    f.write_text(text)
    out = tmp_path / "out"
    assert main([*CLI_ARGS, "--workers", "1", "--spread", str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(f) in err[0] and all(n in err[0] for n in named), err
    assert not out.exists()


def test_invalid_plants_are_not_the_controllers_failures(pid, tmp_path):
    """A range that crosses a rule between parameters (b_n above the nominal b_p = 0.5) draws
    some plants that cannot be built: rows of their own, left out of the probabilities; the
    other samples' divergence (an absurd bulk modulus) still counts."""
    plant = pid[0]
    spread = mc.parse_spread({"E_e": {"dist": "uniform", "low": plant.E_e * 1e5, "high": plant.E_e * 1e6},
                              "b_n": {"dist": "uniform", "low": -1.0, "high": 1.0}}, plant)
    c = _campaign(pid, spread)
    rows = mc.run_campaign(c, tmp_path / "mc").rows
    invalid = [r for r in rows if r["b_n"] >= plant.b_p]
    assert 0 < len(invalid) < len(rows)  # (seed 0: both kinds)
    assert all(r["status"] == "invalid_plant" and "b_n < b_p" in r["message"] for r in invalid)
    assert all(r["status"] == "diverged" for r in rows if r not in invalid)
    s = mc.summarise(c, rows)
    n_valid = len(rows) - len(invalid)
    assert s["invalid_plants"] == {"count": len(invalid), "of": len(rows)}
    for key in ("failure_probability", "divergence_probability"):
        assert (s[key]["count"], s[key]["of"], s[key]["p"]) == (n_valid, n_valid, 1.0)
        assert s[key]["wilson95"] == list(mc.wilson_interval(n_valid, n_valid))
    assert s["worst_sample"]["status"] == "diverged"
    from eha_design.report.campaign import markdown_section

    report = markdown_section(s, [], None)
    assert "Invalid plants" in report and f": {len(invalid)}/{len(rows)}." in report


def test_a_spread_that_gives_no_valid_plant_is_refused_before_the_campaign(pid):
    """Every draw of b_n in [0.6, 0.9] crosses b_p = 0.5: a campaign of invalid rows alone and a
    failure probability of 0/0. Refused when the campaign is made, naming the rule."""
    spread = mc.parse_spread({"b_n": {"dist": "uniform", "low": 0.6, "high": 0.9}}, pid[0])
    with pytest.raises(mc.SpreadError, match="none of the first 6 drawn plants keeps the plant's rules.*b_n < b_p"):
        _campaign(pid, spread)
    some = mc.parse_spread({"b_n": {"dist": "uniform", "low": -1.0, "high": 1.0}}, pid[0])
    assert _campaign(pid, some).samples == 6  # some valid, some not: a campaign


# --- defect C: --out into a folder that is not a campaign's -------------------------------------
def test_out_into_an_unrelated_folder_is_refused(tmp_path, capsys):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "notes.txt").write_text("someone's notes\n")
    assert main([*CLI_ARGS, "--workers", "1", "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(out) in err[0] and "notes.txt" in err[0] and "not empty" in err[0], err
    assert [p.name for p in out.iterdir()] == ["notes.txt"]


def test_which_folders_a_campaign_takes(pid, tmp_path):
    c = _campaign(pid, mc.default_spread(pid[0]), samples=2)
    (tmp_path / "empty" / "chunks").mkdir(parents=True)  # (an empty chunks/: nothing to mix in)
    assert mc.check_campaign_folder(c, tmp_path / "empty") is False
    assert mc.check_campaign_folder(c, tmp_path / "missing") is False
    mc.run_campaign(c, tmp_path / "earlier")
    assert mc.check_campaign_folder(c, tmp_path / "earlier") is True  # a restart
    bad = tmp_path / "bad"
    bad.mkdir()
    (bad / "campaign.json").write_text("[1, 2]\n")  # JSON, but no campaign's record
    with pytest.raises(mc.OutputError, match="not a campaign record"):
        mc.check_campaign_folder(c, bad)
    (bad / "campaign.json").unlink()
    (bad / "chunks").write_text("a file where the chunks' folder goes\n")
    with pytest.raises(mc.OutputError, match="not empty"):
        mc.check_campaign_folder(c, bad)

"""Monte-Carlo campaigns (eha_design.sim.montecarlo, eha_design.sim.batch, ``eha-design montecarlo``).

Kept cheap: the PID controller (no SymPy derivation per worker) on the first 30 ms of
Case 1, a few samples; the batches run in CasADi's VM (the campaign is below the JIT
threshold), which gives the same numbers as the compiled loop.
"""

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eha_design.cli import main
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.sensors import load_sensors
from eha_design.limits import MAX_MC_SAMPLES
from eha_design.plant.params import builtin_plant
from eha_design.sim import montecarlo as mc
from eha_design.sim.batch import simulate_batch
from eha_design.sim.cases import FRICTION_GROUP, ROBUST_RANGES, get_case
from eha_design.sim.metrics import compute_metrics
from eha_design.sim.simulation import simulate_closed_loop

ROOT = Path(__file__).resolve().parents[1]
DURATION = 0.03
CLI_ARGS = ["montecarlo", "--case", "1", "--duration", str(DURATION), "--controller", "pid",
            "--samples", "4", "--chunk", "2", "--seed", "3"]


@pytest.fixture(scope="module")
def pid():
    plant = builtin_plant()
    ctrl = get_controller("pid", sensors="typical")
    gains = shipped_gains("pid", plant)
    return plant, ctrl, dict(zip(ctrl.gain_names, gains.vector(ctrl.gain_names)))


def _campaign(pid, seed=0, samples=4, spread=None, case=1, duration=DURATION):
    plant, _, gains = pid
    return mc.Campaign(get_case(case).truncated(duration), "pid", gains, load_sensors("typical"), plant,
                       spread or mc.default_spread(plant), samples, seed=seed, chunk=2)


def test_default_spread_is_the_uncertain_plants_ranges(pid):
    plant = pid[0]
    spread = mc.default_spread(plant)
    assert [d.name for d in spread.distributions] == list(ROBUST_RANGES)
    for d in spread.distributions:
        lo, hi = ROBUST_RANGES[d.name]
        assert d.kind == "loguniform"
        assert (d.a, d.b) == (getattr(plant, d.name) * lo, getattr(plant, d.name) * hi)
    # one factor moves the whole friction law, as in the robust tuner
    values = spread.draw(plant, np.random.default_rng(5))
    factors = {n: values[n] / getattr(plant, n) for n in FRICTION_GROUP}
    assert len(set(np.round(list(factors.values()), 12))) == 1
    assert factors["F_c"] != 1.0


@pytest.mark.parametrize("jit", [False, True], ids=["mapped chunks", "C sample loop"])
def test_batch_runs_are_the_single_runs(pid, jit):
    plant, ctrl, gains = pid
    case = get_case(5).truncated(DURATION)  # the true plant given as is, the case's factors not on top
    plants = [case.true_plant(plant), plant.replace(m_e=plant.m_e * 1.2)]
    batch = simulate_batch(ctrl, plants, case, list(gains.values()), plant, [3, 4], size=3, jit=jit)
    lean = simulate_batch(ctrl, plants, case, list(gains.values()), plant, [3, 4], size=3, jit=jit,
                          readings=False, logs="final")
    free = mc._without_true_plant(case)
    for traj, small, p, seed in zip(batch, lean, plants, [3, 4]):
        # against the virtual machine's single run: both paths are its numbers to the bit
        one = simulate_closed_loop(ctrl, p, free, list(gains.values()), plant_nominal=plant, seed=seed, jit=False)
        assert traj.status == one.status == small.status == "ok"
        np.testing.assert_array_equal(traj.x, one.x)
        np.testing.assert_array_equal(traj.u, one.u)
        np.testing.assert_array_equal(traj.readings, one.readings)
        assert one.extra and all(np.array_equal(traj.extra[k], v) for k, v in one.extra.items())
        # the campaign's lean record: the same states and command, each log's final value
        np.testing.assert_array_equal(small.x, one.x)
        np.testing.assert_array_equal(small.u, one.u)
        assert small.readings is None and {k: v[-1] for k, v in one.extra.items()} == {k: v[0] for k, v in small.extra.items()}
    assert not np.array_equal(batch[0].x, batch[1].x)


def test_same_seed_same_table_other_seed_differs(pid, tmp_path):
    runs = {}
    for name, seed in (("a", 0), ("b", 0), ("c", 1)):
        c = _campaign(pid, seed)
        r = mc.run_campaign(c, tmp_path / name)
        runs[name] = mc.table_text(r.columns, r.rows)
    assert runs["a"] == runs["b"]
    assert runs["a"] != runs["c"]
    rows_a = runs["a"].splitlines()[1:]
    assert len(rows_a) == 4 and len(set(rows_a)) == 4  # every sample its own plant and noise


def test_a_sample_is_reproducible_on_its_own(pid, tmp_path):
    plant, ctrl, gains = pid
    c = _campaign(pid, seed=7)
    row = mc.run_campaign(c, tmp_path).rows[3]
    values, noise_seed = c.draw(3)
    assert row["noise_seed"] == noise_seed and all(row[k] == v for k, v in values.items())
    traj = simulate_closed_loop(ctrl, plant.replace(**values), mc._without_true_plant(c.case), list(gains.values()),
                                plant_nominal=plant, seed=noise_seed, jit=False)
    m = compute_metrics(traj, c.case, "pid", plant.replace(**values))
    assert (row["rms_error_m"], row["max_abs_error_m"], row["status"]) == (m.rms_error_m, m.max_abs_error_m, m.status)


def test_diverging_and_failing_samples_are_rows(pid, tmp_path):
    plant = pid[0]
    # a bulk modulus 1e5 times the nominal: the oil's stiffness leaves RK4's stability region
    absurd = mc.parse_spread({"E_e": {"dist": "uniform", "low": plant.E_e * 1e5, "high": plant.E_e * 1e6}}, plant)
    r = mc.run_campaign(_campaign(pid, spread=absurd), tmp_path / "d")
    assert [x["status"] for x in r.rows] == ["diverged"] * 4
    assert all("not finite" in x["message"] and x["rms_error_m"] is None for x in r.rows)
    s = mc.summarise(_campaign(pid, spread=absurd), r.rows)
    assert s["divergence_probability"]["count"] == 4 and s["rms_error_m"] is None
    assert s["worst_sample"]["sample"] == 0
    # a normal draw that makes a mass negative: the plant cannot be built, the row says why
    # (an invalid plant, not the controller's failure: tests/test_montecarlo_inputs.py)
    negative = mc.parse_spread({"m_e": {"dist": "normal", "mean": plant.m_e, "std": 100 * plant.m_e}}, plant)
    r = mc.run_campaign(_campaign(pid, spread=negative), tmp_path / "f")
    bad = [x for x in r.rows if x["m_e"] <= 0]
    assert bad and all(x["status"] == mc.STATUS_INVALID for x in bad)
    assert all("m_e" in x["message"] and "must be positive" in x["message"] for x in bad)


def test_wilson_interval():
    lo, hi = mc.wilson_interval(0, 20)
    assert lo == 0.0 and 0.1 < hi < 0.2  # rule of three: ~3/20
    lo, hi = mc.wilson_interval(10, 20)
    assert lo < 0.5 < hi and abs((lo + hi) / 2 - 0.5) < 1e-12
    assert mc.wilson_interval(0, 1000)[0] == 0.0 and mc.wilson_interval(1000, 1000)[1] == 1.0
    lo, hi = mc.wilson_interval(5, 1000)
    assert lo < 0.005 < hi and hi - lo < 0.01


BAD_SPREADS = [
    ('[m_ee]\ndist = "uniform"\nlow = 1.0\nhigh = 2.0\n', "m_ee"),
    ('[m_e]\ndist = "uniform"\nlo = 1.0\nhigh = 2.0\n', "'lo'"),
    ('[m_e]\ndist = "uniform"\nlow = -1.0\nhigh = 2.0\n', "-1.0"),
    ('[m_e]\ndist = "uniform"\nlow = nan\nhigh = 2.0\n', "nan"),
    ('[m_e]\ndist = "gauss"\nstd = 1.0\n', "gauss"),
    ('[m_e]\ndist = "normal"\nrel_std = -0.1\n', "rel_std"),
    ('[E_e]\ndist = "loguniform"\nfactor_low = 0.0\nfactor_high = 2.0\n', "factor_low"),
    ('[m_e]\ndist = "uniform"\nlow = 3.0\nhigh = 2.0\n', "above"),
    ('[F_c]\ndist = "uniform"\nrel = 0.1\ntogether = ["F_ss"]\n', "F_ss"),
    ('m_e = 3.0\n', "m_e"),
    ('[m_e\n', "TOML"),
]


@pytest.mark.parametrize("text, named", BAD_SPREADS)
def test_bad_spread_file_exit_2_one_line_nothing_written(tmp_path, capsys, text, named):
    f = tmp_path / "spread.toml"
    f.write_text(text)
    out = tmp_path / "out"
    assert main([*CLI_ARGS, "--spread", str(f), "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and str(f) in err[0] and named in err[0], err
    assert not out.exists()


@pytest.mark.parametrize("args, named", [
    (["--samples", "0"], "--samples 0"),
    (["--samples", str(MAX_MC_SAMPLES + 1)], "MAX_MC_SAMPLES"),
    (["--controller", "lqr"], "'lqr'"),
    (["--chunk", "0"], "--chunk 0"),
    (["--workers", "0"], "--workers 0"),
])
def test_bad_input_exit_2_one_line_nothing_written(tmp_path, capsys, args, named):
    out = tmp_path / "out"
    assert main([*CLI_ARGS, *args, "--out", str(out)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and named in err[0], err
    assert not out.exists()


def test_unwritable_out_exit_2(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("x")
    assert main([*CLI_ARGS, "--out", str(blocker / "mc")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is a file" in err[0], err


# --- the command on Dask ----------------------------------------------------------------------
@pytest.fixture(scope="module")
def reference(pid, tmp_path_factory):
    """The command's campaign (CLI_ARGS) run by the library in this process: its folder."""
    out = tmp_path_factory.mktemp("mc") / "reference"
    c = _campaign(pid, seed=3)
    r = mc.run_campaign(c, out)
    (out / "results.csv").write_text(mc.table_text(r.columns, r.rows))
    return out


@pytest.fixture(scope="module")
def local_run(reference, tmp_path_factory):
    """The command on its own local cluster, into a copy of the reference campaign whose
    second chunk is lost (an interrupted campaign): (folder, stdout, stderr, first chunk's mtime)."""
    out = tmp_path_factory.mktemp("mc") / "local"
    shutil.copytree(reference, out)
    (out / "chunks" / "chunk_00001.csv").unlink()
    (out / "results.csv").unlink()
    kept = (out / "chunks" / "chunk_00000.csv").stat().st_mtime_ns
    import contextlib
    import io

    # (capsys is function-scoped: a module fixture captures by hand)
    so, se = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(so), contextlib.redirect_stderr(se):
        status = main([*CLI_ARGS, "--out", str(out), "--workers", "1"])
    assert status == 0, se.getvalue()
    return out, so.getvalue(), se.getvalue(), kept


def test_restart_computes_only_the_missing_chunk(reference, local_run):
    out, stdout, stderr, kept = local_run
    assert "1 of 2 chunks already finished" in stderr and "(2 computed now" in stdout
    assert "a local cluster of 1 workers" in stderr
    assert (out / "chunks" / "chunk_00000.csv").stat().st_mtime_ns == kept
    # the chunk computed on the cluster completes the table as the uninterrupted run has it
    assert (out / "results.csv").read_text() == (reference / "results.csv").read_text()


def test_command_writes_the_outputs(local_run):
    out = local_run[0]
    rows = mc.read_table(out / "results.csv")
    assert [r["sample"] for r in rows] == [0, 1, 2, 3]
    s = json.loads((out / "summary.json").read_text())
    assert s["samples"] == 4 and sum(s["status_counts"].values()) == 4
    rms = sorted(r["rms_error_m"] for r in rows)
    assert s["rms_error_m"]["max"] == rms[-1] and rms[0] <= s["rms_error_m"]["q05"] <= s["rms_error_m"]["q95"]
    for p in s["campaign"]["spread"]:
        assert (out / f"rms_vs_{p}.png").stat().st_size > 1000
    assert (out / "hist_rms.png").stat().st_size > 1000
    assert "Failure probability" in (out / "report.md").read_text()
    assert sorted(p.name for p in (out / "chunks").iterdir()) == ["chunk_00000.csv", "chunk_00001.csv"]
    assert not [p for p in out.rglob("*.tmp")]


def test_other_arguments_into_the_same_folder_are_refused(reference, tmp_path, capsys):
    out = tmp_path / "other"
    shutil.copytree(reference, out)
    before = {p: p.read_bytes() for p in out.rglob("*") if p.is_file()}
    assert main([*[a if a != "3" else "4" for a in CLI_ARGS], "--out", str(out)]) == 2  # --seed 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "other arguments" in err[0] and "seed" in err[0], err
    assert {p: p.read_bytes() for p in out.rglob("*") if p.is_file()} == before


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _dask(*args) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}
    return subprocess.Popen([str(Path(sys.executable).parent / "dask"), *args], env=env,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)


def test_scheduler_and_worker_started_by_hand_give_the_same_table(reference, tmp_path, capsys):
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    procs = []
    try:
        procs.append(_dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard"))
        procs.append(_dask("worker", address, "--nthreads", "1", "--nworkers", "1", "--no-dashboard"))
        out = tmp_path / "sched"
        assert main([*CLI_ARGS, "--scheduler", address, "--out", str(out)]) == 0
        assert f"scheduler {address}" in capsys.readouterr().err
        assert (out / "results.csv").read_text() == (reference / "results.csv").read_text()
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in reversed(procs):
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def test_an_interrupted_campaign_keeps_its_finished_chunks_and_completes(pid, reference, tmp_path):
    out = tmp_path / "interrupted"
    c = _campaign(pid, seed=3)

    def interrupt(line):  # Ctrl-C as the first chunk is reported
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        mc.run_campaign(c, out, progress=interrupt)
    assert sorted(p.name for p in out.rglob("*") if p.is_file()) == ["campaign.json", "chunk_00000.csv"]
    lines = []
    r = mc.run_campaign(c, out, progress=lines.append)
    assert r.computed == 2 and lines[0].startswith("1 of 2 chunks already finished")
    assert mc.table_text(r.columns, r.rows) == (reference / "results.csv").read_text()


def test_a_campaign_interrupted_before_its_first_chunk_leaves_nothing(pid, tmp_path, monkeypatch):
    """Ctrl-C before any chunk is kept: no folder (it kept new/mc/campaign.json alone, which
    then refused other arguments); a resumed campaign keeps its record."""
    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(mc, "run_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        mc.run_campaign(_campaign(pid, seed=5), tmp_path / "new" / "mc")
    assert list(tmp_path.iterdir()) == []
    monkeypatch.undo()
    c = _campaign(pid, seed=5)
    mc.run_campaign(c, tmp_path / "mc", progress=lambda line: None)
    (tmp_path / "mc" / "chunks" / "chunk_00001.csv").unlink()  # one chunk to redo
    monkeypatch.setattr(mc, "run_chunk", interrupted)
    with pytest.raises(KeyboardInterrupt):
        mc.run_campaign(c, tmp_path / "mc")
    assert sorted(p.name for p in (tmp_path / "mc").rglob("*") if p.is_file()) == ["campaign.json", "chunk_00000.csv"]

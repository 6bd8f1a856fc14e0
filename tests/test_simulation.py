"""Open-loop simulation against an independent stiff SciPy reference (Radau)."""

import subprocess
import sys

import numpy as np
import pytest
from scipy.integrate import solve_ivp

import reference_plant
from eha_design import PlantParams, builtin_plant
from eha_design.sim.simulation import simulate_open_loop
from eha_design.sim.trajectory import CSV_HEADER


def _radau(plant, voltage, t_eval):
    # rtol 1e-8 is 1000x tighter than the 1e-4 asserted below; tighter (1e-9) changes the
    # reference by < 1e-8 relative here, so the comparison measures our integrator.
    scale = np.array([plant.stroke, 0.1, plant.P_max / 10, 100.0, 10.0])
    sol = solve_ivp(reference_plant.rhs, (0.0, t_eval[-1]), np.zeros(5), method="Radau",
                    t_eval=t_eval, args=(voltage, plant), rtol=1e-8, atol=1e-10 * scale)
    assert sol.status == 0
    return sol.y.T


@pytest.mark.parametrize("which", ["li2018", "small"])
def test_open_loop_matches_radau(which, small_plant_file):
    plant = builtin_plant() if which == "li2018" else PlantParams.from_toml(small_plant_file)
    tr = simulate_open_loop(plant, 20.0, 0.2)
    assert tr.status == "ok"
    ref = _radau(plant, 20.0, tr.t)
    rel = np.max(np.abs(tr.x - ref), axis=0) / np.max(np.abs(ref), axis=0)
    assert np.all(rel <= 1e-4), rel
    assert np.max(np.abs(ref[:, 0])) > 1e-4  # the piston did move: a real comparison


def test_voltage_inside_dead_zone_does_nothing():
    tr = simulate_open_loop(builtin_plant(), 0.4, 0.05)
    assert np.all(tr.x == 0.0)


def test_cli_writes_csv(tmp_path):
    out = tmp_path / "out.csv"
    r = subprocess.run([sys.executable, "-m", "eha_design", "simulate", "--controller", "open-loop",
                        "--voltage", "20", "--duration", "0.5", "--csv", str(out)],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    lines = out.read_text().splitlines()
    assert lines[0] == ",".join(CSV_HEADER)
    assert len(lines) == 1 + 5001
    last = np.array(lines[-1].split(","), dtype=float)
    assert last[0] == pytest.approx(0.5) and last[6] == 20.0 and last[1] > 0


def test_accumulate_in_chunks_is_one_accumulation_to_the_bit():
    # a long accumulation is evaluated CHUNK samples at a time (building it whole cost
    # 7.4 s for the export's replay); the state is carried across chunks and the last one
    # is padded: the same numbers as one mapaccum, here over a state that is output 1
    import casadi as ca

    from eha_design.sim.simulation import CHUNK, accumulate

    x, u, p = ca.SX.sym("x", 2), ca.SX.sym("u", 2), ca.SX.sym("p")
    x_next = ca.vertcat(x[0] + 0.01 * ca.sin(x[1] * p) + u[0], 0.99 * x[1] + ca.tanh(x[0]) * u[1])
    f = ca.Function("f", [x, u, p], [x[0] * x[1] + u[1], x_next, ca.exp(-x[0] ** 2)])
    n = 2 * CHUNK + 57  # not a multiple of the chunk
    rng = np.random.default_rng(3)
    U, x0, pv = rng.standard_normal((2, n)) * 0.1, np.array([0.3, -0.2]), 1.7
    whole = f.mapaccum("whole", n, [0], [1]).call([x0, U, pv])
    got = accumulate(f, x0, [U], [pv], acc_out=1)
    assert len(got) == 3
    for a, b in zip(got, whole):
        assert a.shape == (b.size1(), n)
        assert np.array_equal(a, np.asarray(b))
    assert np.ptp(got[1][0]) > 0.1  # the state moved: the carry between chunks is tested


def test_csv_text_is_every_value_at_ten_significant_digits():
    """The CSV, however it is formatted, holds each logged value as ``f"{v:.10g}"``, row by
    row in the header's columns (the extra columns after the state's)."""
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.sim.cases import get_case
    from eha_design.sim.simulation import simulate_closed_loop

    plant = builtin_plant()
    ctrl = get_controller("pid", sensors="typical")
    tr = simulate_closed_loop(ctrl, plant, get_case(3).truncated(0.01), shipped_gains("pid", plant))
    lines = tr.to_csv_text().splitlines()
    assert lines[0].split(",") == list(CSV_HEADER) + list(tr.extra)
    cols = [tr.t, *tr.x.T, tr.u, tr.x_ref, tr.F_load, *tr.extra.values()]
    assert len(lines) == 1 + len(tr.t)
    for k, line in enumerate(lines[1:]):
        assert line.split(",") == [f"{c[k]:.10g}" for c in cols], k

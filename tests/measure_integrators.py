"""Measure the plant integrators of eha_design.sim.simulation: cost and accuracy (issue 17).

    PYTHONPATH=. python3 tests/measure_integrators.py [--refs DIR] [--quick]

Prints one table: per integrator x steps per sample, the compiled closed loop's cost
(VDC, Case 1, typical sensors, 2 s: median of ``--repeat`` runs, round-robin over the
methods, us per sample), the instruction
counts of the plant's per-sample map and of the loop step, and the largest deviation from
the reference (:mod:`reference_loop`: the package's controller and sensors, the hand-written
plant integrated between samples by DOP853 at rtol 1e-10) over Cases 1-5 with VDC and PID
on li2018 and Cases 1, 2, 4 on the small EHA (tests/data/small_eha.toml): of the metrics
(relative) and of the states (relative to each state's range). Ideal sensors by default
(``--sensors typical``: the quantisers amplify any difference, see ``--help``), noise seed
0. And the open loop (20 V from rest for 0.2 s on both plants) against Radau at rtol 1e-10.
The references are computed once (minutes each) and kept in ``--refs``. Asserts nothing;
not collected by pytest.
"""

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))

from reference_loop import reference_closed_loop  # noqa: E402

from eha_design import PlantParams, builtin_plant  # noqa: E402
from eha_design.cli.common import controller_and_gains  # noqa: E402
from eha_design.sim.cases import get_case  # noqa: E402
from eha_design.sim.metrics import compute_metrics  # noqa: E402
from eha_design.sim.simulation import (  # noqa: E402
    closed_loop_step_function,
    compiled_loop_step,
    plant_sample_function,
    run_chunked,
    simulate_closed_loop,
    simulate_open_loop,
)

METHODS = [("rk4", 10), ("rk4", 5), ("rk4", 3), ("ros2", 1), ("ros2", 2), ("ros3", 1), ("ros3", 2),
           ("ros3p", 1), ("ros3p", 2)]
METRICS = ("rms_error_m", "max_abs_error_m", "peak_voltage_V", "peak_current_A", "peak_pressure_Pa",
           "du_rms_V", "i_rms_A")
SMALL = Path(__file__).parent / "data" / "small_eha.toml"


def runs(quick: bool):
    li, small = builtin_plant(), PlantParams.from_toml(SMALL)
    for plant, label, cases in ((li, "li2018", (1, 2, 3, 4, 5)), (small, "small", (1, 2, 4))):
        for n in cases:
            for name in ("vdc", "pid"):
                case = get_case(n)
                if quick:
                    case = case.truncated(min(case.duration, case.window_start + 0.1))
                yield plant, label, case, name


def open_loop_reference(plant, voltage, duration, Ts=1e-4):
    """The exact plant (the CasADi plant function, evaluated numerically) from rest under
    ``voltage``, by SciPy's Radau at rtol 1e-10, at the sample instants."""
    from scipy.integrate import solve_ivp

    from eha_design.numeric.functions import plant_function, plant_jacobian_function

    f, jac, pv = plant_function(False), plant_jacobian_function(), np.asarray(plant.as_vector())
    n = int(round(duration / Ts))
    scale = np.array([plant.stroke, 0.1, plant.P_max / 10, 100.0, 10.0])
    sol = solve_ivp(lambda t, s: np.asarray(f(s, voltage, 0.0, pv)).ravel(), (0, n * Ts), np.zeros(5),
                    method="Radau", rtol=1e-10, atol=1e-13 * scale, t_eval=np.arange(n + 1) * Ts,
                    jac=lambda t, s: np.asarray(jac(s, voltage, 0.0, pv)[0]))
    assert sol.status == 0, sol.message
    return sol.y.T


def deviation(tr, ref_x, ref_u, case, plant, name):
    """``(max metric deviation (relative), max state deviation (of range))`` of ``tr`` from the reference."""
    from dataclasses import replace

    m = compute_metrics(tr, case, name, case.true_plant(plant)).to_dict()
    r = compute_metrics(replace(tr, x=ref_x, u=ref_u), case, name, case.true_plant(plant)).to_dict()
    if tr.diverged:
        return np.inf, np.inf
    dm = max(abs(m[k] / r[k] - 1) for k in METRICS if r[k])
    ds = float(np.max(np.max(np.abs(tr.x - ref_x), axis=0) / np.ptp(ref_x, axis=0)))
    return dm, ds


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--refs", type=Path, default=Path("/tmp/eha_integrator_refs"))
    ap.add_argument("--quick", action="store_true", help="each case cut to its window start + 0.1 s")
    ap.add_argument("--repeat", type=int, default=3)
    ap.add_argument("--sensors", default="ideal",
                    help="sensor profile of the accuracy runs (default ideal: the typical profile's "
                    "quantisers turn any last-bit difference into a quantum's, whatever the integrator)")
    ap.add_argument("--no-cost", action="store_true", help="skip the timing")
    ap.add_argument("--cost-only", action="store_true", help="only the timing")
    args = ap.parse_args()
    args.refs.mkdir(parents=True, exist_ok=True)
    li = builtin_plant()

    # --- cost: VDC Case 1, typical sensors, 2 s ------------------------------------------------
    ctrl, gains, _ = controller_and_gains("vdc", None, li, None, "typical")
    case = get_case(1)
    g = np.asarray(gains.vector(ctrl.gain_names))
    from eha_design.controllers.sensors import load_sensors, noise_inputs
    from eha_design.sim.simulation import initial_loop_state

    R, F = case.reference.T, case.F_load[None, :]
    W = noise_inputs(case.n_samples + 1, 0)
    q = np.asarray(li.as_vector())
    z0 = initial_loop_state(ctrl, load_sensors("typical"), case.x0, F[0, 0], R[:, 0], g, q, W[:, 0])
    methods = [] if args.no_cost else METHODS
    steps = {m: compiled_loop_step(ctrl, m[1], "typical", m[0]) for m in methods}
    for step in steps.values():  # warm: the chunked accumulation is built on first use
        run_chunked(step, z0, R, F, F, W, g, q, q)
    times = {m: [] for m in methods}
    for _ in range(args.repeat):  # round-robin: a change of the machine's load hits every method
        for m in methods:
            t0 = time.perf_counter()
            run_chunked(steps[m], z0, R, F, F, W, g, q, q)
            times[m].append(time.perf_counter() - t0)
    cost = {}
    for integ, n_sub in methods:
        n_pl = plant_sample_function(case.Ts, n_sub, False, integ).n_instructions()
        n_loop = closed_loop_step_function(ctrl, n_sub, sensors="typical", integrator=integ).n_instructions()
        cost[(integ, n_sub)] = (statistics.median(times[(integ, n_sub)]) / (case.n_samples + 1) * 1e6, n_pl, n_loop)
        print(f"cost {integ} x {n_sub}: {cost[(integ, n_sub)][0]:.2f} us/sample", file=sys.stderr, flush=True)
    if args.cost_only:
        for m in methods:
            print(f"{m[0] + ' x ' + str(m[1]):12s} {cost[m][0]:10.2f} us/sample {cost[('rk4', 10)][0] / cost[m][0]:6.2f}x "
                  f"instructions plant {cost[m][1]}, loop {cost[m][2]}")
        return 0

    # --- open loop: 20 V from rest for 0.2 s, against Radau at rtol 1e-10 ---------------------
    open_dev = {}
    for plant, label in ((li, "li2018"), (PlantParams.from_toml(SMALL), "small")):
        ref = open_loop_reference(plant, 20.0, 0.2)
        for integ, n_sub in METHODS:
            tr = simulate_open_loop(plant, 20.0, 0.2, n_sub=n_sub, integrator=integ)
            dev = float(np.max(np.max(np.abs(tr.x - ref), axis=0) / np.ptp(ref, axis=0)))
            open_dev[(integ, n_sub)] = max(open_dev.get((integ, n_sub), 0.0), dev)

    # --- accuracy ------------------------------------------------------------------------------
    worst = {m: [0.0, 0.0, ""] for m in METHODS}
    lines = []
    for plant, label, case, name in runs(args.quick):
        ctrl, gains, _ = controller_and_gains(name, None, plant, None, args.sensors)
        tag = f"{label}_case{case.number}_{case.n_samples}_{name}_{args.sensors}"
        f = args.refs / f"{tag}.npz"
        if f.is_file():
            d = np.load(f)
            X, U = d["x"], d["u"]
        else:
            t0 = time.perf_counter()
            X, U = reference_closed_loop(ctrl, plant, case, gains, sensors=args.sensors, jit=True)
            np.savez(f, x=X, u=U)
            print(f"reference {tag}: {time.perf_counter() - t0:.0f} s", file=sys.stderr, flush=True)
        row = []
        for integ, n_sub in METHODS:
            tr = simulate_closed_loop(ctrl, plant, case, gains, n_sub=n_sub, sensors=args.sensors, integrator=integ)
            dm, ds = deviation(tr, X, U, case, plant, name)
            row.append(f"{dm:.1e}/{ds:.1e}")
            w = worst[(integ, n_sub)]
            if dm > w[0]:
                w[0], w[2] = dm, tag
            w[1] = max(w[1], ds)
        lines.append(f"{tag:28s} " + " ".join(f"{r:>17s}" for r in row))
        print(lines[-1], file=sys.stderr, flush=True)

    print("per run (metric dev / state dev):  " + " ".join(f"{i + ' x' + str(n):>17s}" for i, n in METHODS))
    print("\n".join(lines))
    print()
    cost = cost or {m: (np.nan, 0, 0) for m in METHODS}
    base = cost[("rk4", 10)][0]
    print(f"{'integrator':12s} {'us/sample':>10s} {'vs rk4x10':>9s} {'instr plant':>11s} {'instr loop':>10s} "
          f"{'open loop':>10s} {'max metric dev':>14s} {'max state dev':>13s}  worst run (metrics)")
    for m in METHODS:
        us, n_pl, n_loop = cost[m]
        dm, ds, tag = worst[m]
        print(f"{m[0] + ' x ' + str(m[1]):12s} {us:10.2f} {base / us:8.2f}x {n_pl:11d} {n_loop:10d} "
              f"{open_dev[m]:10.1e} {dm * 100:13.4f}% {ds:13.2e}  {tag}")
    print("open loop: max state deviation (of range), 20 V from rest for 0.2 s, li2018 and small, vs Radau "
          "rtol 1e-10; metric dev: relative, over " + ", ".join(METRICS) + "; state dev: of each state's range")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""The benchmark suite of ``eha-design bench``: one function per pipeline step."""

from __future__ import annotations

import sys
import time
from typing import Callable

from .timing import Timing, time_runs


def bench_verify(repeat: int = 5) -> Timing:
    """Full verification of the default design (derivation, proof, errata), SymPy cache cleared."""
    import sympy as sp

    from ..vdc.design import load_design
    from ..vdc.errata import compute_errata
    from ..vdc.verification import verify

    def run() -> None:
        compute_errata(verify(load_design()))

    return time_runs("verify (default design, incl. errata)", run, repeat,
                     setup=sp.core.cache.clear_cache, note="SymPy cache cleared before each run")


def bench_simulate(repeat: int = 5) -> Timing:
    """Closed-loop Case 1 (2 s, 20000 samples at 10 kHz) with VDC (shipped gains, ideal
    sensors): :func:`simulate_closed_loop` in CasADi's VM and compiled (its default; the
    first run, which compiles or loads the cache, reported apart), and a SciPy ``solve_ivp``
    + NumPy loop of the same controller and plant (timed on 0.02 s, scaled)."""
    import numpy as np
    from scipy.integrate import solve_ivp

    from ..sim.cases import get_case
    from ..controllers import get_controller
    from ..controllers import shipped_gains
    from ..controllers.gains import build_options
    from ..numeric.functions import plant_function
    from ..plant.params import builtin_plant
    from ..sim.simulation import simulate_closed_loop

    plant = builtin_plant()
    gains = shipped_gains("vdc", plant)
    ctrl = get_controller("vdc", **build_options(gains))
    case = get_case(1)
    g = np.asarray(gains.vector(ctrl.gain_names))
    q = np.asarray(plant.as_vector())
    if simulate_closed_loop(ctrl, plant, case, g, jit=False).diverged:  # also the warm-up (builds functions)
        raise RuntimeError("the benchmark run diverged; the shipped gains do not fit this build")
    t_vm = time_runs("vm", lambda: simulate_closed_loop(ctrl, plant, case, g, jit=False), repeat)
    # What simulate runs: the step and its chunk compiled (from the cache once filled).
    t0 = time.perf_counter()
    simulate_closed_loop(ctrl, plant, case, g)
    compile_s = time.perf_counter() - t0
    t_jit = time_runs("jit", lambda: simulate_closed_loop(ctrl, plant, case, g), repeat)
    # RK4 with 3 sub-steps changes Case 1's RMS error by 0.01 % against 10 (measured):
    # the coarsest step that still tracks the stiff friction mode.
    simulate_closed_loop(ctrl, plant, case, g, n_sub=3)
    t_jit3 = time_runs("jit3", lambda: simulate_closed_loop(ctrl, plant, case, g, n_sub=3), repeat)
    c0 = ctrl.initial_state(q, g, np.zeros(6), case.reference[0])
    # SciPy: the plant by solve_ivp (RK45, rtol 1e-8) between samples, the controller per sample.
    f = plant_function()
    n = 200
    def scipy_loop() -> None:
        x, c = np.zeros(5), c0.copy()
        for k in range(n):
            u, c_next, _ = ctrl.step(c, np.append(x, case.F_load[k]), case.reference[k], g, q)
            u = float(u)
            sol = solve_ivp(lambda t, s: np.asarray(f(s, u, case.F_load[k], q)).ravel(), (0, case.Ts), x,
                            rtol=1e-8, atol=1e-12)
            x, c = sol.y[:, -1], np.asarray(c_next).ravel()
    t_sp = time_runs("scipy", scipy_loop, max(1, repeat // 2))
    sp_full = t_sp.median * case.n_samples / n
    rt = case.duration
    return Timing("simulate (VDC, Case 1, 2 s)", t_jit.runs,
                  f"JIT-compiled loop {t_jit.median * 1e3:.1f} ms = {rt / t_jit.median:.0f}x real time "
                  f"(n_sub 10; first run, compile or cache load included, {compile_s:.1f} s); with n_sub 3 {t_jit3.median * 1e3:.1f} ms = "
                  f"{rt / t_jit3.median:.0f}x; CasADi VM {t_vm.median:.2f} s = {rt / t_vm.median:.1f}x; "
                  f"SciPy solve_ivp + NumPy loop ~{sp_full:.0f} s (measured on 0.02 s) = "
                  f"{sp_full / t_jit.median:.0f}x slower than the JIT loop")


def bench_export_step(repeat: int = 5) -> Timing:
    """ns per controller step: exported C (-O2) beside the Python paths (eha_design.export)."""
    from .export_step import bench_export

    return bench_export(repeat=repeat)


def bench_loop(repeat: int = 5) -> Timing:
    """simulate's closed loop per sample beside its C floor (controller + plant step)."""
    from .loop_floor import bench_loop as run

    return run(repeat=repeat)


def bench_tune(repeat: int = 1) -> Timing:
    """Tuning VDC over cases 1-4 with --robust 3 (IPOPT, exact gradients), then SciPy
    Nelder-Mead on the same objective given the same wall time; the cost each reaches.

    VDC runs with filter derivatives: with exact (model-based) derivatives the mismatched
    robust plants chatter and the loop's sensitivities explode (start gradients up to 1e37
    per decade, measured), so no gradient-based tuner can use them; in filter mode every
    (case, plant) gradient is of order 1."""
    import numpy as np
    from scipy.optimize import minimize

    from ..plant.params import builtin_plant
    from ..tuning.tuner import TuningConfig, build_problem, tune

    plant = builtin_plant()
    cfg = TuningConfig(controller="vdc", cases=(1, 2, 3, 4), robust=3, max_iter=30, derivatives="filter")
    runs = []
    for k in range(repeat):
        # Minutes per run: say where it stands (stderr, so the figures on stdout stay clean).
        print(f"  tune run {k + 1}/{repeat} ...", file=sys.stderr, flush=True)
        r = tune(cfg, plant)
        runs.append(r.wall_time_s)
        print(f"  tune run {k + 1}/{repeat}: {r.wall_time_s:.1f} s, cost {r.cost_start:.3f} -> {r.cost_final:.3f}",
              file=sys.stderr, flush=True)
    prob = build_problem(cfg, plant)
    f = prob.terms_function(cfg.horizon)
    budget = float(np.median(runs))
    print(f"  Nelder-Mead for {budget:.0f} s ...", file=sys.stderr, flush=True)
    t0 = time.perf_counter()
    best = [np.inf]

    def obj(x: np.ndarray) -> float:
        if time.perf_counter() - t0 > budget:
            raise StopIteration
        c, peak = (np.asarray(v).ravel() for v in f(np.clip(x, prob.lbx, prob.ubx)))
        val = float(np.mean(c)) + 1e3 * max(0.0, float(peak[0]) - 1.0)
        val = val if np.isfinite(val) else 1e9
        best[0] = min(best[0], val if peak[0] <= 1.0 else np.inf)
        return val

    try:
        minimize(obj, prob.x0, method="Nelder-Mead", options={"maxiter": 10**6})
    except StopIteration:
        pass
    if r.ok:
        gv = np.asarray(r.gains.vector(prob.controller.gain_names))
        x_ipopt = np.log10(gv[[prob.controller.gain_names.index(n) for n in prob.names]])
        c_ipopt = float(np.asarray(f(x_ipopt)[0]).mean())
    else:
        c_ipopt = float("nan")
    return Timing("tune (VDC filter mode, cases 1-4, robust 3)", tuple(runs),
                  f"IPOPT: status {r.status}, cost {r.cost_start:.3f} -> {c_ipopt:.3f} (mean log10 normalised MSE); "
                  f"Nelder-Mead in the same {budget:.0f} s: best feasible cost {best[0]:.3f}")


def bench_cache(repeat: int = 3) -> Timing:
    """The on-disk cache: compiling the shipped VDC's closed-loop step cold (a fresh cache
    folder each run) against loading it from the cache, and the controller's construction
    built against stored."""
    import os
    import shutil
    import tempfile

    from ..controllers import get_controller, shipped_gains
    from ..controllers.gains import build_options
    from ..numeric import vdc_step, vdc_stored
    from ..numeric.cache import ENV_DIR, compiled
    from ..sim.simulation import closed_loop_step_function

    folder = tempfile.mkdtemp(prefix="eha_design_bench_cache_")
    before = os.environ.get(ENV_DIR)
    os.environ[ENV_DIR] = folder  # before anything builds (registering the VDC reads the cache)
    try:
        gains = shipped_gains("vdc")
        def fresh_controller():
            vdc_stored.vdc_functions.cache_clear()
            vdc_step.build_vdc_step.cache_clear()
            return get_controller("vdc", sensors="typical", **build_options(gains))

        def empty_cache():
            shutil.rmtree(folder, ignore_errors=True)
            vdc_stored.vdc_functions.cache_clear()
            vdc_step.build_vdc_step.cache_clear()

        t_build = time_runs("build", fresh_controller, repeat, setup=empty_cache)
        t_stored = time_runs("stored", fresh_controller, repeat, setup=vdc_stored.vdc_functions.cache_clear)
        step = closed_loop_step_function(fresh_controller())
        t_cold = time_runs("cold", lambda: compiled(step), repeat, setup=lambda: shutil.rmtree(folder + "/jit", True))
        t_hit = time_runs("cached", lambda: compiled(step), repeat)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
        if before is None:
            os.environ.pop(ENV_DIR, None)
        else:
            os.environ[ENV_DIR] = before
    return Timing("cache (shipped VDC, typical sensors)", t_hit.runs,
                  f"loop step compiled cold {t_cold.median:.2f} s, from the cache {t_hit.median * 1e3:.0f} ms "
                  f"(C generation and hashing included); controller built {t_build.median:.2f} s, "
                  f"stored {t_stored.median * 1e3:.0f} ms")


def bench_simulate_command(repeat: int = 3) -> Timing:
    """``eha-design simulate --case 1 --controller vdc`` from the shell, files included: the
    first run fills the cache (reported apart), the timed runs find it warm."""
    import os
    import subprocess
    import tempfile

    out = tempfile.mkdtemp(prefix="eha_design_bench_sim_")
    cmd = [sys.executable, "-m", "eha_design", "simulate", "--case", "1", "--controller", "vdc", "--out", out]

    def run() -> None:
        subprocess.run(cmd, check=True, capture_output=True, env=os.environ.copy())

    try:
        first = time_runs("first", run, 1)
        warm = time_runs("warm", run, repeat)
    finally:
        import shutil

        shutil.rmtree(out, ignore_errors=True)
    return Timing("simulate command (Case 1, VDC, warm cache, files included)", warm.runs,
                  f"first run (fills the cache if it was empty) {first.median:.2f} s")


def bench_tune_command(repeat: int = 3) -> Timing:
    """``eha-design tune --controller vdc`` (the default cases) and the same with ``--robust 3``
    from the shell, warm cache (a first untimed run of each fills it): the tuner's wall times
    as a user meets them, process start, validation and the gains file included."""
    import os
    import shutil
    import subprocess
    import tempfile

    folder = tempfile.mkdtemp(prefix="eha_design_bench_tune_")
    # --allow-worse: the wall time is the benchmark, whatever the validation's verdict (without
    # it a result that validates worse than the start exits 1, as it should for a user)
    base = [sys.executable, "-m", "eha_design", "tune", "--controller", "vdc", "--allow-worse"]

    def command(extra: list[str]) -> Callable[[], None]:
        out = os.path.join(folder, "gains.json")

        def run() -> None:
            done = subprocess.run(base + extra + ["--out", out], capture_output=True, text=True,
                                  env=os.environ.copy())
            if done.returncode != 0:
                last = (done.stderr.strip().splitlines() or ["(no message)"])[-1]
                raise RuntimeError(f"bench tune-command: `tune {' '.join(extra)}` exited {done.returncode}: {last}")
        return run

    try:
        timings = {}
        for label, extra in (("nominal", []), ("robust 3", ["--robust", "3"])):
            print(f"  tune {label}: a first run fills the cache ...", file=sys.stderr, flush=True)
            command(extra)()
            print(f"  tune {label}: {repeat} timed run(s) ...", file=sys.stderr, flush=True)
            timings[label] = time_runs(label, command(extra), repeat)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    robust = timings["robust 3"]
    return Timing("tune --controller vdc (default cases, warm cache, from the shell)", timings["nominal"].runs,
                  f"with --robust 3: median {robust.median:.1f} s ({', '.join(f'{t:.1f}' for t in robust.runs)})")


def bench_montecarlo(repeat: int = 1, samples: int = 96, duration: float | None = None) -> Timing:
    """Monte-Carlo throughput: campaigns of ``samples`` runs of Case 1 (2 s; ``duration`` cuts
    it) with VDC (shipped gains, typical sensors, default spread) on a local Dask cluster of 1
    and of 2 workers, each cluster warmed first (every worker builds the controller and
    loads its compiled loop once: timed apart); runs/s of the warm cluster, the median of
    ``repeat`` campaigns (fresh seeds), and the speed-up of 2 workers over 1. 96 runs are 12
    tasks of 8: with 32 (4 tasks, 2 a worker) one slow task on the shared host set the speed-up
    (measured 2026-12-18: 1.20x and 1.83x with 32 runs; 1.72x and 2.03x with 96)."""
    import tempfile

    from ..controllers import get_controller, shipped_gains
    from ..controllers.gains import build_options
    from ..controllers.sensors import load_sensors
    from ..plant.params import builtin_plant
    from ..sim.cases import get_case
    from ..sim.montecarlo import Campaign, dask_client, default_spread, run_campaign

    plant = builtin_plant()
    gains = shipped_gains("vdc", plant)
    opts = build_options(gains)
    profile = load_sensors("typical")
    names = get_controller("vdc", sensors=profile, **opts).gain_names
    case = get_case(1) if duration is None else get_case(1).truncated(duration)
    chunk = 8

    def campaign(n: int, seed: int) -> Campaign:
        return Campaign(case, "vdc", dict(zip(names, gains.vector(names))), profile, plant, default_spread(plant),
                        n, seed=seed, chunk=chunk, options=opts, jit=True)

    repeat = max(1, min(repeat, 3))  # each repeat is a whole campaign per cluster
    rate, notes, runs = {}, [], []
    for workers in (1, 2):
        with tempfile.TemporaryDirectory() as tmp, dask_client(None, workers) as client:
            t0 = time.perf_counter()
            run_campaign(campaign(workers * chunk, 10_000 + workers), f"{tmp}/warm", client)  # a chunk per worker
            warm = time.perf_counter() - t0
            times, cpu = [], []
            for k in range(repeat):
                r = run_campaign(campaign(samples, k), f"{tmp}/run{k}", client)
                times.append(r.elapsed_s)
                cpu.append(r.cpu_s)
            runs += times
            med = sorted(times)[len(times) // 2]
            rate[workers] = samples / med
            notes.append(f"{workers} worker{'s' if workers > 1 else ''}: {rate[workers]:.2f} runs/s "
                         f"({samples / (sum(cpu) / len(cpu)):.2f} per worker CPU-second; warm-up {warm:.0f} s)")
    label = f"{case.duration:g} s" if duration is not None else "2 s"
    return Timing(f"montecarlo (VDC, Case 1 {label}, {samples} runs, chunks of {chunk})", tuple(runs),
                  "; ".join(notes) + f"; speed-up 2 vs 1 worker {rate[2] / rate[1]:.2f}x; "
                  f"1000 runs would take {1000 / rate[2]:.0f} s on 2 workers (warm)")


BENCHMARKS: dict[str, Callable[..., Timing]] = {
    "verify": bench_verify, "simulate": bench_simulate, "export": bench_export_step, "tune": bench_tune,
    "loop": bench_loop, "cache": bench_cache, "simulate-command": bench_simulate_command, "tune-command": bench_tune_command,
    "montecarlo": bench_montecarlo}
#: Benchmarks that run when none is named (tune and montecarlo take minutes: ask for them by name).
DEFAULT_BENCHMARKS = ("verify", "simulate", "loop", "export")

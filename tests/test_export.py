"""The exported controller (C library, Python module) against the simulated one.

Reference: the closed loops of :func:`eha_design.sim.simulation.simulate_closed_loop` (Cases 1
and 3, full length, default gains and plant) recorded as test vectors, and the CasADi
controller itself. Tolerance 1e-9 on ``|du| / max(|u|, 1 V)`` and on each state relative to
its range (:mod:`eha_design.export.vectors`); the export actually reproduces the bits,
because it performs the same IEEE operations in the same order (``-ffp-contract=off``).
"""

import ast
import hashlib
import importlib.util
import json
import math
import re
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from eha_design.errors import OutputError
from eha_design.export import TOLERANCE, ExportError, ExportSpec, render_files, write_tree
from eha_design.export import c as cexp
from eha_design.export import python as pyexp
from eha_design.export.consistent import make_consistent
from eha_design.export.vectors import VectorSet, record_vectors
from eha_design.controllers.gains import load_gains
from eha_design.plant.drive import TS_DEFAULT
from eha_design.plant.params import builtin_plant

ROOT = Path(__file__).resolve().parents[1]
GAINS = ROOT / "eha_design" / "data" / "vdc_default.json"
GCC = shutil.which("gcc")
CLANG = shutil.which("clang")
needs_gcc = pytest.mark.skipif(GCC is None, reason="gcc not installed")


@pytest.fixture(scope="module")
def bundle():
    return make_consistent(ExportSpec(load_gains(GAINS), builtin_plant(), "c"))


@pytest.fixture(scope="module")
def recording(bundle):
    rec = record_vectors(bundle)
    assert rec.status == "ok", rec.message
    return rec


@pytest.fixture(scope="module")
def c_dir(tmp_path_factory, bundle, recording):
    return write_tree(render_files(bundle, recording.vectors, "c"), tmp_path_factory.mktemp("export") / "c")


@pytest.fixture(scope="module")
def py_dir(tmp_path_factory, bundle, recording):
    return write_tree(render_files(bundle, recording.vectors, "python"), tmp_path_factory.mktemp("export") / "py")


@pytest.fixture(scope="module")
def gcc_check(c_dir):
    if GCC is None:
        pytest.skip("gcc not installed")
    return cexp.compile_program(c_dir, "check", cc="gcc")


@pytest.fixture(scope="module")
def clib(c_dir):
    from eha_design.export.clib import CController

    if GCC is None:
        pytest.skip("gcc not installed")
    built = cexp.compile_program(c_dir, cc="gcc", shared=True)
    assert built.ok, built.output
    return lambda: CController(c_dir, built.executable)


def _vectors(c_dir):
    return sorted(str(p.relative_to(c_dir)) for p in (c_dir / "vectors").glob("*.bin"))


# ---- compilation ----------------------------------------------------------------------------
@needs_gcc
def test_c_compiles_without_a_single_warning_with_gcc(c_dir, gcc_check):
    assert gcc_check.ok, gcc_check.output
    assert gcc_check.output.strip() == ""
    assert set(cexp.STRICT_FLAGS) <= set(gcc_check.command)
    bench = cexp.compile_program(c_dir, "bench", cc="gcc", output="bench_gcc")
    assert bench.ok and bench.output.strip() == "", bench.output


@pytest.mark.skipif(CLANG is None, reason="clang not installed")
def test_c_compiles_without_a_single_warning_with_clang(c_dir):
    for program in ("check", "bench"):
        built = cexp.compile_program(c_dir, program, cc="clang", output=f"{program}_clang")
        assert built.ok and built.output.strip() == "", built.output
    res = cexp.run_check(c_dir / "check_clang", _vectors(c_dir), cwd=c_dir)
    assert res.passed and res.max_dev_u <= TOLERANCE and res.max_dev_c <= TOLERANCE, res.output


@needs_gcc
def test_object_has_no_writable_globals_and_calls_only_libc_and_libm(c_dir, tmp_path):
    if shutil.which("nm") is None:
        pytest.skip("nm not installed")
    obj = tmp_path / "eha_vdc.o"
    subprocess.run([GCC, *cexp.STRICT_FLAGS, "-c", str(c_dir / "eha_vdc.c"), "-o", str(obj)], check=True)
    rows = [ln.split() for ln in subprocess.run(["nm", str(obj)], capture_output=True, text=True,
                                                check=True).stdout.splitlines()]
    writable = [r for r in rows if len(r) == 3 and r[1] in "bBdDcCgGsS"]
    assert writable == []  # no global mutable state (the name tables are const char arrays)
    undefined = {r[1] for r in rows if len(r) == 2 and r[0] == "U"}
    assert undefined <= {"exp", "tanh", "sqrt", "fmin", "fmax", "fabs", "strcmp", "memcmp", "memcpy", "memset"}
    assert not undefined & {"malloc", "calloc", "realloc", "free"}


# ---- the proof of equality --------------------------------------------------------------------
@needs_gcc
def test_c_replays_cases_1_and_3_within_1e_9(c_dir, gcc_check, recording):
    res = cexp.run_check(gcc_check.executable, _vectors(c_dir), cwd=c_dir)
    assert res.passed, res.output
    assert res.max_dev_u <= TOLERANCE and res.max_dev_c <= TOLERANCE
    assert set(res.per_case) == {1, 3}
    assert [v.n_samples for v in recording.vectors] == [20001, 20001]  # the full cases
    assert "fault behaviour: ok" in res.output


@needs_gcc
def test_the_check_fails_on_a_wrong_command_or_a_changed_gain(c_dir, gcc_check, tmp_path, recording):
    v = recording.vectors[0]
    k = 7000
    u = v.u.copy()
    u[k] += 1e-7 * max(abs(u[k]), 1.0)
    bad = VectorSet(v.case, v.y, v.r, u, v.c, v.g, v.q)
    (tmp_path / "bad_u.bin").write_bytes(bad.to_bytes())
    res = cexp.run_check(gcc_check.executable, [tmp_path / "bad_u.bin"])
    assert not res.passed and res.returncode == 1
    assert res.max_dev_u == pytest.approx(1e-7, rel=1e-3)
    g = v.g.copy()
    g[1] *= 1.0 + 1e-12  # k1: the replay itself still agrees, but not with the exported defaults
    (tmp_path / "bad_g.bin").write_bytes(VectorSet(v.case, v.y, v.r, v.u, v.c, g, v.q).to_bytes())
    res = cexp.run_check(gcc_check.executable, [tmp_path / "bad_g.bin"])
    assert not res.passed and "differ from the defaults" in res.output


def _sanitizer_runtime(tmp_path) -> str:
    """Empty if -fsanitize=address,undefined programs build and run here, else why not."""
    src = tmp_path / "probe.c"
    src.write_text("int main(void) { return 0; }\n")
    built = subprocess.run([GCC, *cexp.SANITIZE_FLAGS, str(src), "-o", str(tmp_path / "probe")],
                           capture_output=True, text=True)
    if built.returncode != 0:
        return f"gcc cannot link sanitizers: {built.stderr.strip().splitlines()[:1]}"
    ran = subprocess.run([str(tmp_path / "probe")], capture_output=True, text=True)
    if ran.returncode != 0:
        return f"sanitizer runtime does not run here: {ran.stderr.strip().splitlines()[:1]}"
    return ""


@needs_gcc
def test_check_runs_clean_under_address_and_undefined_sanitizers(c_dir, tmp_path):
    why = _sanitizer_runtime(tmp_path)
    if why:
        pytest.skip(why)
    built = cexp.compile_program(c_dir, "check", cc="gcc", extra=(*cexp.SANITIZE_FLAGS, "-O1"),
                                 output="check_sanitize")
    assert built.ok, built.output
    res = cexp.run_check(built.executable, _vectors(c_dir), cwd=c_dir,
                         env={"UBSAN_OPTIONS": "halt_on_error=1", "ASAN_OPTIONS": "halt_on_error=1"})
    assert res.passed and "runtime error" not in res.output and "ERROR: AddressSanitizer" not in res.output, \
        res.output


@pytest.mark.skipif(shutil.which("make") is None or GCC is None, reason="make or gcc not installed")
def test_makefile_all_check_clean(tmp_path, c_dir):
    work = tmp_path / "lib"
    shutil.copytree(c_dir, work)
    run = lambda *t: subprocess.run(["make", "CC=gcc", *t], cwd=work, capture_output=True, text=True)  # noqa: E731
    assert run("all").returncode == 0
    assert {"libeha_vdc.a", "eha_vdc_check", "eha_vdc_bench"} <= {p.name for p in work.iterdir()}
    res = run("check")
    assert res.returncode == 0 and "RESULT pass" in res.stdout, res.stdout + res.stderr
    assert run("clean").returncode == 0
    assert not {"libeha_vdc.a", "eha_vdc_check", "eha_vdc_bench", "eha_vdc.o"} & {p.name for p in work.iterdir()}


# ---- behaviour through ctypes ----------------------------------------------------------------
def _point(recording, k=5000):
    v = recording.vectors[1]
    return v.y[k].copy(), v.r[k].copy()


@needs_gcc
def test_nan_or_infinite_input_holds_the_output_and_leaves_the_state(clib, recording):
    ctl = clib()
    v = recording.vectors[1]
    assert ctl.init(v.y[0], v.r[0]) == 0
    for k in range(50):
        status, u_ok = ctl.step(v.y[k], v.r[k])
        assert status == 0
    c_before, log_before = ctl.c, np.array(ctl.state.log[:])
    steps = ctl.state.n_steps
    y, r = v.y[50], v.r[50]
    cases = [(j, math.nan, "y") for j in range(6)] + [(j, math.inf, "y") for j in (0, 4)] + \
            [(j, -math.inf, "r") for j in range(6)] + [(2, math.nan, "r")]
    for j, bad, which in cases:
        yb, rb = y.copy(), r.copy()
        (yb if which == "y" else rb)[j] = bad
        status, u = ctl.step(yb, rb)
        assert status == 1 and u == u_ok  # EHA_VDC_HELD, last valid output
        assert np.array_equal(ctl.c, c_before) and np.array_equal(np.array(ctl.state.log[:]), log_before)
        assert ctl.state.fault == (0x01 if which == "y" else 0x02)
    assert ctl.state.fault_latched == 0x03 and ctl.state.n_faults == len(cases) and ctl.state.n_steps == steps
    status, u = ctl.step(y, r)  # the next valid sample continues as if the bad ones never came
    assert status == 0 and ctl.state.fault == 0 and ctl.state.fault_latched == 0x03
    assert u == pytest.approx(v.u[50], rel=0, abs=TOLERANCE * max(abs(v.u[50]), 1.0))


@needs_gcc
def test_init_rejections_and_step_before_init(clib, recording):
    ctl = clib()
    y, r = _point(recording)
    assert ctl.step(y, r) == (-2, 0.0)  # EHA_VDC_ERR_NOT_INITIALIZED
    assert ctl.reset() == -2
    y_bad = y.copy()
    y_bad[3] = math.nan
    assert ctl.init(y_bad, r) == -4  # EHA_VDC_ERR_INPUT
    g = np.array(ctl.params.g[:])
    g[1] = -1.0  # k1 must be positive
    ctl.set_params(g=g)
    assert ctl.init(y, r) == -3  # EHA_VDC_ERR_PARAMS
    ctl.set_params(g=np.array(recording.vectors[0].g))
    ctl.params.Ts = 2 * TS_DEFAULT  # the period is fixed at generation
    assert ctl.init(y, r) == -3
    ctl.params.Ts = TS_DEFAULT
    assert ctl.init(y, r) == 0 and ctl.state.initialized != 0


@needs_gcc
@pytest.mark.parametrize("swap", [True, False], ids=["a > b", "a = b"])
def test_params_check_rejects_projection_bounds_out_of_order(clib, bundle, recording, swap):
    """Every a_<p> < b_<p> pair of the gains file's rule is checked by the C params check too."""
    pairs = bundle.spec.gains.spec.below
    assert pairs and all(lo in bundle.controller.gain_names for lo, _ in pairs)
    names = list(bundle.controller.gain_names)
    y, r = _point(recording)
    for lo, hi in pairs:
        ctl = clib()
        g = np.array(recording.vectors[0].g)
        i, j = names.index(lo), names.index(hi)
        g[i] = g[j] * (10.0 if g[j] > 0 else 0.1) if swap else g[j]
        ctl.set_params(g=g)
        assert ctl.init(y, r) == -3, (lo, hi)  # EHA_VDC_ERR_PARAMS


def test_python_check_params_rejects_projection_bounds_out_of_order(py_dir, bundle):
    m = _module(py_dir)
    for lo, hi in bundle.spec.gains.spec.below:
        p = m.default_params()
        p.set_gain(lo, p.g[m.GAIN_NAMES.index(hi)] + 1.0)
        assert m.check_params(p) == (m.ERR_PARAMS, hi)


@needs_gcc
def test_c_initial_state_and_retuned_step_equal_the_controller(clib, bundle):
    """At random points, and with gains changed at run time (no regeneration)."""
    ctrl, q = bundle.controller, bundle.q
    rng = np.random.default_rng(11)
    ctl = clib()
    for trial in range(8):
        g = bundle.g * (1 + 0.2 * rng.uniform(-1, 1, bundle.g.size) * (trial > 0))
        g = np.where(np.array([n[:2] in ("a_", "b_") for n in ctrl.gain_names]), bundle.g, g)  # keep bounds
        share = np.array([bundle.gain_rules[n] == "share" for n in ctrl.gain_names])
        g = np.where(share, np.minimum(g, 1.0), g)  # a share stays within [0, 1]
        ctl.set_params(g=g)
        y0 = rng.normal(size=6) * [0.01, 0.02, 1e6, 50, 5, 1e3]
        r0 = rng.normal(size=6) * [0.01, 0.1, 1, 10, 100, 1e3]
        assert ctl.init(y0, r0) == 0
        c0 = np.asarray(ctrl.initial_state(q, g, y0, r0)).ravel()
        assert np.array_equal(ctl.c, c0)
        status, u = ctl.step(y0, r0)
        u_py, c1, _ = ctrl.step(c0, y0, r0, g, q)
        assert status == 0 and u == float(u_py) and np.array_equal(ctl.c, np.asarray(c1).ravel())


@needs_gcc
def test_c_step_prepares_again_when_the_params_change_after_init(clib, bundle):
    """The C step computes its parameter-only values once (eha_vdc_prepare_casadi); gains
    or plant values changed between steps, without init, must be used from that step on:
    each step equals the controller's own step with the params of that moment, bit for bit."""
    ctrl = bundle.controller
    rng = np.random.default_rng(5)
    ctl = clib()
    y, r = np.array([0.001, 0.01, 2e6, 30.0, 4.0, 500.0]), np.array([0.001, 0.02, 0.5, 1.0, 10.0, 100.0])
    assert ctl.init(y, r) == 0
    g, q = bundle.g.copy(), bundle.q.copy()
    c = np.asarray(ctrl.initial_state(q, g, y, r)).ravel()
    free = np.array([n[:2] not in ("a_", "b_") for n in ctrl.gain_names])  # keep the bounds
    share = np.array([bundle.gain_rules[n] == "share" for n in ctrl.gain_names])
    for k in range(6):
        if k in (2, 4):  # a gain, then a plant value, changed under the running controller
            g = np.where(free, g * (1 + 0.1 * rng.uniform(-1, 1, g.size)), g)
            g = np.where(share, np.minimum(g, 1.0), g)  # a share stays within [0, 1]
            ctl.set_params(g=g)
        if k == 4:
            q = q * 1.05
            ctl.set_params(q=q)
        status, u = ctl.step(y, r)
        u_py, c, _ = ctrl.step(c, y, r, g, q)
        c = np.asarray(c).ravel()
        assert status == 0 and u == float(u_py) and np.array_equal(ctl.c, c), k


def test_the_c_step_split_performs_the_steps_operations_and_no_others(bundle):
    """check_split refuses a split that is not the step: one operation dropped from the
    per-sample part (its output taken as is), or a part that computes another value."""
    import casadi as ca

    from eha_design.export.consistent import check_split, split_step
    from eha_design.export.spec import ExportError
    from eha_design.numeric.hoist import Split

    split = bundle.split
    pts = [(np.asarray(bundle.initial_state(np.zeros(6), np.zeros(6), bundle.g, bundle.q)).ravel(),
            np.zeros(6), np.zeros(6), bundle.g, bundle.q)]
    check_split(bundle.step, split, pts)  # the real one passes
    assert split.n_prepared > 0 and split.core.n_instructions() < bundle.step.n_instructions()
    args = split.core.sx_in()
    out = split.core.call(args)
    more = ca.Function("core", args, [ca.sin(out[0]), *out[1:]])  # one operation more
    with pytest.raises(ExportError, match="changed the operations"):
        check_split(bundle.step, Split(more, split.prep, 2), pts)
    p_args = split.prep.sx_in()
    h = split.prep.call(p_args)[0]
    swapped = ca.Function("prep", p_args, [h[::-1]])  # the same operations, values mislaid
    with pytest.raises(ExportError, match="gives another output"):
        check_split(bundle.step, Split(split.core, swapped, 2), pts)
    assert split_step(bundle.step, "x").core.name() == "x_step_casadi"


@needs_gcc
def test_closed_loop_with_c_controller_gives_the_same_tracking(clib, bundle):
    """Case 1 cut to 0.3 s (the metric window 0.2-0.3 s) to keep the test fast: the C
    controller in closed loop with the Python plant (simulation.plant_sample_function),
    reading through the export's sensor profile (sensors.measure, the same noise seed, the
    drive's delay line written out here), against simulate_closed_loop; metrics to 1e-9
    relative."""
    import casadi as ca

    from eha_design.sim.cases import get_case
    from eha_design.sim.metrics import compute_metrics
    from eha_design.controllers.sensors import initial_sensor_state, measure, noise_inputs
    from eha_design.sim.simulation import Trajectory, plant_sample_function, simulate_closed_loop

    case = get_case(1).truncated(0.3)
    plant = builtin_plant()
    prof = bundle.spec.sensors
    ref = simulate_closed_loop(bundle.controller, plant, case, bundle.g, sensors=prof, seed=bundle.spec.seed)
    step = plant_sample_function(case.Ts)
    p = case.true_plant(plant).as_vector()
    ctl = clib()
    n = case.n_samples
    ys, ss, ws = ca.SX.sym("y", 6), ca.SX.sym("s", len(prof.lowpass_signals)), ca.SX.sym("w", 12)
    read = ca.Function("read", [ys, ss, ws], list(measure(prof, ys, ss, ws, case.Ts)))
    W = noise_inputs(n + 1, bundle.spec.seed)
    x = np.zeros((n + 1, 5))
    x[0] = case.x0
    u = np.zeros(n + 1)
    R, F = case.reference, case.F_load
    s = initial_sensor_state(prof, np.append(x[0], F[0]))
    line = [0.0] * prof.delay
    for k in range(n + 1):
        y, s_next = read(np.append(x[k], F[k]), s, W[:, k])
        y = np.asarray(y).ravel()
        s = np.asarray(s_next).ravel() if prof.lowpass_signals else s
        if k == 0:
            assert ctl.init(y, R[0]) == 0
        status, u[k] = ctl.step(y, R[k])
        assert status == 0
        line.append(u[k])
        applied = line.pop(0)
        if k < n:
            x[k + 1] = np.asarray(step(x[k], applied, F[k], p)).ravel()
    traj = Trajectory(case.t.copy(), x, u, np.array(R[:, 0]), np.array(F))
    m_c, m_py = compute_metrics(traj, case, "vdc").to_dict(), compute_metrics(ref, case, "vdc").to_dict()
    for key in ("rms_error_m", "max_abs_error_m", "peak_voltage_V", "peak_current_A", "peak_pressure_Pa"):
        assert m_c[key] == pytest.approx(m_py[key], rel=1e-9, abs=0), key
    assert np.max(np.abs(x - ref.x) / np.maximum(np.abs(ref.x).max(axis=0), 1e-300)) <= 1e-9


# ---- the Python target -------------------------------------------------------------------------
def test_python_target_replays_cases_1_and_3_within_1e_9(py_dir):
    res = pyexp.run_check(py_dir, ["vectors/case1.bin", "vectors/case3.bin"])
    assert res.passed, res.output
    assert res.max_dev_u <= TOLERANCE and res.max_dev_c <= TOLERANCE and set(res.per_case) == {1, 3}
    assert "fault behaviour: ok" in res.output


def test_python_module_imports_nothing_but_numpy(py_dir):
    tree = ast.parse((py_dir / "eha_vdc.py").read_text())
    mods = {a.name.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    mods |= {n.module.split(".")[0] for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}
    assert mods <= {"math", "numpy"}
    probe = ("import sys; sys.path.insert(0, sys.argv[1]); import eha_vdc; "
             "bad = [m for m in sys.modules if m.split('.')[0] in ('casadi', 'eha_design', 'sympy', 'scipy')]; "
             "print(bad); sys.exit(1 if bad else 0)")
    assert subprocess.run([sys.executable, "-I", "-c", probe, str(py_dir)]).returncode == 0


def _module(py_dir):
    spec = importlib.util.spec_from_file_location("eha_vdc_test_module", py_dir / "eha_vdc.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_python_fault_behaviour_and_api(py_dir, recording):
    m = _module(py_dir)
    v = recording.vectors[0]
    p, s = m.default_params(), m.State()
    assert m.step(s, p, v.y[0], v.r[0]) == (m.ERR_NOT_INITIALIZED, 0.0)
    assert m.init(s, p, v.y[0], v.r[0]) == m.OK
    for k in range(20):
        status, u = m.step(s, p, v.y[k], v.r[k])
        assert status == m.OK and u == v.u[k]
    c, log = s.c, s.log
    y = v.y[20].copy()
    y[0] = math.nan
    assert m.step(s, p, y, v.r[20]) == (m.HELD, u)
    assert np.array_equal(s.c, c) and np.array_equal(s.log, log) and s.fault == m.FAULT_Y
    p.set_gain("k1", -1.0)
    assert m.check_params(p) == (m.ERR_PARAMS, "k1")
    assert m.init(s, p, v.y[0], v.r[0]) == m.ERR_PARAMS
    with pytest.raises(AttributeError):
        p.Ts = 1.0  # fixed at generation
    with pytest.raises(KeyError, match="'k99' is not a gain of this controller"):  # (was "x not in tuple")
        p.set_gain("k99", 1.0)
    with pytest.raises(KeyError, match="'A_x' is not a plant parameter"):
        p.set_plant("A_x", 1.0)


# ---- description, vectors, atomic writing ----------------------------------------------------------
def test_interface_json_names_every_file_and_digest(c_dir, py_dir):
    for d in (c_dir, py_dir):
        desc = json.loads((d / "eha_vdc_interface.json").read_text())
        assert all((d / f).is_file() for f in desc["files"])
        for v in desc["vectors"]:
            assert hashlib.sha256((d / v["file"]).read_bytes()).hexdigest() == v["sha256"]
        assert desc["sizes"]["nc"] == len(desc["signals"]["c"]) and desc["controller"]["Ts"] == TS_DEFAULT
        assert desc["functions"]["step"]["name"] == "eha_vdc_step_casadi"
        # the blocks of each vector tile it, in order (eha_design.numeric.layout)
        for key in ("c", "log", "g"):
            blocks = desc["layouts"][key]
            assert [b[1] for b in blocks] == [0] + [b[2] for b in blocks[:-1]]
            assert blocks[-1][2] == len(desc["signals"][key])
        c_names = desc["signals"]["c"]
        theta = next(b for b in desc["layouts"]["c"] if b[0] == "theta_hat")
        assert all(n.endswith("_hat") for n in c_names[theta[1]:theta[2]])
    header = (c_dir / "eha_vdc.h").read_text()
    assert "#define EHA_VDC_C_BLOCK_theta_hat 0\n" in header and "#define EHA_VDC_C_BLOCK_observer " in header


def test_vector_file_round_trip_and_rejection(recording):
    v = recording.vectors[1]
    w = VectorSet.from_bytes(v.to_bytes())
    for k in ("y", "r", "u", "c", "g", "q"):
        assert np.array_equal(getattr(v, k), getattr(w, k))
    assert w.case == 3 and w.n_samples == 20001
    with pytest.raises(ExportError, match="numbers"):
        VectorSet.from_bytes(v.to_bytes()[:-8], "cut.bin")
    with pytest.raises(ExportError, match="not a version-1"):
        VectorSet.from_bytes(b"hello\n" + bytes(80))


def test_write_tree_leaves_nothing_when_interrupted(tmp_path):
    out = tmp_path / "lib"
    with pytest.raises(ExportError, match="leaves"):
        write_tree({"a.txt": b"1", "../escape.txt": b"2"}, out)
    assert list(tmp_path.iterdir()) == []  # neither the target nor the temporary directory
    write_tree({"a.txt": b"1", "sub/b.txt": b"2"}, out)
    assert (out / "sub" / "b.txt").read_bytes() == b"2"
    with pytest.raises(ExportError, match="not empty"):
        write_tree({"c.txt": b"3"}, out)


def test_write_tree_makes_the_missing_folders_and_takes_them_back_when_it_fails(tmp_path, monkeypatch):
    """``--out build/c`` in a fresh clone (no build/): the folders are made, as every
    command's --out does; interrupted while writing, the ones it made are removed again."""
    import eha_design.export.pipeline as pipeline

    write_tree({"a.txt": b"1"}, tmp_path / "build" / "c")
    assert (tmp_path / "build" / "c" / "a.txt").read_bytes() == b"1"

    def interrupted(path, data):
        raise KeyboardInterrupt

    monkeypatch.setattr(pipeline, "atomic_write_bytes", interrupted)
    with pytest.raises(KeyboardInterrupt):
        write_tree({"a.txt": b"1"}, tmp_path / "x" / "y" / "c")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["build"]  # neither x/ nor x/y/ left
    (tmp_path / "f").write_text("")
    with pytest.raises(OutputError, match="is a file, not a folder"):
        write_tree({"a.txt": b"1"}, tmp_path / "f" / "c")


def test_write_tree_fails_and_leaves_another_exports_tree_that_got_there_first(tmp_path, monkeypatch):
    """Two exports into the same --out: each found it free, the other renamed its tree into
    place first. This one fails with the one-line error and the other's files stay."""
    import eha_design.export.pipeline as pipeline

    out = tmp_path / "c"
    publish = pipeline._publish_modes

    def the_other_first(root):  # the other export's tree lands at --out meanwhile
        publish(root)
        out.mkdir(exist_ok=True)
        (out / "theirs.txt").write_text("the other export")

    monkeypatch.setattr(pipeline, "_publish_modes", the_other_first)
    with pytest.raises(ExportError, match="another process wrote there meanwhile"):
        write_tree({"mine.txt": b"1"}, out)
    assert [p.name for p in tmp_path.iterdir()] == ["c"]  # and no temporary folder of its own
    assert [p.name for p in out.iterdir()] == ["theirs.txt"]


def test_an_export_that_lost_the_race_for_its_out_leaves_the_winners_export(tmp_path, monkeypatch):
    """Seen by a user: the losing export's take-back removed the winner's whole tree (which
    had reported success) and left --out empty."""
    import eha_design.export.consistent as consistent
    import eha_design.export.pipeline as pipeline
    import eha_design.export.vectors as vectors

    out = tmp_path / "c"

    def the_winner_first(files, target):  # the other export wrote its tree in the meantime
        out.mkdir()
        (out / "theirs.txt").write_text("the winner's export")
        return write_tree(files, target)

    monkeypatch.setattr(consistent, "make_consistent", lambda spec: None)
    monkeypatch.setattr(vectors, "record_vectors", lambda bundle: vectors.Recording("ok", "no vectors", ()))
    monkeypatch.setattr(pipeline, "render_files", lambda bundle, vectors: {"mine.txt": b"1"})
    monkeypatch.setattr(pipeline, "write_tree", the_winner_first)
    with pytest.raises(ExportError, match="not empty|another process"):
        pipeline.export(ExportSpec(load_gains(GAINS), builtin_plant(), "c"), out)
    assert [p.name for p in out.iterdir()] == ["theirs.txt"]


@needs_gcc
def test_bench_export_reports_every_variant():
    from eha_design.bench.export_step import bench_export

    t = bench_export(repeat=1, duration=0.02)
    assert set(t.per_variant) == {"C (-O2)", "C exact derivatives (-O2)", "C shipped gains (-O2)", "CasADi from Python",
                                  "exported Python"}
    assert all(r and all(x > 0 and math.isfinite(x) for x in r) for r in t.per_variant.values())
    assert "ns" in t.line()


def test_bench_loop_reports_the_loop_beside_its_c_floor():
    from eha_design.bench.loop_floor import bench_loop

    t = bench_loop(repeat=1, duration=0.02)
    assert len(t.runs) == 1 and t.runs[0] > 0
    for part in ("simulate_closed_loop", "whole loop step", "controller step", "plant sample step", "floor"):
        assert part in t.line()
    figures = [float(w) for w in re.findall(r"([0-9.]+) us", t.line())]
    assert len(figures) == 5 and all(math.isfinite(v) and v > 0 for v in figures), t.line()

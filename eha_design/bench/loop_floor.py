"""The closed loop against its arithmetic floor (``eha-design bench loop``; asserts nothing).

The floor is what the loop's arithmetic costs with nothing around it: the controller's
step plus the plant's sample step (RK4 sub-steps), each generated as C by CasADi, compiled
with the loop's own flags (:data:`~eha_design.numeric.cache.FORWARD_FLAGS`) and timed in a
C program replaying the arguments one simulated run passed them, sample after sample. The
same program times the whole loop step (controller, sensor models, drive delay, plant),
and Python times what ``simulate`` runs: :func:`~eha_design.sim.simulation.simulate_closed_loop`
on the compiled step, all included. The ratios say where the time goes: in the loop's
machinery around the C, in the sensor models, or in the arithmetic itself.
"""

from __future__ import annotations

import statistics
import subprocess
import tempfile
import time
from pathlib import Path

import numpy as np

from .timing import Timing

#: Doubles of the harness's scratch block, where every result of every call goes.
_SCRATCH = 8192
#: The C program: replays each function's recorded arguments (fixed ones once, per-sample
#: ones sample after sample) and prints its ns per call, one figure per repeat.
_HARNESS = r"""
#define _POSIX_C_SOURCE 199309L
#include <stdio.h>
#include <stdlib.h>
#include <time.h>
#include "floor.h"

typedef int (*eval_t)(const casadi_real**, casadi_real**, casadi_int*, casadi_real*, int);
typedef int (*work_t)(casadi_int*, casadi_int*, casadi_int*, casadi_int*);

typedef struct {
    const char *name;
    eval_t f;
    int n_in;
    const int *nnz, *per;
    long fixed, stride;
    double *data, ns[64];
    const casadi_real **arg;
    casadi_real **res, *w;
    casadi_int *iw;
} bench_t;

static double now(void) {
    struct timespec t;
    clock_gettime(CLOCK_MONOTONIC, &t);
    return (double)t.tv_sec + 1e-9 * (double)t.tv_nsec;
}

static casadi_real out[@SCRATCH@];  /* every result goes to one scratch block */
static double sink = 0.0;

static void load(bench_t *b, work_t work, long n) {
    char path[256];
    int i;
    size_t total;
    FILE *fp;
    casadi_int sz_arg, sz_res, sz_iw, sz_w;
    b->fixed = b->stride = 0;
    for (i = 0; i < b->n_in; ++i) {
        if (b->per[i]) b->stride += b->nnz[i]; else b->fixed += b->nnz[i];
    }
    total = (size_t)(b->fixed + b->stride * n);
    b->data = malloc(sizeof(double) * total);
    snprintf(path, sizeof path, "%s.bin", b->name);
    fp = fopen(path, "rb");
    if (!fp || fread(b->data, sizeof(double), total, fp) != total) {
        fprintf(stderr, "cannot read %s\n", path);
        exit(1);
    }
    fclose(fp);
    work(&sz_arg, &sz_res, &sz_iw, &sz_w);
    b->arg = malloc(sizeof(*b->arg) * (size_t)(sz_arg > b->n_in ? sz_arg : b->n_in));
    b->res = malloc(sizeof(*b->res) * (size_t)sz_res);
    b->iw = malloc(sizeof(*b->iw) * (size_t)(sz_iw + 1));
    b->w = malloc(sizeof(*b->w) * (size_t)(sz_w + 1));
    for (i = 0; i < sz_res; ++i) b->res[i] = out;
}

static double time_once(bench_t *b, long n) {
    long k;
    int i;
    double t0 = now();
    for (k = 0; k < n; ++k) {
        long off_f = 0, off_p = b->fixed + k * b->stride;
        for (i = 0; i < b->n_in; ++i) {
            if (b->per[i]) { b->arg[i] = b->data + off_p; off_p += b->nnz[i]; }
            else { b->arg[i] = b->data + off_f; off_f += b->nnz[i]; }
        }
        b->f(b->arg, b->res, b->iw, b->w, 0);
        sink += out[0];
    }
    return 1e9 * (now() - t0) / (double)n;
}

int main(int argc, char **argv) {
    long n = atol(argv[1]);
    int repeat = atoi(argv[2]), r, j;
@DECLARE@
    int n_b = (int)(sizeof benches / sizeof benches[0]);
    if (repeat > 64) repeat = 64;
@LOAD@
    /* the functions take turns, so that a busy spell of a shared machine hits them alike */
    for (r = 0; r < repeat; ++r)
        for (j = 0; j < n_b; ++j) benches[j].ns[r] = time_once(&benches[j], n);
    for (j = 0; j < n_b; ++j) {
        printf("%s", benches[j].name);
        for (r = 0; r < repeat; ++r) printf(" %.3f", benches[j].ns[r]);
        printf("\n");
    }
    if (sink == 12345.678) printf("#\n");  /* keeps the results observable */
    return 0;
}
"""


def bench_loop(repeat: int = 5, case_number: int = 1, duration: float | None = None) -> Timing:
    """Case ``case_number`` (cut to ``duration`` seconds if given) with the shipped VDC under
    ``typical`` sensors: ``simulate``'s loop per sample beside the C floor (controller step +
    plant sample step) measured in the same run."""
    import casadi as ca

    from ..controllers import get_controller, shipped_gains
    from ..controllers.gains import build_options
    from ..controllers.sensors import load_sensors, noise_inputs
    from ..numeric.cache import FORWARD_FLAGS, compiler
    from ..plant.params import builtin_plant
    from ..sim.cases import get_case
    from ..sim.simulation import (N_SUB_DEFAULT, closed_loop_step_function, compiled_loop_step,
                                  initial_loop_state, plant_sample_function, run_chunked,
                                  simulate_closed_loop)

    plant = builtin_plant()
    gains = shipped_gains("vdc", plant)

    profile = load_sensors("typical")
    ctrl = get_controller("vdc", sensors=profile, **build_options(gains))
    case = get_case(case_number) if duration is None else get_case(case_number).truncated(duration)
    g = np.asarray(gains.vector(ctrl.gain_names), dtype=float)
    q = np.asarray(plant.as_vector(), dtype=float)
    p = np.asarray(case.true_plant(plant).as_vector(), dtype=float)
    N = case.n_samples

    def user_run():
        return simulate_closed_loop(ctrl, plant, case, g, sensors=profile, seed=0)

    if user_run().diverged:  # also the warm-up: compiles (or loads) the loop step
        raise RuntimeError("the benchmark run diverged; the shipped gains do not fit this build")

    # The arguments each function saw in that run, sample by sample.
    step = compiled_loop_step(ctrl, N_SUB_DEFAULT, profile)
    W = noise_inputs(N + 1, 0)
    R, F = case.reference[:N].T, case.F_load[None, :N]
    z0 = initial_loop_state(ctrl, profile, np.asarray(case.x0, float), F[0, 0], R[:, 0], g, q, W[:, 0])
    Z, U, _, Y = run_chunked(step, z0, R, F, F, W[:, :N], g, q, p)
    Zk = np.hstack([z0[:, None], Z[:, :-1]])  # the state each sample starts from
    nc = len(ctrl.state_names)
    u_applied = np.concatenate([[0.0], U.ravel()[:-1]]) if profile.delay == 1 else U.ravel()
    if profile.delay not in (0, 1):  # pragma: no cover - the typical profile has one sample
        raise RuntimeError(f"bench loop replays a delay of 0 or 1 sample, not {profile.delay}")
    functions = {
        "controller": (ctrl.step, [Zk[5:5 + nc], Y, R, g, q]),
        "plant": (plant_sample_function(case.Ts, N_SUB_DEFAULT), [Zk[:5], u_applied[None, :], F, p]),
        "loop": (closed_loop_step_function(ctrl, N_SUB_DEFAULT, sensors=profile), [Zk, R, F, F, W[:, :N], g, q, p]),
    }
    cc = compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC): the floor is measured in C")
    with tempfile.TemporaryDirectory(prefix="eha_bench_loop_") as tmp:
        gen = ca.CodeGenerator("floor.c", {"with_header": True})
        decl, loads = [], []
        for j, (name, (f, args)) in enumerate(functions.items()):
            fn = _renamed(f, f"bench_{name}")
            if sum(fn.nnz_out(i) for i in range(fn.n_out())) > _SCRATCH:  # pragma: no cover - no such controller
                raise RuntimeError(f"bench loop: the {name} step has more outputs than the harness's scratch")
            gen.add(fn)
            per = [a.ndim == 2 and a.shape[1] == N for a in args]
            nnz = [fn.nnz_in(i) for i in range(fn.n_in())]
            fixed = [np.asarray(a, float).ravel(order="F") for a, s in zip(args, per) if not s]
            samples = np.vstack([np.asarray(a, float) for a, s in zip(args, per) if s])  # rows x N
            np.concatenate(fixed + [samples.ravel(order="F")]).tofile(Path(tmp, f"{name}.bin"))
            decl.append(f'    static const int nnz_{name}[] = {{{", ".join(map(str, nnz))}}}, '
                        f'per_{name}[] = {{{", ".join(str(int(s)) for s in per)}}};')
            loads.append(f"    load(&benches[{j}], bench_{name}_work, n);")
        inits = ", ".join(f'{{"{name}", bench_{name}, {functions[name][0].n_in()}, nnz_{name}, per_{name}}}'
                          for name in functions)
        decl.append(f"    bench_t benches[] = {{{inits}}};")
        gen.generate(tmp + "/")
        Path(tmp, "main.c").write_text(_HARNESS.replace("@DECLARE@", "\n".join(decl)).replace("@LOAD@", "\n".join(loads))
                                     .replace("@SCRATCH@", str(_SCRATCH)))
        cmd = [cc, *FORWARD_FLAGS, "-std=c99", "floor.c", "main.c", "-o", "floor", "-lm"]
        subprocess.run(cmd, cwd=tmp, check=True, capture_output=True, text=True)
        # Python's run and the C program take turns, so that a busy spell of the shared
        # machine hits both alike; the ratio is the median of the turns' ratios.
        t_user, ns = [], {name: [] for name in functions}
        for _ in range(repeat):
            t_user.append(_timed(user_run) * 1e9 / N)
            out = subprocess.run(["./floor", str(N), "1"], cwd=tmp, check=True, capture_output=True,
                                 text=True).stdout
            for ln in out.splitlines():
                if ln.strip():
                    ns[ln.split()[0]].append(float(ln.split()[1]))
    floors = [c + p_ for c, p_ in zip(ns["controller"], ns["plant"])]
    ratio = statistics.median(u / f_ for u, f_ in zip(t_user, floors))
    ratio_loop = statistics.median(u / l_ for u, l_ in zip(t_user, ns["loop"]))
    med = {name: statistics.median(v) for name, v in ns.items()}
    user_ns, floor = statistics.median(t_user), statistics.median(floors)
    return Timing(
        f"loop (VDC, Case {case.number}, typical sensors, {N} samples)", tuple(t * N * 1e-9 for t in t_user),
        f"simulate_closed_loop {user_ns / 1e3:.2f} us per sample = {case.Ts * 1e9 / user_ns:.0f}x real time; "
        f"in C ({' '.join(FORWARD_FLAGS)}): whole loop step {med['loop'] / 1e3:.2f} us, controller step "
        f"{med['controller'] / 1e3:.2f} us + plant sample step (RK4 x {N_SUB_DEFAULT}) {med['plant'] / 1e3:.2f} us "
        f"= floor {floor / 1e3:.2f} us ({case.Ts * 1e9 / floor:.0f}x real time); simulate's loop is "
        f"{ratio:.2f}x the floor and {ratio_loop:.2f}x the C loop step (medians of {repeat} turns)")


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0


def _renamed(f, name: str):
    """``f`` under ``name`` (the C symbol the harness calls)."""
    import casadi as ca

    if f.name() == name:
        return f
    if f.is_a("SXFunction"):
        return ca.Function(name, f.sx_in(), f.call(f.sx_in()), f.name_in(), f.name_out())
    return ca.Function(name, f.mx_in(), f.call(f.mx_in()), f.name_in(), f.name_out()).expand()

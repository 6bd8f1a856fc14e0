"""Many closed loops of one controller on one case as one vectorised CasADi evaluation.

A batch is ``B`` runs that share the controller, its gains, its nominal model, the case's
reference and load, and differ in the true plant ``p`` and the sensor noise ``w``. The
per-sample loop step (:func:`~eha_design.sim.simulation.closed_loop_step_function`) is
``map``-ped over the ``B`` runs (``r, F, g, q`` broadcast), accumulated over
:data:`~eha_design.sim.simulation.CHUNK` samples by ``mapaccum``, and that whole chunk is
compiled as one C function: one call advances all runs by a thousand samples, so the
Python and CasADi call overhead per run-sample vanishes, and only what a run's record needs
is copied out (:func:`batch_chunk_function`); the chunk reads and writes NumPy memory in
place. Measured on filter-mode VDC under typical sensors, Case 1 (20 001 samples), 2-core
machine: 0.125 s of CPU per run in a batch of 8 (about 6 us per run-sample), against 0.25 s
when the chunk's arguments and results went through CasADi's matrices.

Each run in a batch does the arithmetic of its own :func:`simulate_closed_loop`, in the
same order (``map`` evaluates the step once per run): the trajectories are the same
numbers, and a run does not depend on the others in its batch (``tests/test_montecarlo.py``).

Compiled (``jit``), a batch no longer takes the mapped chunks: each run's whole horizon is one
call of the loop step's C sample loop (:func:`~eha_design.sim.simulation.compiled_loop_step`,
:mod:`eha_design.numeric.sample_loop`), the library ``simulate`` uses, from the on-disk cache.
The same numbers again; measured 2026-12-18, the same 8 runs, alternating with the mapped
chunks: 54-55 ms of CPU a run against 83-109 ms, and a worker loads the cached library
instead of compiling its batch (4-8 s). Python then loops over the runs, one C call each
(~1 ms of Python beside ~50 ms of C). The mapped chunks stay for a loop without a C
compiler, where one ``map`` in CasADi's virtual machine beats a run at a time.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Sequence

import casadi as ca
import numpy as np

from ..controllers.sensors import noise_inputs
from ..errors import CaseError
from ..plant.params import PlantParams
from .simulation import (
    CHUNK,
    INTEGRATOR_DEFAULT,
    N_SUB_DEFAULT,
    Trajectory,
    gain_vector,
    _profile,
    bound_buffers,
    check_integrator,
    closed_loop_step_function,
    compiled_loop_step,
    has_sample_loop,
    initial_loop_state,
    run_chunked,
    run_record,
)

if TYPE_CHECKING:
    from ..controllers.base import SampledController
    from .cases import Case

#: Inputs of the loop step shared by every run of a batch: r, F_true, F_meas, g, q.
_SHARED_INPUTS = [1, 2, 3, 5, 6]
_BATCHED: dict = {}


def batch_chunk_function(controller: "SampledController", size: int, n_sub: int = N_SUB_DEFAULT,
                         sensors=None, jit: bool = True, readings: bool = True,
                         full_logs: bool = True, integrator: str = INTEGRATOR_DEFAULT) -> ca.Function:
    """``chunk(Z0[nz x B], R[6 x C], F_true, F_meas[1 x C], W[12 x B C], g, q, P[np x B], mask[1 x C],
    last[1 x C]) -> (z_end[nz x B], X[5 x B C], U[1 x B C], log_bad[nl x B], log_last[nl x B], LOG, Y)``:
    :data:`CHUNK` samples of ``size`` runs (kept for this process). Column ``k B + b`` of a
    per-sample output is run ``b`` at sample ``k``; ``z_end`` is the state after the chunk.

    Only what a run's record needs leaves the function: the plant's states, the command,
    per log the count of non-finite values over the samples where ``mask`` is 1 and its value
    where ``last`` is 1, the logs whole (``LOG[nl x B C]``) when ``full_logs`` and the readings
    when ``readings``. (Copying CasADi's output
    matrices into NumPy costs more than the loop itself: measured, 8.6 s of a 13.9 s chunk of
    8 VDC runs when the controller's 92 states and 51 logs left it whole.)

    ``jit``: compiled by the C compiler (several seconds once; falls back to CasADi's
    virtual machine without a compiler, the same numbers). ``integrator``, ``n_sub``: the
    plant's integration between samples (:func:`~eha_design.sim.simulation.plant_sample_function`)."""
    profile = _profile(controller, sensors)
    integrator, n_sub = check_integrator(integrator, n_sub)
    key = (id(controller.step), int(size), n_sub, integrator, repr(profile.to_dict()), bool(jit), bool(readings),
           bool(full_logs))
    hit = _BATCHED.get(key)
    if hit is not None and hit[0] is controller.step:
        return hit[1]
    B = int(size)
    step = closed_loop_step_function(controller, n_sub, sensors=profile, integrator=integrator)
    mapped = step.map("loop_batch", "serial", B, _SHARED_INPUTS, []) if B > 1 else step
    acc = mapped.mapaccum("loop_batch_chunk", CHUNK)
    args = acc.mx_in()
    mask, last = ca.MX.sym("mask", 1, CHUNK), ca.MX.sym("last", 1, CHUNK)
    Z, U, LOG, Y = acc(*args)
    nl = LOG.size1()
    by_run = ca.reshape(LOG, nl * B, CHUNK)  # row l + nl b: log l of run b, one column per sample
    # |v| < inf is 0 exactly for inf and NaN; a one-hot row picks a value exactly (v 1 + 0 + ...)
    bad = ca.reshape(ca.mtimes(1 - (ca.fabs(by_run) < ca.inf), mask.T), nl, B)
    final = ca.reshape(ca.mtimes(by_run, last.T), nl, B)
    outs = [Z[:, (CHUNK - 1) * B:], Z[:5, :], U, bad, final] + ([LOG] if full_logs else []) + ([Y] if readings else [])
    names = ["z_end", "X", "U", "log_bad", "log_last"] + (["LOG"] if full_logs else []) + (["Y"] if readings else [])
    # Compiled by CasADi's own JIT in this process's private folder, not through the on-disk
    # cache: the cache's spot check (a fixed input, 1e-9 agreement) fails on a chunk of a
    # hundred closed-loop samples, whose arbitrary start diverges and amplifies last-bit
    # differences; measured, every worker then rebuilt the entry (194 s each).
    f = None
    if jit:
        import shutil
        import tempfile

        from ..numeric.cache import FLAGS  # a long compile: not the forward-only -O3

        folder = tempfile.mkdtemp(prefix="eha_design_batch_jit_")
        opts = {"jit": True, "compiler": "shell", "jit_cleanup": False,
                "jit_options": {"flags": list(FLAGS), "verbose": False, "directory": folder, "cleanup": False}}
        try:
            f = ca.Function("loop_batch_chunk", [*args, mask, last], outs, [*acc.name_in(), "mask", "last"],
                            names, opts)
        except RuntimeError:  # no C compiler: the VM gives the same numbers, slower
            f = None
        finally:
            shutil.rmtree(folder, ignore_errors=True)  # a loaded library needs no file
    if f is None:
        f = ca.Function("loop_batch_chunk", [*args, mask, last], outs, [*acc.name_in(), "mask", "last"], names)
    _BATCHED[key] = (controller.step, f)
    return f


def simulate_batch(
    controller: "SampledController",
    plants_true: Sequence[PlantParams],
    case: "Case",
    gains,
    plant_nominal: PlantParams,
    seeds: Sequence[int],
    n_sub: int = N_SUB_DEFAULT,
    sensors=None,
    jit: bool | None = None,
    size: int | None = None,
    readings: bool = True,
    logs: str = "full",
    integrator: str = INTEGRATOR_DEFAULT,
) -> list[Trajectory]:
    """:func:`~eha_design.sim.simulation.simulate_closed_loop` of ``controller`` on ``case``
    for each ``(plants_true[b], seeds[b])``, all runs in one batch.

    Unlike :func:`simulate_closed_loop`, ``plants_true`` are the simulated plants as given:
    the case's own true-plant modification is not applied on top (a campaign draws the
    true plants itself). ``plant_nominal`` is what the controller believes.

    ``size``: the batch the compiled function is built for (default ``len(plants_true)``);
    fewer runs are padded with copies of the last, whose results are dropped, so that a
    campaign's last, shorter chunk reuses the compiled function. ``jit=None``: compiled
    (as :func:`simulate_closed_loop`).

    What a campaign needs is less than a run's whole record: ``readings=False`` leaves
    ``readings`` ``None``, and ``logs="final"`` keeps of each log column its value at
    ``t_N`` only (``extra[name]`` of length 1; the metrics read the estimates' final values).
    Every log is checked to be finite over the run either way, as in :func:`simulate_closed_loop`.

    ``integrator``, ``n_sub``: as :func:`simulate_closed_loop`'s. Compiled, the runs go one at a
    time through the C sample loop and ``size`` does not matter (see the module docstring).
    """
    n_runs = len(plants_true)
    if n_runs == 0 or len(seeds) != n_runs:
        raise CaseError(f"a batch needs as many seeds as plants ({len(seeds)} seeds, {n_runs} plants)")
    B = n_runs if size is None else int(size)
    if B < n_runs:
        raise CaseError(f"batch size {B} is smaller than the {n_runs} runs given")
    if not math.isclose(controller.Ts, case.Ts, rel_tol=1e-9):
        raise CaseError(f"controller {controller.name!r} runs at Ts = {controller.Ts!r} s, "
                        f"case {case.number} at Ts = {case.Ts!r} s")
    profile = _profile(controller, sensors)
    g = gain_vector(controller, gains)
    q = np.asarray(plant_nominal.as_vector(), dtype=float)
    N = case.n_samples
    if jit is None:
        jit = True
    if logs not in ("full", "final"):
        raise CaseError(f"logs = {logs!r} must be 'full' or 'final'")
    integrator, n_sub = check_integrator(integrator, n_sub)
    R, F = case.reference[:N + 1].T, case.F_load[None, :N + 1]
    x0 = np.asarray(case.x0, dtype=float)
    if jit:
        step = compiled_loop_step(controller, n_sub, profile, integrator)
        if has_sample_loop(step):
            # Each run's whole horizon in one call of the C sample loop: the same numbers as the
            # mapped chunks below, for less CPU (measured: the module docstring).
            trajs = []
            for plant, seed in zip(plants_true, seeds):
                W = noise_inputs(N + 1, int(seed))
                z0 = initial_loop_state(controller, profile, x0, F[0, 0], R[:, 0], g, q, W[:, 0])
                Z, U, LOG, Y = run_chunked(step, z0, R, F, F, W, g, q, np.asarray(plant.as_vector(), dtype=float),
                                           z_rows=5)
                trajs.append(run_record(controller, case, profile, plant, seed, integrator, n_sub, z0, Z[:, :N],
                                        U.reshape(-1), LOG if logs == "full" else LOG[:, -1:],
                                        Y if readings else None, log_bad=~np.all(np.isfinite(LOG), axis=1)))
            return trajs
    f = batch_chunk_function(controller, B, n_sub, profile, bool(jit), readings, logs == "full", integrator)

    pad = list(range(n_runs)) + [n_runs - 1] * (B - n_runs)
    P = np.column_stack([np.asarray(plants_true[b].as_vector(), dtype=float) for b in pad])
    W = np.stack([noise_inputs(N + 1, int(seeds[b])) for b in pad], axis=2)  # rows x samples x runs
    Z0 = np.column_stack([initial_loop_state(controller, profile, x0, F[0, 0], R[:, 0], g, q, W[:, 0, b])
                          for b in pad])

    # Chunk after chunk as run_chunked does; the last chunk is padded (mask 0) and its tail dropped.
    # In place, as run_chunked (measured, one run per batch: 2.8 ms a call through CasADi's
    # matrices against 0.57 ms).
    nl = len(controller.log_names)
    X, U, LOG, Y = [], [], [], []
    log_bad = np.zeros((nl, B))
    buf, evaluate, views, out = bound_buffers(f)
    z_in, r_in, ft_in, fm_in, w_in, g_in, q_in, p_in, mask_in, last_in = views
    # the broadcast inputs, repeated per sample once, as CasADi repeats them for a matrix call
    g_in[:] = g[:, None]
    q_in[:] = q[:, None]
    p_in[:] = np.tile(P, (1, CHUNK))
    z_in[:] = Z0
    for k0 in range(0, N + 1, CHUNK):
        n = min(k0 + CHUNK, N + 1) - k0
        for v, a in zip((r_in, ft_in, fm_in), (R, F, F)):
            v[:, :n] = a[:, k0:k0 + n]
            v[:, n:] = a[:, k0 + n - 1:k0 + n]  # padding as np.pad's "edge"
        w_in[:] = np.pad(W[:, k0:k0 + n, :], ((0, 0), (0, CHUNK - n), (0, 0)), mode="edge").reshape(W.shape[0], -1)
        mask_in[:] = (np.arange(CHUNK) < n)[None, :]
        last_in[:] = (np.arange(CHUNK) == n - 1)[None, :]
        evaluate()
        z_end, x_k, u_k, bad_k, log_last = out[:5]
        z_in[:] = z_end
        X.append(x_k.reshape(5, CHUNK, B)[:, :n].copy())  # a view of the buffer: the next chunk overwrites it
        U.append(u_k.reshape(CHUNK, B)[:n].copy())
        log_bad += bad_k.reshape(nl, B)
        if logs == "full":
            LOG.append(out[5].reshape(nl, CHUNK, B)[:, :n].copy())
        if readings:
            Y.append(out[-1].reshape(-1, CHUNK, B)[:, :n].copy())
    log_last = log_last.reshape(nl, B)
    X, U = np.concatenate(X, axis=1), np.concatenate(U, axis=0)  # 5 x (N+1) x B, (N+1) x B
    LOG = np.concatenate(LOG, axis=1) if logs == "full" else log_last[:, None, :]
    Y = np.concatenate(Y, axis=1) if readings else None

    return [run_record(controller, case, profile, plants_true[b], int(seeds[b]), integrator, n_sub, Z0[:, b],
                       X[:, :N, b], U[:, b].copy(), LOG[:, :, b].copy(), Y[:, :, b].copy() if readings else None,
                       log_bad=log_bad[:, b] > 0)
            for b in range(n_runs)]

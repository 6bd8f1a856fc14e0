"""Many closed loops of one controller on one case as one vectorised CasADi evaluation.

A batch is ``B`` runs that share the controller, its gains, its nominal model, the case's
reference and load, and differ in the true plant ``p`` and the sensor noise ``w``. The
per-sample loop step (:func:`~eha_design.sim.simulation.closed_loop_step_function`) is
``map``-ped over the ``B`` runs (``r, F, g, q`` broadcast), accumulated over
:data:`~eha_design.sim.simulation.CHUNK` samples by ``mapaccum``, and that whole chunk is
compiled as one C function: one call advances all runs by a thousand samples, so the
Python and CasADi call overhead per run-sample vanishes (measured on filter-mode VDC,
Case 1: 1.04 s per run through :func:`simulate_closed_loop` with ``jit=True``, 0.42 s per
run in batches of 8, on a loaded 2-core machine).

Each run in a batch does the arithmetic of its own :func:`simulate_closed_loop`, in the
same order (``map`` evaluates the step once per run): the trajectories are the same
numbers, and a run does not depend on the others in its batch (``tests/test_montecarlo.py``).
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
    JIT_MIN_SAMPLES,
    N_SUB_DEFAULT,
    Trajectory,
    _gain_vector,
    _profile,
    closed_loop_step_function,
    divergence_check,
    initial_loop_state,
)

if TYPE_CHECKING:
    from ..controllers.base import SampledController
    from .cases import Case

#: Inputs of the loop step shared by every run of a batch: r, F_true, F_meas, g, q.
_SHARED_INPUTS = [1, 2, 3, 5, 6]
_BATCHED: dict = {}


def batch_chunk_function(controller: "SampledController", size: int, n_sub: int = N_SUB_DEFAULT,
                         sensors=None, jit: bool = True) -> ca.Function:
    """``chunk(Z0[nz x B], R[6 x C], F_true[1 x C], F_meas[1 x C], W[12 x B C], g, q, P[np x B])
    -> (Z[nz x B C], U[1 x B C], LOG, Y)``: :data:`CHUNK` samples of ``size`` runs (kept for
    this process). Column ``k B + b`` of a per-sample output is run ``b`` at sample ``k``.

    ``jit``: compiled by the C compiler (several seconds once; falls back to CasADi's
    virtual machine without a compiler, the same numbers)."""
    from ..numeric.functions import _jit_dir

    profile = _profile(controller, sensors)
    key = (id(controller.step), int(size), int(n_sub), repr(profile.to_dict()), bool(jit))
    hit = _BATCHED.get(key)
    if hit is not None and hit[0] is controller.step:
        return hit[1]
    step = closed_loop_step_function(controller, n_sub, sensors=profile)
    mapped = step.map("loop_batch", "serial", int(size), _SHARED_INPUTS, []) if size > 1 else step
    acc = mapped.mapaccum("loop_batch_chunk", CHUNK)
    f = acc
    if jit:
        args = acc.mx_in()
        try:
            f = ca.Function("loop_batch_chunk_jit", args, acc(*args), acc.name_in(), acc.name_out(),
                            {"jit": True, "compiler": "shell", "jit_cleanup": False,
                             "jit_options": {"flags": ["-O1"], "verbose": False, "directory": _jit_dir(),
                                             "cleanup": False}})
        except RuntimeError:  # no C compiler: the VM gives the same numbers, slower
            f = acc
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
    logs: Sequence[str] | None = None,
) -> list[Trajectory]:
    """:func:`~eha_design.sim.simulation.simulate_closed_loop` of ``controller`` on ``case``
    for each ``(plants_true[b], seeds[b])``, all runs in one batch.

    Unlike :func:`simulate_closed_loop`, ``plants_true`` are the simulated plants as given:
    the case's own true-plant modification is not applied on top (a campaign draws the
    true plants itself). ``plant_nominal`` is what the controller believes.

    ``size``: the batch the compiled function is built for (default ``len(plants_true)``);
    fewer runs are padded with copies of the last, whose results are dropped, so that a
    campaign's last, shorter chunk reuses the compiled function. ``jit=None``: compile
    when the batch's samples exceed :data:`~eha_design.sim.simulation.JIT_MIN_SAMPLES`.

    Memory: a campaign needs neither the readings nor most logs (150 rows per run-sample
    for VDC under typical sensors, 380 MB for a batch of 8 on Case 5); ``readings=False``
    leaves ``readings`` ``None`` and ``logs`` names the log columns kept in ``extra``
    (default all). Every log is still checked to be finite, as in :func:`simulate_closed_loop`.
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
    g = _gain_vector(controller, gains)
    q = np.asarray(plant_nominal.as_vector(), dtype=float)
    N = case.n_samples
    if jit is None:
        jit = B * (N + 1) > JIT_MIN_SAMPLES
    f = batch_chunk_function(controller, B, n_sub, profile, bool(jit))

    pad = list(range(n_runs)) + [n_runs - 1] * (B - n_runs)
    P = np.column_stack([np.asarray(plants_true[b].as_vector(), dtype=float) for b in pad])
    W = np.stack([noise_inputs(N + 1, int(seeds[b])) for b in pad], axis=2)  # rows x samples x runs
    R, F = case.reference[:N + 1].T, case.F_load[None, :N + 1]
    x0 = np.asarray(case.x0, dtype=float)
    Z0 = np.column_stack([initial_loop_state(controller, profile, x0, F[0, 0], R[:, 0], g, q, W[:, 0, b])
                          for b in pad])

    # Chunk after chunk as run_chunked does; the last chunk is padded and its tail dropped.
    # Kept per chunk: the plant's states, the command, the logs asked for, the readings if asked.
    keep_logs = [k for k, name in enumerate(controller.log_names) if logs is None or name in logs]
    X, U, LOG, Y = [], [], [], []
    log_bad = np.zeros((len(controller.log_names), B), dtype=bool)
    z = Z0
    for k0 in range(0, N + 1, CHUNK):
        n = min(k0 + CHUNK, N + 1) - k0
        cols = [np.pad(a[:, k0:k0 + n], ((0, 0), (0, CHUNK - n)), mode="edge") for a in (R, F, F)]
        w = np.pad(W[:, k0:k0 + n, :], ((0, 0), (0, CHUNK - n), (0, 0)), mode="edge").reshape(W.shape[0], -1)
        z_k, u_k, log_k, y_k = (np.asarray(r).reshape(-1, CHUNK, B)[:, :n, :] for r in f(z, *cols, w, g, q, P))
        X.append(z_k[:5])
        U.append(u_k[0])
        LOG.append(log_k[keep_logs])
        log_bad |= ~np.all(np.isfinite(log_k), axis=1)
        if readings:
            Y.append(y_k)
        z = z_k[:, n - 1, :]
    X, U, LOG = (np.concatenate(a, axis=-2) for a in (X, U, LOG))  # (rows,) x (N+1) x B
    Y = np.concatenate(Y, axis=1) if readings else None

    nc = len(controller.state_names)
    trajs = []
    for b in range(n_runs):
        x = np.vstack([x0, X[:, :N, b].T])
        u = U[:, b]
        reason = divergence_check(x, plants_true[b])
        if not reason and not np.all(np.isfinite(u)):
            reason = f"controller output not finite at sample {int(np.argmax(~np.isfinite(u)))}"
        if not reason and log_bad[:, b].any():
            reason = f"controller log {controller.log_names[int(np.argmax(log_bad[:, b]))]!r} not finite"
        trajs.append(Trajectory(
            t=case.t.copy(), x=x, u=u.copy(), x_ref=np.array(R[0]), F_load=np.array(case.F_load),
            status="diverged" if reason else "ok",
            message=reason or f"case {case.number}, controller {controller.name}, {N} samples, "
                              f"n_sub = {n_sub}, sensors {profile.name}",
            extra={controller.log_names[k]: LOG[j, :, b].copy() for j, k in enumerate(keep_logs)},
            sensors=profile.name, seed=int(seeds[b]),
            readings=Y[:, :, b].T.copy() if readings else None, c0=Z0[5:5 + nc, b].copy()))
    return trajs

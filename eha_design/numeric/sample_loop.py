"""A closed loop's samples stepped in C: a few lines of C, compiled into the per-sample
function's own library, call it sample after sample and write each sample's outputs
straight into the caller's arrays.

Why: ``simulate``'s loop ran 1.36-1.42x the cost of its C arithmetic (``eha-design bench
loop``). The step itself was the same compiled code either way; the rest was the loop
around it, a 100-sample ``mapaccum`` chunk (its per-sample copies of the 114 loop states
and the outputs through work memory) called 200 times from Python (NumPy copies in and out
of the chunk's buffers). Here one C call runs the whole horizon: the state goes back and
forth between two buffers, and each sample's outputs land in column ``k`` of the result.

Measured (VDC, Case 1, typical sensors; two turns of five, alternating with the chunked
loop's commit): 2.17-2.21 us a sample, 45-46x real time, 1.23-1.26x the C floor, against
2.46-2.48 us and 1.40-1.42x in chunks. What is left over the floor is the noise draw (1.8 ms
a run), the initial state (1 ms) and the writes of the logged columns.

The arithmetic is the step's, in the same order, so the numbers are the chunked loop's bit
for bit (``tests/test_sample_loop.py``). The loop step must have the shape
``f(z, col_1, ..., col_m, fixed_1, ...) -> (z_next, out_1, ...)``: ``z`` carried from sample
to sample, ``col_j`` one column a sample, ``fixed_j`` the same every sample.
"""

from __future__ import annotations

import ctypes

import casadi as ca
import numpy as np


def driver_name(f: ca.Function) -> str:
    """The C symbol of ``f``'s sample loop."""
    return f"eha_loop_{f.name()}"


def driver_source(f: ca.Function, n_cols: int) -> str:
    """C source of ``eha_loop_<f>(n, z0, cols, fixed, outs, z_keep, z_rows)``, to be
    compiled after CasADi's code of ``f`` (it calls ``f`` and ``f_work`` by name).

    Runs ``n`` samples from ``z0``; ``cols[j]`` holds ``n`` columns of input ``1 + j``,
    ``fixed[j]`` input ``1 + n_cols + j``; ``outs[j]`` receives ``n`` columns of output
    ``1 + j``; ``z_keep`` the first ``z_rows`` entries of each sample's ``z_next``. Returns 0,
    1 when ``f`` failed at a sample, 2 when out of memory.
    """
    name, n_in, n_out = f.name(), f.n_in(), f.n_out()
    n_fixed = n_in - 1 - n_cols
    if n_cols < 1 or n_fixed < 0 or n_out < 1 or f.nnz_out(0) != f.nnz_in(0):
        raise ValueError(f"{name}: not a loop step f(z, columns..., fixed...) -> (z_next, ...)")
    nz = f.nnz_in(0)
    col_nnz = ", ".join(str(f.nnz_in(1 + j)) for j in range(n_cols))
    out_nnz = ", ".join(str(f.nnz_out(1 + j)) for j in range(n_out - 1)) or "0"
    return f"""
/* eha_design.numeric.sample_loop: the samples of {name}, stepped in C */
#include <stdlib.h>
#include <string.h>
CASADI_SYMBOL_EXPORT int {driver_name(f)}(casadi_int n, const casadi_real* z0, const casadi_real** cols,
    const casadi_real** fixed, casadi_real** outs, casadi_real* z_keep, casadi_int z_rows) {{
  static const casadi_int col_nnz[{n_cols}] = {{{col_nnz}}};
  static const casadi_int out_nnz[{max(n_out - 1, 1)}] = {{{out_nnz}}};
  casadi_int sz_arg, sz_res, sz_iw, sz_w, k, j;
  const casadi_real** arg;
  casadi_real **res, *w, *zbuf, *za, *zb, *zt;
  casadi_int* iw;
  int rc = 0;
  {name}_work(&sz_arg, &sz_res, &sz_iw, &sz_w);
  if (sz_arg < {n_in}) sz_arg = {n_in};
  if (sz_res < {n_out}) sz_res = {n_out};
  arg = malloc(sizeof(*arg) * (size_t)sz_arg);
  res = malloc(sizeof(*res) * (size_t)sz_res);
  iw = malloc(sizeof(*iw) * (size_t)(sz_iw > 0 ? sz_iw : 1));
  w = malloc(sizeof(*w) * (size_t)(sz_w > 0 ? sz_w : 1));
  zbuf = malloc(sizeof(*zbuf) * 2 * {nz});
  if (!arg || !res || !iw || !w || !zbuf) {{
    rc = 2;
  }} else {{
    za = zbuf;
    zb = zbuf + {nz};
    memcpy(za, z0, sizeof(*za) * {nz});
    for (j = 0; j < {n_fixed}; ++j) arg[1 + {n_cols} + j] = fixed[j];
    for (k = 0; k < n; ++k) {{
      arg[0] = za;
      for (j = 0; j < {n_cols}; ++j) arg[1 + j] = cols[j] + k * col_nnz[j];
      res[0] = zb;
      for (j = 0; j < {n_out - 1}; ++j) res[1 + j] = outs[j] + k * out_nnz[j];
      if ({name}(arg, res, iw, w, 0)) {{
        rc = 1;
        break;
      }}
      memcpy(z_keep + k * z_rows, zb, sizeof(*zb) * (size_t)z_rows);
      zt = za;
      za = zb;
      zb = zt;
    }}
  }}
  free(arg);
  free(res);
  free(iw);
  free(w);
  free(zbuf);
  return rc;
}}
"""


class SampleLoop:
    """The compiled sample loop of ``f`` (``c_function``: its ctypes symbol, from the library
    that holds ``f``; a ctypes function keeps its library loaded)."""

    def __init__(self, f: ca.Function, n_cols: int, c_function):
        self.f, self.n_cols, self._fn = f, int(n_cols), c_function
        c_function.restype = ctypes.c_int
        c_function.argtypes = [ctypes.c_longlong, ctypes.c_void_p, ctypes.c_void_p, ctypes.c_void_p,
                               ctypes.c_void_p, ctypes.c_void_p, ctypes.c_longlong]

    def __call__(self, z0, cols: list, fixed: list, z_rows: int | None = None) -> tuple[np.ndarray, ...]:
        """``(Z, out_1, ...)``: ``Z`` the first ``z_rows`` (default all) entries of every
        sample's ``z_next``, each ``out_j`` one column a sample, as ``f.mapaccum`` would give."""
        f, m = self.f, self.n_cols
        z = np.ascontiguousarray(np.asarray(z0, dtype=float).ravel())
        if z.size != f.nnz_in(0) or len(cols) != m or len(fixed) != f.n_in() - 1 - m:
            raise ValueError(f"{f.name()}: sample loop called with the wrong inputs")
        cs = [np.asfortranarray(np.atleast_2d(np.asarray(c, dtype=float))) for c in cols]
        N = cs[0].shape[1]
        for j, c in enumerate(cs):
            if c.shape != (f.nnz_in(1 + j), N):
                raise ValueError(f"{f.name()}: input {f.name_in(1 + j)} has shape {c.shape}, "
                                 f"expected ({f.nnz_in(1 + j)}, {N})")
        fx = [np.ascontiguousarray(np.asarray(v, dtype=float).ravel(order="F")) for v in fixed]
        for j, v in enumerate(fx):
            if v.size != f.nnz_in(1 + m + j):
                raise ValueError(f"{f.name()}: input {f.name_in(1 + m + j)} has {v.size} entries, "
                                 f"expected {f.nnz_in(1 + m + j)}")
        rows = f.nnz_in(0) if z_rows is None else int(z_rows)
        keep = np.empty((rows, N), order="F")
        outs = [np.empty((f.nnz_out(1 + j), N), order="F") for j in range(f.n_out() - 1)]

        def pointers(arrays):
            return (ctypes.c_void_p * max(len(arrays), 1))(*[a.ctypes.data for a in arrays])

        rc = self._fn(N, z.ctypes.data, pointers(cs), pointers(fx), pointers(outs), keep.ctypes.data, rows)
        if rc:
            raise RuntimeError(f"{f.name()}: the compiled sample loop failed (code {rc})")
        return (keep, *outs)

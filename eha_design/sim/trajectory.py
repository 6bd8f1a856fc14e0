"""A simulated run as data (:class:`Trajectory`) and its CSV form.

Its own module, importing NumPy alone, so that the process that draws ``simulate``'s figures
receives a run without importing CasADi (0.2 s on the command's critical path)."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import atomic_write_text

#: The trajectory CSV's first columns (the extra columns follow).
CSV_HEADER = ("t", "x", "v", "P", "w", "i", "u", "x_ref", "F_load")


@dataclass(frozen=True)
class Trajectory:
    """A simulated run, one row per sample instant ``t_k = k Ts``.

    Attributes
    ----------
    t : ndarray, shape (N+1,)
        Time [s].
    x : ndarray, shape (N+1, 5)
        States ``x_e [m], v_e [m/s], P_e [Pa], w_e [rad/s], i_e [A]``.
    u : ndarray, shape (N+1,)
        Commanded voltage held from ``t_k`` to ``t_{k+1}`` [V]. In open loop the last row
        repeats; in closed loop it is the controller's command at ``t_N`` (not applied).
    x_ref : ndarray, shape (N+1,)
        Reference position [m] (zeros in open loop).
    F_load : ndarray, shape (N+1,)
        Load force [N].
    status : str
        ``"ok"`` or ``"diverged"``.
    message : str
        Human-readable outcome.
    extra : dict
        Further named columns (for example parameter estimates), each shape (N+1,).
    sensors : str
        Name of the sensor profile of the run (``"ideal"`` in open loop).
    seed : int
        Seed of its sensor noise.
    readings : ndarray, shape (N+1, 6), or None
        What the controller read at each sample (closed loop; unmeasured signals read 0).
    c0 : ndarray or None
        The controller's state at ``t = 0`` (closed loop).
    """

    t: np.ndarray
    x: np.ndarray
    u: np.ndarray
    x_ref: np.ndarray
    F_load: np.ndarray
    status: str = "ok"
    message: str = ""
    extra: dict = field(default_factory=dict)
    sensors: str = "ideal"
    seed: int = 0
    readings: np.ndarray | None = None
    c0: np.ndarray | None = None

    @property
    def diverged(self) -> bool:
        return self.status == "diverged"

    def to_csv_text(self) -> str:
        """CSV text with header ``t,x,v,P,w,i,u,x_ref,F_load`` and then the extra columns."""
        names = list(CSV_HEADER) + list(self.extra)
        cols = [self.t, *self.x.T, self.u, self.x_ref, self.F_load, *self.extra.values()]
        data = np.column_stack(cols)
        # one %-format for the whole table ("%.10g" prints what f"{v:.10g}" prints): a
        # formatting call per value cost more than the compiled run, one per row 0.85 s
        # against 0.69 s on Case 1's 20 001 rows of the VDC (medians of 5, one process)
        row = ",".join(["%.10g"] * data.shape[1]) + "\n"
        return ",".join(names) + "\n" + (row * data.shape[0]) % tuple(data.ravel().tolist())

    def write_csv(self, path: str | Path) -> Path:
        """Write :meth:`to_csv_text` atomically."""
        return atomic_write_text(path, self.to_csv_text())

r"""Which uncertain parameters a run excites, and whether their estimates approach the truth.

An adaptive law learns a parameter only if the run *excites* it (persistence of
excitation): the parameter must contribute to what its subsystem has to supply, and its
contribution must not be reproducible by the other parameters of the same subsystem.
The VDC step logs every regressor entry as ``Y_<name>`` (the same expressions the update
functions ``s = e_i Y_i`` use), so this is measured on the run itself.

For subsystem ``i`` with true parameters ``theta_k`` and logged regressors ``Y_k(t)``, the
columns ``c_k(t) = theta_k Y_k(t)`` over the metric window are the parameters'
contributions to the subsystem's required effort, and

* ``share_k = rms(c_k) / sqrt(sum_j rms(c_j)^2)``: the part of the subsystem's
  parametric effort that is ``theta_k``'s;
* ``independence_k = |c_k - proj(c_k)| / |c_k|`` with ``proj`` the least-squares fit by
  the other columns of the subsystem: 1 for a column orthogonal to the others, 0 for one
  they reproduce exactly (then only a combination is identifiable, never ``theta_k``);
* excited when ``share >= SHARE_MIN`` and ``independence >= INDEPENDENCE_MIN``.

Whether an estimate approaches its true value over the run:
``progress = (theta_hat_end - theta_hat_0) / (theta - theta_hat_0)`` (1: reached, 0: did not
move, negative: moved away); a parameter whose start is its true value has no progress,
only a drift ``(theta_hat_end - theta) / |theta|``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Mapping

import numpy as np

#: A parameter is "excited" when its contribution is at least this share of its subsystem's
#: parametric effort ...
SHARE_MIN = 0.01
#: ... and at least this part of its column is independent of the other columns.
INDEPENDENCE_MIN = 0.05


@dataclass(frozen=True)
class ParameterExcitation:
    """Excitation of one parameter over a run's window and what its estimate did."""

    name: str
    subsystem: str
    share: float
    independence: float
    start: float
    end: float
    true: float

    @property
    def excited(self) -> bool:
        return self.share >= SHARE_MIN and self.independence >= INDEPENDENCE_MIN

    @property
    def progress(self) -> float | None:
        """Fraction of the way from the start to the true value covered (None: start = true)."""
        gap = self.true - self.start
        if gap == 0 or not math.isfinite(gap) or abs(gap) <= 1e-12 * max(abs(self.true), 1e-300):
            return None
        return (self.end - self.start) / gap

    @property
    def drift(self) -> float:
        """``(end - true) / |true|`` (relative error at the end of the run)."""
        return (self.end - self.true) / abs(self.true) if self.true else self.end - self.true

    @property
    def approaches(self) -> bool:
        """The estimate ended closer to the true value than it started."""
        return abs(self.end - self.true) < abs(self.start - self.true)


def column_excitation(columns: Mapping[str, np.ndarray]) -> dict[str, tuple[float, float]]:
    """``{name: (share, independence)}`` of the columns of one subsystem (module docstring)."""
    names = list(columns)
    if not names:
        return {}
    C = np.column_stack([np.asarray(columns[n], dtype=float) for n in names])
    if not np.all(np.isfinite(C)):
        raise ValueError("regressor columns are not finite")
    norms = np.linalg.norm(C, axis=0)  # sqrt(N) rms: the shares are ratios of these
    total = float(np.linalg.norm(norms))
    out = {}
    for k, n in enumerate(names):
        if norms[k] == 0.0:
            out[n] = (0.0, 0.0)
            continue
        # Unit columns keep the least squares well conditioned across units.
        ck = C[:, k] / norms[k]
        others = [j for j in range(len(names)) if j != k and norms[j] > 0.0]
        indep = 1.0
        if others:
            Co = C[:, others] / norms[others]
            beta, *_ = np.linalg.lstsq(Co, ck, rcond=None)
            indep = min(1.0, float(np.linalg.norm(ck - Co @ beta)))
        out[n] = (float(norms[k] / total), indep)
    return out


def excitation_report(traj, case, plant, design: str | None = None) -> list[ParameterExcitation]:
    """The excitation of every uncertain parameter of ``design`` over ``case``'s window in
    the VDC run ``traj`` (its log must hold ``Y_*`` and ``*_hat``), with the true values of
    ``case.true_plant(plant)``."""
    from ..vdc.design import derive, load_design
    from ..controllers.vdc import true_parameter_values

    der = derive(load_design(design))
    true = true_parameter_values(case.true_plant(plant), design)
    w = case.window
    rows = []
    for s in der.design.subsystems:
        missing = [f"Y_{p.name}" for p in s.parameters if f"Y_{p.name}" not in traj.extra]
        if missing:
            raise ValueError(f"the run does not log the regressors {', '.join(missing)} (not a VDC run?)")
        cols = {p.name: true[f"{p.name}_hat"] * traj.extra[f"Y_{p.name}"][w] for p in s.parameters}
        exc = column_excitation(cols)
        for p in s.parameters:
            hat = traj.extra[f"{p.name}_hat"]
            rows.append(ParameterExcitation(p.name, s.name, *exc[p.name], float(hat[0]), float(hat[-1]),
                                            float(true[f"{p.name}_hat"])))
    return rows


def excitation_table(rows: list[ParameterExcitation]) -> str:
    """A Markdown table of :func:`excitation_report`'s rows."""
    out = ["| parameter | subsystem | share | independence | excited | start | end | true | progress |",
           "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        prog = r.progress
        ptxt = f"{prog:+.3f}" if prog is not None else f"(start = true; drift {r.drift:+.2e})"
        out.append(f"| {r.name} | {r.subsystem} | {r.share:.3g} | {r.independence:.3g} | "
                   f"{'yes' if r.excited else 'no'} | {r.start:.4g} | {r.end:.4g} | {r.true:.4g} | {ptxt} |")
    return "\n".join(out)


def excitation_summary(rows: list[ParameterExcitation]) -> str:
    """One sentence: how far the excited estimates ended from their true values (the largest
    relative error and whose), the issue's measure of identification."""
    excited = [r for r in rows if r.excited]
    if not excited:
        return "The run excites no parameter."
    worst = max(excited, key=lambda r: abs(r.drift))
    return (f"The {len(excited)} excited estimates end within {100 * abs(worst.drift):.2g} % of their true values "
            f"(the largest error: {worst.name}, {100 * worst.drift:+.2g} %).")

"""Helpers shared by the baseline controllers: parameter access, limits, loop analysis."""

from __future__ import annotations

import casadi as ca
import numpy as np

from ..plant.params import PARAMETER_NAMES, PlantParams

#: Index of each plant parameter in the ``q`` / ``p`` vectors.
PIDX = {n: k for k, n in enumerate(PARAMETER_NAMES)}


def qget(q: ca.SX, name: str) -> ca.SX:
    """The entry ``name`` of a parameter vector ordered as ``PARAMETER_NAMES``."""
    return q[PIDX[name]]


def clamp(v: ca.SX, lo: ca.SX, hi: ca.SX) -> ca.SX:
    """``min(max(v, lo), hi)``."""
    return ca.fmin(ca.fmax(v, lo), hi)


def sat_unit(v: ca.SX) -> ca.SX:
    """The boundary-layer switching function ``sat(v)`` = ``v`` clipped to ``[-1, 1]``."""
    return ca.fmin(ca.fmax(v, -1.0), 1.0)


def design_operating_point(plant: PlantParams, v_op: float) -> tuple[np.ndarray, float]:
    """State and voltage at which the baselines' design linearises the plant.

    The piston moves at ``v_op`` (so the friction contributes its sliding slope, not the
    1/beta-steep slope of the tanh at rest), everything else at zero, and the voltage is
    half the bus voltage (beyond the dead zone, so that ``B`` is the dead zone's slope).
    """
    return np.array([0.0, v_op, 0.0, 0.0, 0.0]), 0.5 * plant.u_max


def frequency_response(Ad: np.ndarray, Bd: np.ndarray, Cd: np.ndarray, w: float, Ts: float) -> complex:
    """``C (zI - A)^-1 B`` at ``z = exp(j w Ts)`` for a SISO discrete system."""
    z = np.exp(1j * w * Ts)
    n = Ad.shape[0]
    return complex((Cd @ np.linalg.solve(z * np.eye(n) - Ad, Bd)).item())


def frequency_responses(Ad: np.ndarray, Bd: np.ndarray, Cd: np.ndarray, w: np.ndarray, Ts: float) -> np.ndarray:
    """:func:`frequency_response` on a grid of frequencies, as one batched solve (a margin
    check evaluates thousands of points; one solve per point in Python cost ~1 s each)."""
    z = np.exp(1j * np.asarray(w, dtype=float) * Ts)
    n = Ad.shape[0]
    M = z[:, None, None] * np.eye(n) - Ad
    X = np.linalg.solve(M, np.broadcast_to(Bd.astype(complex), (len(z),) + Bd.shape))
    return (Cd @ X)[:, 0, 0]


def loop_margins(Ad: np.ndarray, Bd: np.ndarray, Cd: np.ndarray, Cz, Ts: float) -> tuple[float, float]:
    """Gain margin (ratio) and phase margin [deg] of the discrete loop ``Cz(z) G(z)``.

    ``G = Cd (zI - Ad)^-1 Bd`` is evaluated by linear solves (transfer-function polynomials
    of this plant are numerically useless: near pole-zero cancellations, the position
    integrator, the lightly damped 553 Hz piston mode); ``control.margin`` is given the
    resulting magnitude and phase on a dense logarithmic grid up to the Nyquist frequency,
    refined around ``Ad``'s lightly damped modes, where a resonance could hide between
    grid points. ``Cz`` is a callable ``z -> complex`` (the controller's response).
    """
    import warnings

    import control

    w_nyq = np.pi / Ts
    grid = [np.logspace(-1, np.log10(w_nyq), 4000)[:-1]]
    for lam in np.linalg.eigvals(Ad):
        wn = abs(np.angle(lam)) / Ts
        if 1e-3 * w_nyq < wn < w_nyq:
            grid.append(wn * (1 + np.linspace(-0.05, 0.05, 201)))
    w = np.unique(np.concatenate(grid))
    w = w[w < w_nyq]
    L = frequency_responses(Ad, Bd, Cd, w, Ts) * np.array([Cz(z) for z in np.exp(1j * w * Ts)])
    mag = np.abs(L)
    phase = np.degrees(np.unwrap(np.angle(L)))
    # unwrap starts at the first point; put the low-frequency phase in (-360, 0]
    phase -= 360.0 * np.ceil(phase[0] / 360.0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        gm, pm, _, _ = control.margin(mag, phase, w)
    gm = float("inf") if gm is None or not np.isfinite(gm) else float(gm)
    pm = float("inf") if pm is None or not np.isfinite(pm) else float(pm)
    return gm, pm

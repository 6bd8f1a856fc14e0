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
    return margins_from_response(mag, phase)


def _crossings(f: np.ndarray) -> np.ndarray:
    """Fractional indices where the sampled ``f`` changes sign (linear interpolation)."""
    k = np.flatnonzero(np.sign(f[:-1]) * np.sign(f[1:]) < 0)
    return k + f[k] / (f[k] - f[k + 1])


def _at(x: np.ndarray, s: np.ndarray) -> np.ndarray:
    """``x`` at fractional indices ``s``."""
    k = np.minimum(np.floor(s).astype(int), len(x) - 2)
    return x[k] + (s - k) * (x[k + 1] - x[k])


def margins_from_response(mag: np.ndarray, phase_deg: np.ndarray) -> tuple[float, float]:
    """Gain margin (ratio) and phase margin [deg] of a loop sampled on a dense frequency grid:
    the smallest over every crossing of ``|L| = 1`` of ``180 + phase`` (wrapped to
    (-180, 180]), and over every crossing of ``phase = -180 (mod 360)`` of ``1/|L|``; ``inf``
    where there is no crossing. Crossings are interpolated linearly between grid points
    (log magnitude), which on the grids of :func:`loop_margins` agrees with a spline to far
    below the 0.1 deg the designs report; python-control's FRD margin spent seconds per call
    in spline root finding."""
    logm = np.log(mag)
    s_gc = _crossings(logm)
    pm = float(np.min((_at(phase_deg, s_gc) + 180.0 + 180.0) % 360.0 - 180.0)) if s_gc.size else float("inf")
    gms = []
    for k in range(int(np.floor(np.min(phase_deg) / 360.0)) - 1, int(np.ceil(np.max(phase_deg) / 360.0)) + 1):
        s_pc = _crossings(phase_deg - (-180.0 + 360.0 * k))
        gms += list(np.exp(-_at(logm, s_pc)))
    gm = float(min(gms)) if gms else float("inf")
    return gm, pm

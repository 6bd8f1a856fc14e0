"""Figures of closed-loop runs (matplotlib, Agg backend): returned, never shown.

Only the command line imports this module; it computes nothing but what it draws.

Drawing is kept cheap, since ``simulate`` writes its figures on every run: figures are
plain :class:`~matplotlib.figure.Figure` objects (no pyplot, no figure manager), laid out
with fixed margins rather than the constrained-layout engine (which measured every tick
label: ~1 s per figure), titles sit at a fixed height, and a long trace is drawn as its min/max envelope over at most
:data:`MAX_POINTS` bins - the pixels the full trace would cover, peaks included.
"""

from __future__ import annotations

from typing import Mapping, Sequence

import numpy as np
from matplotlib.figure import Figure
from matplotlib.ticker import ScalarFormatter

from ..sim.metrics import ESTIMATE_SUFFIX, estimate_names
from ..sim.trajectory import Trajectory

#: Resolution of every PNG figure the commands and the report write [dots per inch].
PNG_DPI = 110
#: Bins of a drawn trace: a 1000-pixel-wide axes shows no more.
MAX_POINTS = 2000
#: Axes titles at a fixed height: matplotlib otherwise places each one above its tick labels
#: by measuring them (``_update_title_position``: a quarter of simulate's figure time).
TITLE_Y = 1.0
#: Value ticks of a parameter-estimate panel (each tick is a few artists to build and draw;
#: the 14 small panels of the VDC with the default ~8 each: half of that figure's drawing, profiled).
ESTIMATE_TICKS = 4


def envelope(t: np.ndarray, y: np.ndarray, n: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """``(t, y)`` reduced to the minimum and the maximum of ``y`` in each of ``n`` bins
    (in time order within a bin), or unchanged when it is short: the line drawn through
    them covers the same pixels as the full trace."""
    t, y = np.asarray(t), np.asarray(y)
    m = len(y) // n
    if m < 2:
        return t, y
    k = n * m
    tb, yb = t[:k].reshape(n, m), y[:k].reshape(n, m)
    lo, hi = np.argmin(yb, axis=1), np.argmax(yb, axis=1)
    first, second = np.minimum(lo, hi), np.maximum(lo, hi)
    rows = np.arange(n)
    ti = np.stack([tb[rows, first], tb[rows, second]], axis=1).ravel()
    yi = np.stack([yb[rows, first], yb[rows, second]], axis=1).ravel()
    return np.concatenate([ti, t[k:]]), np.concatenate([yi, y[k:]])


def _subplots(rows: int, cols: int, figsize: tuple[float, float], **kw):
    """A figure and its axes grid, with fixed margins (see the module docstring)."""
    fig = Figure(figsize=figsize)
    axes = fig.subplots(rows, cols, **kw)
    h_in = figsize[1]
    fig.subplots_adjust(left=0.1 if cols == 1 else 0.08, right=0.97, top=1 - 0.8 / h_in, bottom=0.5 / h_in,
                        hspace=0.45 if rows > 1 else 0.2, wspace=0.28)
    return fig, axes

_LABELLED = Sequence[tuple[str, Trajectory]]


def _as_list(trajs: Trajectory | _LABELLED) -> list[tuple[str, Trajectory]]:
    if isinstance(trajs, Trajectory):
        return [("", trajs)]
    return list(trajs)


def tracking_error_figure(trajs: Trajectory | _LABELLED, window_start: float | None = None,
                          title: str = "") -> Figure:
    """Position tracking error ``x_e - x_ed`` [um] vs time; several labelled runs overlay.

    Parameters
    ----------
    trajs : Trajectory or sequence of (label, Trajectory)
        The runs.
    window_start : float, optional
        Start of the metric window [s], shaded.
    title : str
        Figure title.
    """
    fig, (ax0, ax1) = _subplots(2, 1, (8, 6), sharex=True)
    for label, tr in _as_list(trajs):
        ax0.plot(*envelope(tr.t, tr.x[:, 0] * 1e3), label=f"x_e {label}".strip())
        ax1.plot(*envelope(tr.t, (tr.x[:, 0] - tr.x_ref) * 1e6), label=label or None, lw=0.8)
    tr0 = _as_list(trajs)[0][1]
    ax0.plot(*envelope(tr0.t, tr0.x_ref * 1e3), "k--", lw=0.8, label="x_ed")
    ax0.set_ylabel("position [mm]")
    ax0.legend(loc="upper right", fontsize="small")
    ax1.set_ylabel("error x_e - x_ed [um]")
    ax1.set_xlabel("t [s]")
    if window_start is not None:
        for ax in (ax0, ax1):
            ax.axvspan(tr0.t[0], window_start, color="0.9", zorder=0)
        # the start-up transient would set the scale; show the window's error range
        errs = [(tr.x[:, 0] - tr.x_ref)[tr.t >= window_start] * 1e6 for _, tr in _as_list(trajs)]
        lim = max((float(np.max(np.abs(e))) for e in errs if e.size), default=0.0)
        if np.isfinite(lim) and lim > 0:
            ax1.set_ylim(-1.2 * lim, 1.2 * lim)
    if any(label for label, _ in _as_list(trajs)):
        ax1.legend(loc="upper right", fontsize="small")
    fig.suptitle(title or "tracking error")
    return fig


#: Length of the zoomed view of the effort figures [s]: long enough to see the command's
#: shape at 10 kHz (500 samples), short enough to see every sample-to-sample jump.
ZOOM_S = 0.05


def voltage_current_figure(trajs: Trajectory | _LABELLED, u_max: float | None = None,
                           i_max: float | None = None, title: str = "", window_start: float | None = None,
                           zoom: float = ZOOM_S) -> Figure:
    """Commanded voltage [V] and motor current [A], one pair of axes per run, each run's whole
    horizon on the left and a ``zoom``-second view on the right, with the limits if given.

    Overlaid at 10 kHz, a chattering command becomes a solid block that hides the other
    runs, so every run gets its own axes; the zoom (centred in the scored window, from
    ``window_start`` to the end) shows what the drive sees sample by sample.
    """
    runs = _as_list(trajs)
    n = len(runs)
    fig, axes = _subplots(2 * n, 2, (11, 1.9 * 2 * n + 0.8),
                             squeeze=False, gridspec_kw={"width_ratios": [2, 1]})
    t_all = runs[0][1].t
    # the zoom: the stretch of the scored window where some run steps its voltage hardest
    z0, z1 = max((_worst_stretch(tr, window_start, zoom) for _, tr in runs), key=lambda s: s[2])[:2]
    for k, (label, tr) in enumerate(runs):
        pre = f"{label}: " if label else ""
        for row, (sig, lim, name) in enumerate(((tr.u, u_max, "u [V]"), (tr.x[:, 4], i_max, "i_e [A]"))):
            for col in (0, 1):
                ax = axes[2 * k + row, col]
                sel = slice(None) if col == 0 else (tr.t >= z0) & (tr.t <= z1)
                ax.plot(*envelope(tr.t[sel], sig[sel]), lw=0.6 if col == 0 else 0.9, color=f"C{k}",
                        drawstyle="steps-post" if col == 1 else "default")
                if lim is not None:
                    ax.axhline(lim, color="r", ls=":", lw=0.8)
                    ax.axhline(-lim, color="r", ls=":", lw=0.8)
                if col == 0:
                    ax.set_ylabel(f"{pre}{name}", fontsize="small")
                    if window_start is not None:
                        ax.axvspan(t_all[0], window_start, color="0.9", zorder=0)
                        ax.axvspan(z0, z1, color="y", alpha=0.3, zorder=0)
    axes[0, 0].set_title("whole run (grey: start-up, yellow: the zoom)" if window_start is not None else "whole run",
                         fontsize="small", y=TITLE_Y)
    axes[0, 1].set_title(f"zoom: the {zoom * 1e3:g} ms of largest voltage steps (t = {z0:.3f} s)",
                         fontsize="small", y=TITLE_Y)
    axes[-1, 0].set_xlabel("t [s]")
    axes[-1, 1].set_xlabel("t [s]")
    fig.suptitle(title or "voltage and current")
    return fig


def _worst_stretch(tr: Trajectory, window_start: float | None, length: float) -> tuple[float, float, float]:
    """``(t0, t1, sum)``: the ``length`` seconds after ``window_start`` with the largest sum of
    squared voltage increments, and that sum (the whole run when it is shorter)."""
    t = tr.t
    start = t[0] if window_start is None else window_start
    n = max(1, int(round(length / max(t[1] - t[0], 1e-12)))) if t.size > 1 else 1
    idx = np.flatnonzero(t >= start)
    if idx.size <= n + 1:
        return float(t[0]), float(t[-1]), float(np.sum(np.diff(np.nan_to_num(tr.u)) ** 2))
    du2 = np.diff(np.nan_to_num(tr.u[idx[0]:])) ** 2
    sums = np.convolve(du2, np.ones(n), "valid")
    j = int(np.argmax(sums))
    k = idx[0] + j
    return float(t[k]), float(t[min(k + n, t.size - 1)]), float(sums[j])


def pressure_figure(trajs: Trajectory | _LABELLED, P_max: float | None = None, title: str = "") -> Figure:
    """Load pressure ``P_e`` [MPa] vs time (and the load force [kN] when there is one)."""
    runs = _as_list(trajs)
    loaded = any(np.any(tr.F_load != 0) for _, tr in runs)
    fig, axes = _subplots(2 if loaded else 1, 1, (8, 6 if loaded else 3.5), sharex=True, squeeze=False)
    ax = axes[0, 0]
    for label, tr in runs:
        ax.plot(*envelope(tr.t, tr.x[:, 2] / 1e6), lw=0.8, label=label or None)
    if P_max is not None:
        ax.axhline(P_max / 1e6, color="r", ls=":", lw=0.8)
        ax.axhline(-P_max / 1e6, color="r", ls=":", lw=0.8)
    ax.set_ylabel("P_e [MPa]")
    if loaded:
        axes[1, 0].plot(*envelope(runs[0][1].t, runs[0][1].F_load / 1e3), "k", lw=0.6)
        axes[1, 0].set_ylabel("F_e [kN]")
    axes[-1, 0].set_xlabel("t [s]")
    if any(label for label, _ in runs):
        ax.legend(loc="upper right", fontsize="small")
    fig.suptitle(title or "pressure")
    return fig


#: Estimates per panel when no grouping is given (enough lines to tell apart by colour).
ESTIMATES_PER_PANEL = 5
#: The band drawn around 1 on the estimate panels: the issue's "within 10 % of the true value".
ESTIMATE_BAND = 0.10


def estimates_figure(traj: Trajectory, true_values: Mapping[str, float] | None = None,
                     names: Sequence[str] | None = None, title: str = "",
                     groups: Sequence[tuple[str, Sequence[str]]] | None = None) -> Figure:
    """Every parameter estimate over time as a fraction of its true value (of its start where
    the true value is not known or is 0), one panel per group, with a band of
    +-:data:`ESTIMATE_BAND` around 1: converged estimates lie in the band.

    Fourteen estimates of different units and magnitudes are then read on one scale, and a
    panel per subsystem (not per estimate) keeps the figure a few axes to draw.

    Parameters
    ----------
    traj : Trajectory
        A run whose ``extra`` holds ``<name>_hat`` columns.
    true_values : mapping, optional
        True values by the estimate's column name (``m_e_hat``, as
        :func:`eha_design.controllers.vdc.true_parameter_values` gives them) or by the
        parameter's name without ``_hat`` (a plant's :meth:`as_dict`).
    names : sequence of str, optional
        Columns to draw; default :func:`estimate_names`.
    groups : sequence of (label, names), optional
        Panels and the estimate columns in each (a VDC controller's subsystems,
        ``controller.aux["estimate_groups"]``); default: :data:`ESTIMATES_PER_PANEL`
        estimates per panel in log order. Estimates in no group go to a last panel.
    """
    names = list(estimate_names(traj) if names is None else names)
    if not names:
        raise ValueError("the trajectory has no logged estimates to plot")
    panels = [(label, [n for n in members if n in names]) for label, members in (groups or ())]
    panels = [(label, members) for label, members in panels if members]
    grouped = {n for _, members in panels for n in members}
    rest = [n for n in names if n not in grouped]
    step = ESTIMATES_PER_PANEL
    panels += [("estimates" if not panels else "other", rest[k:k + step]) for k in range(0, len(rest), step)]
    true_values = dict(true_values or {})
    fig, axes = _subplots(len(panels), 1, (9, 1.9 * len(panels) + 1), sharex=True, squeeze=False)
    for ax, (label, members) in zip(axes[:, 0], panels):
        ax.axhspan(1 - ESTIMATE_BAND, 1 + ESTIMATE_BAND, color="0.9", zorder=0)
        ax.axhline(1.0, color="k", ls="--", lw=0.8)
        for name in members:
            v = np.asarray(traj.extra[name], dtype=float)
            key = name[: -len(ESTIMATE_SUFFIX)] if name.endswith(ESTIMATE_SUFFIX) else name
            ref, of = true_values.get(name, true_values.get(key)), "true"
            if ref is None or not np.isfinite(ref) or ref == 0:
                ref, of = (v[0], "start") if v.size and np.isfinite(v[0]) and v[0] != 0 else (1.0, "abs")
            ax.plot(*envelope(traj.t, v / ref), lw=0.9, label=key if of == "true" else f"{key} (/{of})")
        ax.set_title(label, fontsize="small", y=TITLE_Y, loc="right")
        ax.set_ylabel("estimate / true")
        ax.locator_params(axis="y", nbins=ESTIMATE_TICKS)
        ax.legend(loc="center left", bbox_to_anchor=(1.005, 0.5), fontsize="small", frameon=False)
    axes[-1, 0].set_xlabel("t [s]")
    fig.subplots_adjust(right=0.82)  # the legends sit right of the axes
    fig.suptitle(title or f"parameter estimates over their true values (band: +-{ESTIMATE_BAND:.0%})")
    return fig


def stiffness_figure(sweeps: Sequence, title: str = "") -> Figure:
    """Each controller's compliance ``|x/F|`` [um/kN] and current ``|i_e/F|`` [A/kN] over the
    load's frequency (:class:`eha_design.analysis.stiffness.StiffnessSweep`), log-log: where
    a controller's compliance rises above the others', its loop amplifies the load."""
    fig, axes = _subplots(2, 1, (8, 6), sharex=True)
    for k, s in enumerate(sweeps):
        pts = [p for p in s.points if p.compliance_m_per_N is not None]
        f = [p.f_hz for p in pts]
        axes[0].loglog(f, [p.compliance_m_per_N * 1e9 for p in pts], "o-", color=f"C{k}", label=s.controller)
        axes[1].loglog(f, [p.current_A_per_N * 1e3 for p in pts], "o-", color=f"C{k}", label=s.controller)
    if sweeps:
        pts = sweeps[0].points
        axes[0].loglog([p.f_hz for p in pts], [p.locked_pump_m_per_N * 1e9 for p in pts], "k--", lw=0.9,
                       label="locked pump")
    return _sweep_axes(fig, axes, ("displacement per load [um/kN]", "current per load [A/kN]"),
                       "load frequency [Hz]", "dynamic stiffness", title)


def _sweep_axes(fig, axes, ylabels: tuple[str, str], xlabel: str, kind: str, title: str) -> Figure:
    """The labels, legend, grid and title of a two-axes frequency sweep figure."""
    for ax, label in zip(axes, ylabels):
        ax.set_ylabel(label)
        ax.grid(True, which="both", lw=0.3)
    axes[1].set_xlabel(xlabel)
    axes[0].legend(fontsize="small", frameon=False)
    fig.suptitle(f"{kind}: {title}" if title else kind)
    return fig


def bandwidth_figure(sweeps: Sequence, title: str = "") -> Figure:
    """Each controller's ``x/x_d`` gain [dB] and phase [deg] over the reference's frequency
    (:class:`eha_design.analysis.bandwidth.BandwidthSweep`), with the -3 dB line; open markers
    where a run reached the drive's limits."""
    fig, axes = _subplots(2, 1, (8, 6), sharex=True)
    for k, s in enumerate(sweeps):
        pts = [p for p in s.points if p.gain is not None]
        f = [p.f_hz for p in pts]
        for ax, ys in ((axes[0], [p.gain_db for p in pts]), (axes[1], [p.phase_deg for p in pts])):
            ax.semilogx(f, ys, "-", color=f"C{k}", label=s.controller)
            ax.semilogx([p.f_hz for p in pts if not p.limited], [y for p, y in zip(pts, ys) if not p.limited],
                        "o", color=f"C{k}")
            ax.semilogx([p.f_hz for p in pts if p.limited], [y for p, y in zip(pts, ys) if p.limited],
                        "o", mfc="none", color=f"C{k}")
    axes[0].axhline(-3.0, color="k", ls="--", lw=0.8, label="-3 dB")
    return _sweep_axes(fig, axes, ("|x / x_d| [dB]", "phase [deg]"),
                       "reference frequency [Hz] (open markers: at the drive's limits)", "tracking frequency response",
                       title)


def modes_figure(analyses: Sequence, light_damping: float, title: str = "") -> Figure:
    """Each controller's closed-loop modes (:class:`eha_design.analysis.modes.ModeAnalysis`):
    damping ratio over frequency, filled for the loop's modes, open for the plant's own (the
    poles the loop leaves where they are); the line at ``light_damping``."""
    fig, ax = _subplots(1, 1, (8, 4.5))
    for k, a in enumerate(analyses):
        osc = [m for m in a.modes if m.oscillatory]
        for loop, face in ((True, f"C{k}"), (False, "none")):
            ms = [m for m in osc if (not m.plant_own) == loop]
            ax.semilogx([m.f_hz for m in ms], [m.damping for m in ms], "o", color=f"C{k}", mfc=face,
                        label=f"{a.controller}" if loop else None)
    ax.axhline(light_damping, color="k", ls="--", lw=0.8, label=f"damping {light_damping:g}")
    ax.set_xlabel("mode frequency [Hz] (open markers: the plant's own, where the loop leaves them)")
    ax.set_ylabel("damping ratio")
    ax.set_ylim(min([0.0] + [m.damping for a in analyses for m in a.modes if m.oscillatory]), 1.05)
    ax.grid(True, which="both", lw=0.3)
    ax.legend(fontsize="small", frameon=False)
    fig.suptitle(f"closed-loop modes: {title}" if title else "closed-loop modes")
    return fig


def tradeoff_figure(panels: Sequence, title: str = "") -> Figure:
    """Error against RMS current, one axes per case: ``panels`` of ``(title, lq, marks, i_ref,
    e_target)``, ``lq`` the LQ sweep's settings rated ok as ``(i [A], e [m])`` (a line),
    ``marks`` the controllers as ``(label, i, e)``, ``i_ref`` the current held to (a vertical
    line) and ``e_target`` the error aimed at (a horizontal one)."""
    fig, axes = _subplots(1, max(1, len(panels)), (4.0 * max(1, len(panels)), 4.0), squeeze=False)
    for ax, (name, lq, marks, i_ref, e_target) in zip(axes[0], panels):
        if lq:
            ax.plot([p[0] for p in lq], [p[1] * 1e6 for p in lq], ".-", color="0.5", label="causal LQ, rated ok")
        for k, (label, i, e) in enumerate(marks):
            ax.plot([i], [e * 1e6], "o", color=f"C{k}", ms=7, label=label)
        ax.axvline(i_ref, color="k", ls="--", lw=0.8, label="the PID's RMS current")
        ax.axhline(e_target * 1e6, color="k", ls=":", lw=0.8, label="a third of the PID's error")
        ax.set_yscale("log")
        ax.yaxis.set_major_formatter(ScalarFormatter())
        ax.yaxis.set_minor_formatter(ScalarFormatter())
        ax.set_xlabel("RMS current [A]")
        ax.set_title(name, fontsize="medium")
        ax.grid(True, which="both", lw=0.3)
    axes[0][0].set_ylabel("RMS tracking error [um]")
    axes[0][-1].legend(fontsize="x-small", frameon=False)
    fig.suptitle(f"error against current: {title}" if title else "error against current", y=TITLE_Y)
    return fig

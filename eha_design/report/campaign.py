"""Figures and the Markdown section of a Monte-Carlo campaign (:mod:`eha_design.sim.montecarlo`).

Computes nothing but what it draws and writes: the table and the summary come from the
campaign. Runs without metrics (diverged, failed) are drawn apart, in red, at the top of
each scatter, so that they are seen, not silently left out.
"""

from __future__ import annotations

from typing import Any, Mapping, Sequence

import matplotlib

matplotlib.use("Agg")  # no windows, ever; must precede pyplot

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

_COLOURS = {"ok": "tab:blue", "saturating": "tab:orange", "chattering": "tab:purple",
            "oscillating": "tab:brown", "not_tracking": "tab:red"}


def rms_histogram(rows: Sequence[Mapping[str, Any]], title: str = "") -> Figure:
    """Histogram of the RMS tracking error [um] of the runs that have one."""
    v = np.array([r["rms_error_m"] for r in rows if r.get("rms_error_m") is not None]) * 1e6
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    if v.size:
        ax.hist(v, bins=max(5, min(50, int(np.sqrt(v.size)) * 2)), color="tab:blue", alpha=0.8)
    lost = len(rows) - v.size
    ax.set_xlabel("RMS tracking error [um]")
    ax.set_ylabel("runs")
    ax.set_title((title + "\n" if title else "") + f"{v.size} runs with metrics"
                 + (f", {lost} diverged or failed (not shown)" if lost else ""), fontsize=9)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    return fig


def rms_against(rows: Sequence[Mapping[str, Any]], param: str, nominal: float | None = None,
                title: str = "") -> Figure:
    """RMS tracking error [um] against the drawn ``param``, coloured by status; runs without
    metrics are red crosses along the top edge; ``nominal`` is a dashed line."""
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    measured = [r for r in rows if r.get("rms_error_m") is not None]
    top = max((r["rms_error_m"] for r in measured), default=1e-6) * 1e6 * 1.1
    for status in sorted({r["status"] for r in measured}):
        sel = [r for r in measured if r["status"] == status]
        ax.scatter([r[param] for r in sel], [r["rms_error_m"] * 1e6 for r in sel], s=12,
                   color=_COLOURS.get(status, "tab:gray"), label=f"{status} ({len(sel)})")
    broken = [r for r in rows if r.get("rms_error_m") is None and r.get(param) is not None]
    if broken:
        ax.scatter([r[param] for r in broken], [top] * len(broken), marker="x", color="tab:red",
                   label=f"diverged/failed ({len(broken)})")
    if nominal is not None:
        ax.axvline(nominal, color="k", ls="--", lw=0.8, label="nominal")
    ax.set_xlabel(param)
    ax.set_ylabel("RMS tracking error [um]")
    if title:
        ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def _um(v: float | None) -> str:
    return "-" if v is None else f"{v * 1e6:.4g}"


def _pct(share: Mapping[str, Any]) -> str:
    lo, hi = share["wilson95"]
    p = share["p"]
    return f"{share['count']}/{share['of']} = {'-' if p is None else f'{p * 100:.2f} %'} " \
           f"(95 % Wilson interval {lo * 100:.2f}-{hi * 100:.2f} %)"


def markdown_section(summary: Mapping[str, Any], figures: Sequence[str], elapsed_s: float | None = None) -> str:
    """The campaign's section of a report (Markdown), from ``summary.json``."""
    c = summary["campaign"]
    lines = [f"## Monte-Carlo campaign: case {c['case']}, {c['controller']}, {summary['samples']} samples", "",
             f"Case: {c['case_title']}; nominal plant `{summary.get('plant', '?')}`; sensors "
             f"`{c['sensors'].get('name', '?')}`; seed {c['seed']}; plants drawn from the spread below (the "
             "drawn plant is the true plant, the controller keeps its nominal model).", ""]
    lines += ["| parameter | distribution |", "|---|---|"]
    for name, d in c["spread"].items():
        bounds = ", ".join(f"{k} {v:.4g}" for k, v in d.items() if isinstance(v, float))
        lines.append(f"| `{name}` | {d['dist']} {bounds}" + (f" (with {', '.join(d['together'])})"
                                                             if d.get("together") else "") + " |")
    lines += ["", "| | 5 % | 50 % | 95 % | max |", "|---|---|---|---|---|"]
    for key, label in (("rms_error_m", "RMS error [um]"), ("max_abs_error_m", "peak error [um]")):
        q = summary[key]
        lines.append(f"| {label} | " + (" | ".join(_um(q[k]) for k in ("q05", "q50", "q95", "max"))
                                        if q else "- | - | - | -") + " |")
    counts = ", ".join(f"{k} {v}" for k, v in summary["status_counts"].items())
    lines += ["", f"Statuses: {counts}.", "",
              f"* Failure probability (not `ok`): {_pct(summary['failure_probability'])}.",
              f"* Divergence probability (diverged or failed): {_pct(summary['divergence_probability'])}."]
    iv = summary.get("invalid_plants")
    if iv and iv["count"]:
        lines.append(f"* Invalid plants (drawn outside the plant's rules, status `invalid_plant`, not run; left out "
                     f"of the probabilities above): {iv['count']}/{iv['of']}.")
    if "outside_projection_bounds" in summary:
        lines.append("* Samples with a parameter outside the VDC's projection bounds (column `outside_bounds`; "
                     f"there its adaptation runs outside the stability proof's premise): "
                     f"{_pct(summary['outside_projection_bounds'])}.")
        lines.append("* Samples that move a parameter the VDC's laws take as exactly known (column `model_differs`: "
                     "the design's `known` parameters and the dead zone it inverts; there its cancellations leave "
                     f"a residue outside the proof): {_pct(summary['exact_parameters_differ'])}.")
    w = summary["worst_sample"]
    if w is not None:
        params = ", ".join(f"{k} = {v:.4g}" for k, v in w["parameters"].items() if v is not None)
        lines.append(f"* Worst sample: {w['sample']} (noise seed {w['noise_seed']}), {w['status']}, "
                     f"RMS error {_um(w['rms_error_m'])} um; {params}.")
    if elapsed_s is not None:
        lines.append(f"* Wall time of the last run of the command: {elapsed_s:.1f} s.")
    lines += [""] + [f"![{f}]({f})" for f in figures] + [""]
    return "\n".join(lines)

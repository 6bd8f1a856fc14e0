"""The thin modules: metrics on synthetic runs whose answer is known by hand, the figures,
the errata's provenance, the atomic write, the command filter, the report's text helper.

Nothing here simulates: each input is built so that the right answer follows from the
module's own constants (``HF_CUTOFF_HZ``, ``AT_LIMIT``, ...), never from a typed result.
"""

from __future__ import annotations

import copy
import math
import os

import numpy as np
import pytest
import sympy as sp
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from eha_design.io import atomic_write_bytes, atomic_write_text
from eha_design.plant.drive import TS_DEFAULT
from eha_design.plant.params import builtin_plant
from eha_design.sim.cases import Case
from eha_design.sim.metrics import (AT_LIMIT, AT_LIMIT_FLAG, HF_CUTOFF_HZ, HF_FLAG, at_limit_fraction,
                                    compute_metrics, effort_metrics)
from eha_design.sim.simulation import Trajectory

PLANT = builtin_plant()
N = 4000  # samples of the synthetic runs (0.4 s at the default period)
WINDOW_START = 0.1


def _case(n=N, Ts=TS_DEFAULT, window_start=WINDOW_START):
    return Case(number=1, title="synthetic", Ts=Ts, reference=np.zeros((n + 1, 6)), F_load=np.zeros(n + 1),
                window_start=window_start)


def _traj(case, u, i=None, extra=None, F=None, x_ref=None):
    t = case.t
    x = np.zeros((t.size, 5))
    if i is not None:
        x[:, 4] = i
    x[:, 0] = 1e-3 * np.sin(2 * np.pi * 2.0 * t)
    x[:, 2] = 1e6 * np.cos(2 * np.pi * 2.0 * t)
    return Trajectory(t, x, np.asarray(u, float), np.zeros(t.size) if x_ref is None else x_ref,
                      np.zeros(t.size) if F is None else F, extra=extra or {})


def _tone(case, f_hz, amp):
    """A sine with a whole number of periods in the metric window (one FFT bin, no leakage)."""
    w = case.window
    m = int(w.sum())
    k = max(1, round(f_hz * m * case.Ts))  # cycles in the window
    f = k / (m * case.Ts)
    t = case.t - case.t[w][0]
    return f, amp * np.sin(2 * np.pi * f * t)


# --- metrics ----------------------------------------------------------------------------------
@settings(max_examples=30, deadline=None)
@given(n=st.integers(10, 400), share=st.floats(0.0, 1.0), sign=st.sampled_from([-1.0, 1.0]))
def test_at_limit_fraction_is_the_share_at_the_rail(n, share, sign):
    k = int(share * n)
    u = np.full(n, 0.5 * PLANT.u_max)
    u[:k] = sign * PLANT.u_max
    assert at_limit_fraction(u, PLANT.u_max) == k / n


def test_at_limit_counts_within_its_tolerance_and_not_beyond():
    edge = PLANT.u_max * (1 - AT_LIMIT)
    below = np.nextafter(edge, 0.0)
    assert at_limit_fraction(np.array([edge, -edge, below, -below]), PLANT.u_max) == 0.5


@pytest.mark.parametrize("side", [0.5, 2.0])
def test_a_tone_is_high_frequency_exactly_when_above_the_cutoff(side):
    case = _case()
    amp = 10.0
    f, u = _tone(case, side * HF_CUTOFF_HZ, amp)
    assert (f > HF_CUTOFF_HZ) == (side > 1)
    i = 3.0 * np.ones(case.t.size)
    e = effort_metrics(_traj(case, u, i), case, PLANT.u_max)
    above = side > 1
    assert e["hf_share"] == pytest.approx(1.0 if above else 0.0, abs=1e-9)
    assert e["hf_rms_V"] == pytest.approx(amp / math.sqrt(2) if above else 0.0, rel=1e-9, abs=1e-9)
    # increments of a sampled sine: RMS amp * sqrt(2) * sin(pi f Ts) over whole periods
    assert e["du_rms_V"] == pytest.approx(amp * math.sqrt(2) * math.sin(math.pi * f * case.Ts), rel=1e-2)
    assert e["i_rms_A"] == pytest.approx(3.0)
    assert e["at_limit_fraction"] == 0.0


@pytest.mark.parametrize("extra", [0, 1])
def test_the_spectral_shares_weigh_the_nyquist_bin_once(extra):
    """A tone below the cutoff plus a sample-to-sample alternation (the Nyquist bin, there for
    an even window only): the one-sided spectrum counts every other bin twice. Both shares
    (the voltage's and the error's) come from the same spectrum."""
    from eha_design.sim.metrics import error_hf_share

    case = _case()
    w = case.window
    m = int(w.sum())
    if m % 2 != extra:  # an even (extra 0) or odd (extra 1) window
        case = _case(n=case.n_samples + 1)
        w = case.window
        m = int(w.sum())
    a_low, a_alt = 10.0, 3.0
    _, low = _tone(case, 0.2 * HF_CUTOFF_HZ, a_low)
    k = np.arange(case.t.size) - int(np.argmax(w))
    alt = a_alt * (-1.0) ** k
    if extra:  # odd: no Nyquist bin; the highest bin below it instead, (m - 1) / 2 whole periods
        alt = a_alt * np.cos(np.pi * (1 - 1.0 / m) * k)
    u = low + alt
    e = effort_metrics(_traj(case, u), case, PLANT.u_max)
    p_low, p_alt = a_low**2 / 2, (a_alt**2 if not extra else a_alt**2 / 2)
    share = p_alt / (p_low + p_alt)
    assert e["hf_share"] == pytest.approx(share, rel=1e-9)
    assert e["hf_rms_V"] == pytest.approx(math.sqrt(p_alt), rel=1e-9)
    assert error_hf_share(u[w], case.Ts) == pytest.approx(share, rel=1e-9)


@pytest.mark.parametrize("side", [0.5, 2.0])
def test_a_large_tone_is_chattering_only_above_the_cutoff(side):
    case = _case()
    _, u = _tone(case, side * HF_CUTOFF_HZ, 2 * HF_FLAG * PLANT.u_max * math.sqrt(2))  # twice the flag's RMS
    m = compute_metrics(_traj(case, u), case, "x", PLANT)
    assert m.status == ("chattering" if side > 1 else "ok")
    assert m.clean == (side < 1)


def test_the_rail_share_sets_the_saturating_flag_at_its_threshold():
    case = _case()
    w = np.flatnonzero(case.window)
    for share, flagged in ((0.5 * AT_LIMIT_FLAG, False), (2 * AT_LIMIT_FLAG, True)):
        u = np.zeros(case.t.size)
        k = int(share * w.size)
        u[w[:k]] = -PLANT.u_max
        u[: w[0]] = PLANT.u_max  # at the rail before the window: not scored
        m = compute_metrics(_traj(case, u), case, "x", PLANT)
        assert m.at_limit_fraction == k / w.size
        assert (m.status == "saturating") == flagged, share
        assert m.peak_voltage_V == PLANT.u_max


def test_tracking_metrics_are_over_the_window_only():
    case = _case()
    x_ref = np.zeros(case.t.size)
    tr = _traj(case, np.zeros(case.t.size), x_ref=x_ref)
    e = tr.x[:, 0][case.window]
    m = compute_metrics(tr, case, "x", PLANT)
    assert m.rms_error_m == pytest.approx(float(np.sqrt(np.mean(e**2))))
    assert m.max_abs_error_m == float(np.max(np.abs(e)))
    tr.x[0, 0] = 1.0  # a start-up error outside the window changes neither
    m2 = compute_metrics(tr, case, "x", PLANT)
    assert (m2.rms_error_m, m2.max_abs_error_m) == (m.rms_error_m, m.max_abs_error_m)


# --- plots ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def plots():
    from eha_design.report import plots

    yield plots
    import matplotlib.pyplot as plt

    plt.close("all")


def _small_run(extra=None, loaded=False):
    case = _case(n=400, window_start=0.01)
    F = 1e3 * np.ones(case.t.size) if loaded else None
    return case, _traj(case, 5 * np.sin(2 * np.pi * 50 * case.t), 2 * np.ones(case.t.size), extra=extra, F=F)


def _visible_axes(fig):
    return [ax for ax in fig.axes if ax.get_visible()]


def test_tracking_error_figure(plots):
    from matplotlib.figure import Figure

    case, tr = _small_run()
    fig = plots.tracking_error_figure([("a", tr), ("b", tr)], window_start=case.window_start, title="t")
    assert isinstance(fig, Figure) and len(fig.axes) == 2
    assert len(fig.axes[1].lines) == 2  # one error line per run


@pytest.mark.parametrize("runs", [1, 3])
def test_voltage_current_figure_zooms_on_the_largest_voltage_steps(plots, runs):
    case, tr = _small_run()
    # one run chatters (+-100 V sample to sample) over 1 ms well inside the window
    burst = (case.t >= 0.030) & (case.t < 0.031)
    u = tr.u.copy()
    u[burst] += 100.0 * (-1.0) ** np.arange(int(burst.sum()))
    noisy = _traj(case, u, tr.x[:, 4])
    labelled = [(f"r{k}", tr) for k in range(runs - 1)] + [("chattering", noisy)]
    fig = plots.voltage_current_figure(labelled, u_max=PLANT.u_max, i_max=PLANT.i_max,
                                       window_start=case.window_start, zoom=0.005)
    assert len(fig.axes) == 4 * runs
    x = fig.axes[1].lines[0].get_xdata()  # row 0, right column: the zoom
    assert x.size > 1 and x.max() - x.min() <= 0.005 + 1e-12
    assert x.min() <= case.t[burst][0] and x.max() >= case.t[burst][-1]  # the burst is in view


@pytest.mark.parametrize("loaded, n_axes", [(False, 1), (True, 2)])
def test_pressure_figure_adds_the_load_axes_when_there_is_a_load(plots, loaded, n_axes):
    _, tr = _small_run(loaded=loaded)
    assert len(plots.pressure_figure(tr, P_max=PLANT.P_max).axes) == n_axes


@pytest.mark.parametrize("n, panels", [(1, 1), (5, 1), (7, 2)])
def test_estimates_figure_draws_each_estimate_over_its_true_value(plots, n, panels):
    extra = {f"p{k}_hat": np.linspace(1.0, 2.0, 401) for k in range(n)}
    extra["s_p0"] = np.zeros(401)  # not an estimate
    _, tr = _small_run(extra=extra)
    fig = plots.estimates_figure(tr, true_values={"p0": 0.5})
    axes = _visible_axes(fig)
    assert len(axes) == panels  # ESTIMATES_PER_PANEL (5) to a panel by default
    lines = {ln.get_label(): ln for ax in axes for ln in ax.lines}
    # over its true value where known, else over its start
    assert np.allclose(lines["p0"].get_ydata()[[0, -1]], [2.0, 4.0])
    if n > 1:
        assert np.allclose(lines["p1 (/start)"].get_ydata()[[0, -1]], [1.0, 2.0])
    assert sum(len(ax.lines) for ax in axes) == n + panels  # the estimates and a line at 1 per panel
    with pytest.raises(ValueError):
        plots.estimates_figure(_small_run()[1])


def test_estimates_figure_puts_each_group_in_its_panel(plots):
    extra = {f"p{k}_hat": np.full(401, 3.0) for k in range(4)}
    _, tr = _small_run(extra=extra)
    fig = plots.estimates_figure(tr, {f"p{k}": 3.0 for k in range(4)},
                                 groups=[("first", ["p0_hat", "p2_hat"]), ("second", ["p1_hat", "absent_hat"])])
    axes = _visible_axes(fig)
    assert [ax.get_title(loc="right") for ax in axes] == ["first", "second", "other"]  # p3 is in no group
    assert [[ln.get_label() for ln in ax.lines[1:]] for ax in axes] == [["p0", "p2"], ["p1"], ["p3"]]
    assert all(np.allclose(ln.get_ydata(), 1.0) for ax in axes for ln in ax.lines)


def test_the_vdc_tells_its_estimates_by_subsystem():
    from eha_design.controllers import get_controller

    ctrl = get_controller("vdc", sensors="typical")
    groups = ctrl.aux["estimate_groups"]
    assert [n for _, names in groups for n in names] == [n for n in ctrl.log_names if n.endswith("_hat")]
    assert [s for s, _ in groups] == ["actuator", "cylinder", "motor_torque", "motor_electrical"]


# --- errata ---------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def verified():
    from eha_design.vdc.design import load_design
    from eha_design.vdc.verification import verify

    return verify(load_design())


def _printed_labels(printed):
    labels = set()
    for kind, entries in printed.items():
        for entry in entries if isinstance(entries, list) else [entries]:
            labels.add(entry["equation"])
            if kind == "adaptation_rate":
                labels.add(entry["equation"] + ", adaptation part")
    return labels


def test_every_erratum_names_a_printed_equation(verified):
    from eha_design.vdc.errata import compute_errata, load_printed

    printed = load_printed()
    errata = compute_errata(verified, printed)
    assert errata
    labels = _printed_labels(printed) | {"(28)"}  # (28): the design file's claimed weights
    assert all(e.equation in labels for e in errata), [e.equation for e in errata]
    assert all(e.printed and e.derived and e.explanation and e.printed != e.derived for e in errata)
    # with nothing printed, only the design's claimed weights are left to compare
    assert [e.equation for e in compute_errata(verified, {})] == ["(28)"]


def test_fixing_one_printed_form_removes_that_erratum_only(verified):
    from eha_design.vdc.errata import compute_errata, load_printed

    printed = load_printed()
    base = [e.equation for e in compute_errata(verified, printed)]
    assert "(1), line 2" in base
    fixed = copy.deepcopy(printed)
    b = next(x for x in fixed["model"] if x["equation"] == "(1), line 2")
    rotor = next(x for x in __import__("eha_design.plant.model", fromlist=["balances"]).balances()
                 if x.name == b["balance"])
    b["printed"] = f"{rotor.inertia}*d{rotor.flow.name} = {rotor.rhs}"  # the model's balance, as printed text
    after = [e.equation for e in compute_errata(verified, fixed)]
    assert after == [e for e in base if e != "(1), line 2"]


@pytest.mark.parametrize("kind, equation", [("model", "(1), line 1"), ("rate", "(11)"), ("regressor", "(12)")])
def test_breaking_a_correct_printed_form_adds_its_erratum(verified, kind, equation):
    from eha_design.vdc.errata import compute_errata, load_printed

    printed = load_printed()
    base = {e.equation for e in compute_errata(verified, printed)}
    assert equation not in base  # printed correctly
    broken = copy.deepcopy(printed)
    entry = next(x for x in broken[kind] if x["equation"] == equation)
    if kind == "model":
        entry["printed"] = entry["printed"].replace(" + R_e*i_e", "")
    elif kind == "rate":
        entry["printed"] = entry["printed"].replace("- k1*e1**2", "+ k1*e1**2")
    else:
        entry["theta"] = entry["theta"][::-1]
    assert broken != printed
    errata = {e.equation: e for e in compute_errata(verified, broken)}
    assert set(errata) == base | {equation}
    if kind == "model":
        assert "R_e*i_e" in errata[equation].explanation


# --- io -------------------------------------------------------------------------------------------
class _Boom(Exception):
    pass


@pytest.mark.parametrize("where", ["write", "replace", "interrupt"])
def test_a_failed_atomic_write_keeps_the_previous_file_and_leaves_no_temporary(tmp_path, monkeypatch, where):
    target = tmp_path / "out.json"
    atomic_write_text(target, "previous\n")
    real_fdopen, real_replace = os.fdopen, os.replace
    exc = KeyboardInterrupt if where == "interrupt" else _Boom

    class HalfWriter:
        def __init__(self, fh):
            self.fh = fh

        def __enter__(self):
            return self

        def __exit__(self, *a):
            self.fh.close()

        def write(self, data):
            self.fh.write(data[: len(data) // 2])
            self.fh.flush()
            raise exc("in the middle")

    if where == "replace":
        monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(_Boom("at the rename")))
    else:
        monkeypatch.setattr(os, "fdopen", lambda fd, mode: HalfWriter(real_fdopen(fd, mode)))
    with pytest.raises(exc):
        atomic_write_bytes(target, b"new content that is long enough to be cut in half")
    monkeypatch.setattr(os, "fdopen", real_fdopen)
    monkeypatch.setattr(os, "replace", real_replace)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]
    assert target.read_text() == "previous\n"


@pytest.mark.parametrize("fresh", [True, False])
def test_a_set_of_files_interrupted_leaves_the_folder_as_it_was(tmp_path, monkeypatch, fresh):
    """:func:`write_files`: interrupted while its second file is written, nothing of the set is
    there, an earlier set is whole, and a folder it made is gone; uninterrupted, all are."""
    from eha_design.io import write_files

    folder = tmp_path / ("new" if fresh else "old") / "sub"
    if not fresh:
        write_files(folder, {"a.csv": "old a\n", "a.json": "old json\n"})
    real_fdopen, calls = os.fdopen, []

    def second_fails(fd, mode):
        calls.append(fd)
        if len(calls) == 2:
            os.close(fd)
            raise KeyboardInterrupt
        return real_fdopen(fd, mode)

    monkeypatch.setattr(os, "fdopen", second_fails)
    with pytest.raises(KeyboardInterrupt):
        write_files(folder, {"a.csv": "new a\n", "a.png": b"\x89PNG", "a.json": "new json\n"})
    monkeypatch.setattr(os, "fdopen", real_fdopen)
    if fresh:
        assert not (tmp_path / "new").exists()
    else:
        assert sorted(p.name for p in folder.iterdir()) == ["a.csv", "a.json"]
        assert (folder / "a.csv").read_text() == "old a\n" and (folder / "a.json").read_text() == "old json\n"
    assert write_files(folder, {"a.csv": "new a\n", "a.png": b"\x89PNG"}) == [folder / "a.csv", folder / "a.png"]
    assert (folder / "a.png").read_bytes() == b"\x89PNG" and (folder / "a.csv").read_text() == "new a\n"


def test_a_set_replaces_an_earlier_one_whole_and_holds_interrupts_while_it_renames(tmp_path, monkeypatch):
    """:func:`write_files` with ``remove``: an earlier set's file this one does not make goes
    with the renames, and a SIGINT that lands among the renames waits until they are done."""
    import signal

    from eha_design.io import write_files

    folder = tmp_path / "o"
    write_files(folder, {"t.csv": "old\n", "f.png": b"old", "r.json": "old\n"})
    real_replace, renamed = os.replace, []

    def replace(src, dst):  # Ctrl-C as the first rename starts
        if not renamed:
            os.kill(os.getpid(), signal.SIGINT)
        real_replace(src, dst)
        renamed.append(dst)

    monkeypatch.setattr(os, "replace", replace)
    # Python's own handler for the test (an earlier test's CLI run may have left the CLI's,
    # which notes the interrupt for the commands after it in the process)
    before = signal.signal(signal.SIGINT, signal.default_int_handler)
    try:
        with pytest.raises(KeyboardInterrupt):  # delivered once the set is in place
            write_files(folder, {"t.csv": "new\n", "r.json": "new\n"}, remove=["f.png"])
        assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # the handler put back
    finally:
        signal.signal(signal.SIGINT, before)
    assert len(renamed) == 2
    assert {p.name: p.read_text() for p in folder.iterdir()} == {"t.csv": "new\n", "r.json": "new\n"}


def test_atomic_write_creates_folders_and_gives_the_ordinary_mode(tmp_path):
    target = tmp_path / "a" / "b" / "f.txt"
    assert atomic_write_text(target, "x\u00e9\n") == target
    assert target.read_bytes() == "x\u00e9\n".encode("utf-8")
    umask = os.umask(0)
    os.umask(umask)
    assert target.stat().st_mode & 0o777 == 0o666 & ~umask
    assert sorted(p.name for p in target.parent.iterdir()) == ["f.txt"]


# --- the command filter ------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def filter_step():
    from eha_design.vdc.filters import filter_step

    x, dx, r, w, T = sp.symbols("x dx r w T", real=True)
    return sp.lambdify((x, dx, r, w, T), filter_step(x, dx, r, w, T), "math")


#: Largest ``omega_f Ts`` drawn. The discrete map is written with ``exp(omega_f Ts)`` times
#: ``exp(-omega_f Ts)``, which overflows to inf * 0 beyond ``omega_f Ts ~ 709`` (found by this
#: test; far beyond a command filter's use, where ``omega_f Ts`` is below 1).
MAX_WT = 50.0


@settings(max_examples=25, deadline=None)
@given(r=st.floats(-1e6, 1e6), w=st.floats(1.0, 1e5), T=st.floats(1e-6, 1e-2))
def test_filter_fixed_point_is_the_input_at_rest(filter_step, r, w, T):
    assume(w * T <= MAX_WT)
    x1, dx1 = filter_step(r, 0.0, r, w, T)
    assert x1 == pytest.approx(r, rel=1e-12, abs=1e-12)
    assert dx1 == pytest.approx(0.0, abs=1e-9 * max(abs(r), 1.0) * w)


@settings(max_examples=25, deadline=None)
@given(r=st.floats(-1e3, 1e3).filter(lambda v: abs(v) > 1e-3), w=st.floats(10.0, 1e4),
       T=st.floats(1e-6, 1e-3), n=st.integers(1, 200))
def test_filter_step_response_is_the_critically_damped_closed_form(filter_step, r, w, T, n):
    """From rest, a step of ``r``: ``xi = r (1 - (1 + w t) e^{-w t})``, ``xi' = r w^2 t e^{-w t}``
    (exact at the samples: the discretisation is the matrix exponential)."""
    x, dx = 0.0, 0.0
    for _ in range(n):
        x, dx = filter_step(x, dx, r, w, T)
    t = n * T
    assert x == pytest.approx(r * (1 - (1 + w * t) * math.exp(-w * t)), rel=1e-8, abs=1e-10 * abs(r))
    assert dx == pytest.approx(r * w**2 * t * math.exp(-w * t), rel=1e-8, abs=1e-10 * abs(r) * w)


# --- report text ------------------------------------------------------------------------------------
def test_report_number_format():
    from eha_design.report.writer import _fmt

    assert _fmt(None, 1e6) == "diverged"
    assert _fmt(2.6049e-6, 1e6) == "2.605"  # metres shown in um, 4 significant digits
    assert _fmt(2.6049e-6, 1e6, digits=2) == "2.6"
    assert _fmt(0.0, 1e6) == "0"
    assert float(_fmt(1.23456789e-3, 1e3, digits=6)) == pytest.approx(1.23457, rel=1e-9)

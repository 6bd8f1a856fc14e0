"""Excitation analysis: the share/independence measures, and the logged regressors are the
ones of the update functions (s_k = e_i Y_k within each subsystem)."""

import numpy as np
import pytest

from eha_design import builtin_plant
from eha_design.sim.cases import get_case
from eha_design.controllers import get_controller, shipped_gains
from eha_design.controllers.gains import build_options
from eha_design.vdc.design import derive, load_design
from eha_design.analysis.excitation import ParameterExcitation, column_excitation, excitation_report
from eha_design.sim.simulation import simulate_closed_loop

t = np.linspace(0, 4 * np.pi, 2000, endpoint=False)  # whole periods: rms(sin) = rms(cos)


def test_collinear_columns_are_not_independent_orthogonal_ones_are():
    exc = column_excitation({"a": np.sin(t), "b": -3 * np.sin(t), "c": np.cos(t)})
    assert exc["a"][1] < 1e-9 and exc["b"][1] < 1e-9  # only a combination of a and b is identifiable
    assert exc["c"][1] == pytest.approx(1.0, abs=1e-3)
    assert exc["b"][0] == pytest.approx(3 / np.sqrt(1 + 9 + 1))  # shares by RMS contribution
    zero = column_excitation({"a": np.zeros_like(t), "b": np.sin(t)})
    assert zero["a"] == (0.0, 0.0) and zero["b"] == (1.0, 1.0)
    with pytest.raises(ValueError, match="not finite"):
        column_excitation({"a": np.array([1.0, np.nan])})


def test_progress_and_approach():
    r = ParameterExcitation("m_e", "actuator", 0.5, 0.5, start=30.0, end=36.0, true=39.0)
    assert r.progress == pytest.approx(2 / 3) and r.approaches and r.excited
    away = ParameterExcitation("R_e", "x", 0.5, 0.01, start=0.36, end=0.35, true=0.432)
    assert away.progress < 0 and not away.approaches and not away.excited
    same = ParameterExcitation("A_e", "x", 1, 1, start=0.007, end=0.0069, true=0.007)
    assert same.progress is None and same.drift == pytest.approx(-1 / 70)


def test_logged_regressors_are_those_of_the_updates():
    plant = builtin_plant()
    case = get_case(5).truncated(0.3)
    g = shipped_gains("vdc", plant)
    ctrl = get_controller("vdc", **build_options(g))
    tr = simulate_closed_loop(ctrl, plant, case, g.vector(ctrl.gain_names))
    der = derive(load_design())
    for s in der.design.subsystems:
        names = [p.name for p in s.parameters]
        for a in names:
            for b in names:
                sa, sb = tr.extra[f"s_{a}"], tr.extra[f"s_{b}"]
                Ya, Yb = tr.extra[f"Y_{a}"], tr.extra[f"Y_{b}"]
                scale = np.max(np.abs(sa * Yb)) + np.max(np.abs(sb * Ya)) + 1e-300
                assert np.max(np.abs(sa * Yb - sb * Ya)) <= 1e-9 * scale  # both equal e_i Y_a Y_b
    rows = excitation_report(tr, case, plant)
    assert [r.name for r in rows] == [p.name for s in der.design.subsystems for p in s.parameters]
    assert all(np.isfinite([r.share, r.independence, r.end]).all() for r in rows)


def test_the_summary_names_the_worst_excited_estimate():
    from eha_design.analysis.excitation import excitation_summary

    rows = [ParameterExcitation("m_e", "actuator", 0.05, 0.3, 30.0, 40.26, 39.0),   # excited, +3.2 %
            ParameterExcitation("K_vis", "actuator", 0.1, 0.09, 2000.0, 2898.0, 3000.0),  # excited, -3.4 %
            ParameterExcitation("C_h", "cylinder", 0.0097, 0.99, 1.37, 1.37, 2.28)]  # not excited, -40 %
    text = excitation_summary(rows)
    assert text == "The 2 excited estimates end within 3.4 % of their true values (the largest error: K_vis, -3.4 %)."
    assert excitation_summary(rows[2:]) == "The run excites no parameter."

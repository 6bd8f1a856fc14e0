"""The named layouts of vectors (eha_design.numeric.layout) and the VDC's state, log and gains."""

import json

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from eha_design.controllers.estimator import OBSERVER_STATES
from eha_design.numeric.layout import Layout
from eha_design.plant import model

# blocks of distinct names: (block name, element count)
_blocks = st.lists(st.tuples(st.text("abcxyz_", min_size=1, max_size=6), st.integers(0, 5)),
                   max_size=8, unique_by=lambda b: b[0])


def _layout(blocks) -> Layout:
    return Layout((b, [f"{b}.{k}" for k in range(n)]) for b, n in blocks)


@given(_blocks)
def test_blocks_tile_the_vector_in_order(blocks):
    lay = _layout(blocks)
    assert lay.size == sum(n for _, n in blocks) == len(lay.names)
    start = 0
    for b, n in blocks:
        assert lay.slice(b) == slice(start, start + n)
        assert lay.block_names(b) == tuple(f"{b}.{k}" for k in range(n))
        for k in range(n):
            assert lay.index(f"{b}.{k}") == start + k and lay.names[start + k] == f"{b}.{k}"
        start += n
    assert Layout.from_json(json.loads(json.dumps(lay.to_json()))) == lay


def test_duplicates_and_unknown_names_are_refused():
    with pytest.raises(ValueError, match="block 'a' appears twice"):
        Layout([("a", ["x"]), ("a", ["y"])])
    with pytest.raises(ValueError, match=r"\['x'\] appear twice"):
        Layout([("a", ["x"]), ("b", ["x"])])
    lay = Layout([("a", ["x", "y"])])
    with pytest.raises(KeyError, match="no block 'b'"):
        lay.slice("b")
    with pytest.raises(KeyError, match="no element 'z'"):
        lay.index("z")


def test_vdc_layouts_are_the_controller_names_and_the_step_sizes():
    from eha_design.controllers.vdc import vdc_controller
    from eha_design.vdc.design import derive, load_design

    ctrl = vdc_controller()
    lay = ctrl.aux["layouts"]
    assert (lay["c"].names, lay["log"].names, lay["g"].names) == (ctrl.state_names, ctrl.log_names,
                                                                  ctrl.gain_names)
    assert (ctrl.step.size1_in(0), ctrl.step.size1_in(3)) == (lay["c"].size, lay["g"].size)
    assert (ctrl.step.size1_out(1), ctrl.step.size1_out(2)) == (lay["c"].size, lay["log"].size)
    d = derive(load_design()).design
    assert lay["c"].block_names("theta_hat") == tuple(f"{p.name}_hat" for p in d.parameters)
    assert lay["c"].block_names("y_prev") == tuple(f"{n}_prev" for n in model.STATE_NAMES)
    assert lay["c"].names[-2:] == ("F_prev", "u_prev")
    assert [b for b, _ in lay["c"].blocks if b.startswith("composite_")] == [f"composite_{s.name}"
                                                                           for s in d.subsystems]


def test_wrapped_vdc_appends_blocks_for_the_observer_and_the_delay_line():
    """The typical profile's VDC (velocity observer, drive delay): its layouts are still its
    names, with the wrappers' entries as blocks of their own at the end."""
    from eha_design.controllers import get_controller

    ctrl = get_controller("vdc", sensors="typical")
    lay = ctrl.aux["layouts"]
    assert (lay["c"].names, lay["log"].names, lay["g"].names) == (ctrl.state_names, ctrl.log_names,
                                                                  ctrl.gain_names)
    assert [b for b, _ in lay["c"].blocks[-2:]] == ["drive_delay", "observer"]  # the delay wraps inside
    assert lay["c"].block_names("observer") == OBSERVER_STATES and lay["g"].blocks[-1][0] == "observer"
    assert lay["c"].size == ctrl.step.size1_in(0) and lay["log"].size == ctrl.step.size1_out(2)


def test_vdc_initial_state_fills_each_block():
    """c0 by block: the estimates at the clipped nominal values, the previous measurement
    y0, the previous load F_e(0), no previous voltage, each composite gain gamma * I."""
    from eha_design.controllers.vdc import design_defaults, design_gains, true_parameter_values, vdc_controller
    from eha_design.plant.params import builtin_plant
    from eha_design.vdc.design import derive, load_design

    plant = builtin_plant()
    ctrl = vdc_controller()
    lc, lg = ctrl.aux["layouts"]["c"], ctrl.aux["layouts"]["g"]
    gains = {**design_defaults(derive(load_design())), **design_gains(plant).values}
    g = np.array([gains[n] for n in ctrl.gain_names])
    y0 = np.array([0.01, 0.0, 2e5, 0.0, 0.0, 300.0])
    c0 = ctrl.initial_state(np.array(plant.as_vector()), g, y0, np.zeros(6))
    theta = true_parameter_values(plant)
    lo = g[[lg.index(f"a_{n[:-4]}") for n in lc.block_names("theta_hat")]]
    hi = g[[lg.index(f"b_{n[:-4]}") for n in lc.block_names("theta_hat")]]
    np.testing.assert_allclose(c0[lc.slice("theta_hat")],
                               np.clip([theta[n] for n in lc.block_names("theta_hat")], lo, hi), rtol=1e-12)
    np.testing.assert_array_equal(c0[lc.slice("y_prev")], y0[:5])
    assert c0[lc.index("F_prev")] == y0[5] and c0[lc.index("u_prev")] == 0.0
    params = [n[:-len("_hat")] for n in lc.block_names("theta_hat")]
    checked = 0
    for b, names in lc.blocks:
        if b.startswith("composite_"):
            sub = b[len("composite_"):]
            gamma = g[lg.index(f"gamma_{sub}")]
            for name, v in zip(names, c0[lc.slice(b)]):
                # G_<a>_<c>_<subsystem>: on the diagonal iff a == c
                diag = name.startswith("G_") and name[2:-len(sub) - 1] in {f"{p}_{p}" for p in params}
                assert v == (gamma if diag else 0.0), name
                checked += diag
    assert checked == len(params)  # every estimate has one diagonal gain entry

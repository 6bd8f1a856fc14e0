"""The sample loop in C (eha_design.numeric.sample_loop): the same numbers as the loop it
replaces, sample by sample, and clear refusals of inputs of the wrong shape."""

import casadi as ca
import numpy as np
import pytest

from eha_design.numeric import cache
from eha_design.numeric.sample_loop import SampleLoop, driver_name, driver_source

pytestmark = pytest.mark.skipif(cache.compiler() is None, reason="no C compiler")


def _toy_step() -> ca.Function:
    """z[3] carried, col[2] a sample, fixed[1]: a damped rotation driven by the column."""
    z, c, k = ca.SX.sym("z", 3), ca.SX.sym("col", 2), ca.SX.sym("k")
    z_next = ca.vertcat(0.9 * z[0] - 0.2 * z[1] + c[0], 0.2 * z[0] + 0.9 * z[1] + k * c[1],
                        z[2] + ca.sin(z[0]) / (1 + z[1] ** 2))
    return ca.Function("toy_step", [z, c, k], [z_next, ca.vertcat(z[0] * c[1], z[2]), z[1] + k],
                       ["z", "col", "k"], ["z_next", "a", "b"])


def _compiled_loop(f: ca.Function, n_cols: int, tmp_path, monkeypatch):
    monkeypatch.setenv(cache.ENV_DIR, str(tmp_path))
    fn, loop = cache.compiled_with_c(f, cache.FORWARD_FLAGS, (), driver_source(f, n_cols), (driver_name(f),))
    return fn, SampleLoop(f, n_cols, loop)


def test_toy_loop_is_the_accumulation(tmp_path, monkeypatch):
    f = _toy_step()
    _, loop = _compiled_loop(f, 1, tmp_path, monkeypatch)
    rng = np.random.default_rng(4)
    N = 257
    cols, k, z0 = rng.normal(size=(2, N)), 0.7, np.array([0.1, -0.3, 0.5])
    Z, A, B = loop(z0, [cols], [k])
    want = [np.asarray(v) for v in f.mapaccum("acc", N)(z0, cols, k)]
    assert Z.shape == (3, N) and A.shape == (2, N) and B.shape == (1, N)
    for got, ref in zip((Z, A, B), want):
        np.testing.assert_allclose(got, ref, rtol=1e-14, atol=1e-14)
    Z2, *_ = loop(z0, [cols], [k], z_rows=2)  # only the first rows of the state kept
    assert np.array_equal(Z2, Z[:2])


def test_wrong_inputs_are_refused(tmp_path, monkeypatch):
    f = _toy_step()
    _, loop = _compiled_loop(f, 1, tmp_path, monkeypatch)
    with pytest.raises(ValueError, match="input col has shape"):
        loop(np.zeros(3), [np.zeros((3, 10))], [1.0])
    with pytest.raises(ValueError, match="wrong inputs"):
        loop(np.zeros(4), [np.zeros((2, 10))], [1.0])
    a, b = ca.SX.sym("a", 2), ca.SX.sym("b")
    with pytest.raises(ValueError, match="not a loop step"):  # its output is not its input's size
        driver_source(ca.Function("g", [a, b], [a[0] + b]), 1)


def test_closed_loop_in_c_equals_the_chunked_loop(monkeypatch):
    """simulate's loop (VDC, typical sensors, 0.3 s of Case 1) run by the C sample loop and by
    100-sample chunks (CasADi calling the compiled step): the same trajectory, bit for bit."""
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.controllers.gains import build_options
    from eha_design.plant.params import builtin_plant
    from eha_design.sim import simulation as S
    from eha_design.sim.cases import get_case

    plant = builtin_plant()
    gains = shipped_gains("vdc", plant)
    ctrl = get_controller("vdc", sensors="typical", **build_options(gains))
    case = get_case(1).truncated(0.3)
    c_loop = S.simulate_closed_loop(ctrl, plant, case, gains, seed=3)
    step = S.compiled_loop_step(ctrl, S.N_SUB_DEFAULT, ctrl.sensors)
    assert id(step) in S._LOOPS  # the C loop ran above ...
    monkeypatch.setattr(S, "_LOOPS", {})  # ... and now the chunks run
    chunked = S.simulate_closed_loop(ctrl, plant, case, gains, seed=3)
    assert not c_loop.diverged
    assert np.array_equal(c_loop.x, chunked.x) and np.array_equal(c_loop.u, chunked.u)
    for name in c_loop.extra:
        assert np.array_equal(c_loop.extra[name], chunked.extra[name]), name

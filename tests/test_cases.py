"""The simulation cases: reference derivatives, the Case 2 prefilter, the Case 3 load, errors."""

import math

import numpy as np
import pytest
from scipy import signal
from scipy.linalg import expm

from eha_design import CaseError, builtin_plant
from eha_design.plant.drive import TS_DEFAULT
from eha_design.sim.cases import (
    CASE3_LOAD_CUTOFF_HZ,
    CASE3_LOAD_ORDER,
    CASE3_LOAD_STD,
    CASE3_SEED,
    CASE5_TRUE_PLANT_FACTORS,
    OMEGA_PREFILTER,
    WINDOW_START_DEFAULT,
    get_case,
    random_load,
)


@pytest.mark.parametrize("n", [1, 2, 3, 4, 5])
def test_reference_derivatives_match_finite_differences(n):
    """Column k+1 against the central difference of column k.

    Central differences err by h^2/6 times the third derivative: relative
    (omega h)^2/6 < 1e-7 for the fastest sinusoid (3.1 Hz), ~1e-5 for the 40 rad/s
    prefilter's higher derivatives, which grow like omega^k (1e-3 allowed). Case 2's fifth derivative has a kink at the step
    (the sixth jumps by 0.01 omega^6), where the difference errs by O(h) for the samples
    next to it; those are left out.
    """
    case = get_case(n)
    R, h = case.reference, case.Ts
    for k in range(5):
        fd = (R[2:, k] - R[:-2, k]) / (2 * h)
        err = np.abs(fd - R[1:-1, k + 1])
        if n == 2 and k == 4:
            err[998:1001] = 0.0  # samples 999..1001 straddle the kink at sample 1000
        scale = np.max(np.abs(R[:, k + 1]))
        assert scale > 0
        tol = 1e-3 if n == 2 else 1e-5
        assert np.max(err) / scale < tol, (k, np.max(err) / scale)


def test_case1_is_the_seed_sinusoid():
    case = get_case(1)
    assert case.Ts == TS_DEFAULT and case.n_samples == round(2.0 / TS_DEFAULT) and case.duration == pytest.approx(2.0)
    t = case.t
    assert np.allclose(case.reference[:, 0], 0.02 * np.sin(2 * np.pi * t), atol=1e-15)
    assert case.reference[0, 1] == pytest.approx(0.02 * 2 * np.pi)
    assert np.all(case.F_load == 0)
    start = round(0.2 / TS_DEFAULT)  # the window opens at 0.2 s
    assert int(np.argmax(case.window)) == start and case.window.sum() == case.n_samples + 1 - start


def test_case2_prefilter_against_matrix_exponential():
    """The closed form against an independent exact discretisation of the 6-pole chain."""
    case = get_case(2)
    w, Ts = OMEGA_PREFILTER, case.Ts
    A = -w * np.eye(6) + w * np.eye(6, k=-1)   # x1' = w(u - x1), x_{k+1}' = w(x_k - x_{k+1})
    Bc = np.zeros(6)
    Bc[0] = w
    M = expm(np.block([[A, Bc[:, None]], [np.zeros((1, 7))]]) * Ts)
    Phi, Gam = M[:6, :6], M[:6, 6]
    C = np.zeros(6)
    C[5] = 1.0
    rows = [C @ np.linalg.matrix_power(A, k) for k in range(6)]
    x = np.zeros(6)
    ref = np.zeros((case.n_samples + 1, 6))
    for k in range(case.n_samples + 1):
        ref[k] = [r @ x for r in rows]
        u = 0.01 if k * Ts >= 0.1 - 1e-12 else 0.0  # the step holds from its sample on
        x = Phi @ x + Gam * u
    for k in range(6):
        scale = np.max(np.abs(ref[:, k]))
        assert np.max(np.abs(case.reference[:, k] - ref[:, k])) <= 1e-9 * scale, k


def test_case2_continuity_and_final_value():
    R = get_case(2).reference
    assert np.all(R[:1001] == 0.0)  # nothing before the step at 0.1 s (sample 1000)
    # No jump in x_ed or any of its five derivatives: over one sample each column moves by
    # no more than h times the largest next derivative (mean value theorem; a jump would
    # exceed it). The sixth derivative peaks at the step with 0.01 omega_f^6.
    h = 1e-4
    for k in range(6):
        bound = np.max(np.abs(R[:, k + 1])) if k < 5 else 0.01 * OMEGA_PREFILTER**6
        assert np.max(np.abs(np.diff(R[:, k]))) <= 1.001 * h * bound, k
    assert R[-1, 0] == pytest.approx(0.01, abs=1e-9)
    # at t = 1 s (a = 36) every derivative has decayed by e^-36 a^5 ~ 1e-8 of its peak
    assert np.all(np.abs(R[-1, 1:]) < 1e-7 * np.max(np.abs(R[:, 1:]), axis=0))
    assert np.max(R[:, 0]) <= 0.01 + 1e-12  # a critically damped chain does not overshoot


def test_case3_load_statistics_and_seed():
    c3 = get_case(3)
    F = c3.F_load
    assert np.std(F) == pytest.approx(CASE3_LOAD_STD, rel=1e-12)
    assert np.array_equal(F, get_case(3).F_load)  # default_rng(0): the same every time
    assert not np.allclose(F, random_load(F.size, c3.Ts, seed=1))
    np.testing.assert_array_equal(c3.reference, get_case(1).reference)
    # band-limited: power above 10x the 20 Hz corner is a tiny fraction (2nd order: -80 dB/dec^2)
    f, pxx = signal.welch(F, fs=1 / c3.Ts, nperseg=4096)
    assert pxx[f > 200].sum() < 1e-3 * pxx.sum()
    assert pxx[f < 20].sum() > 0.5 * pxx.sum()


def test_case4_and_case5_references():
    t4 = get_case(4).t
    assert np.allclose(get_case(4).reference[:, 0], 0.01 * np.sin(4 * np.pi * t4), atol=1e-15)
    c5 = get_case(5)
    t = c5.t
    x = 0.01 * np.sin(np.pi * t) + 0.005 * np.sin(2.6 * np.pi * t) + 0.002 * np.sin(6.2 * np.pi * t)
    assert np.allclose(c5.reference[:, 0], x, atol=1e-15)
    assert c5.duration == pytest.approx(4.0) and c5.window_start == 2.0
    assert int(np.argmax(c5.window)) == 20000


def test_case5_true_plant():
    p = builtin_plant()
    true = get_case(5).true_plant(p)
    for k, f in CASE5_TRUE_PLANT_FACTORS.items():
        assert getattr(true, k) == pytest.approx(f * getattr(p, k), rel=1e-15), k
    assert true.E_e == pytest.approx(0.6 * p.E_e) and true.R_e == pytest.approx(1.2 * p.R_e)
    assert true.A_e == p.A_e and true.u_max == p.u_max
    for n in (1, 2, 3, 4):
        assert get_case(n).true_plant(p) is p


@pytest.mark.parametrize("bad", [0, 6, -1, "x", 1.5, None])
def test_unknown_case(bad):
    with pytest.raises(CaseError) as exc:
        get_case(bad)
    msg = str(exc.value)
    assert "\n" not in msg and repr(bad) in msg and "1, 2, 3, 4, 5" in msg


def test_case_arrays_are_read_only():
    case = get_case(1)
    with pytest.raises(ValueError):
        case.reference[0, 0] = 1.0


def test_truncated_case():
    c = get_case(5).truncated(0.5)
    # the 2 s window no longer fits: scored after the start-up transient, as cases 1-4
    assert c.n_samples == 5000 and c.window_start == WINDOW_START_DEFAULT
    assert get_case(1).truncated(0.5).window_start == 0.2
    assert get_case(5).truncated(0.15).window_start == 0.0  # not even that fits: the whole run
    with pytest.raises(CaseError):
        get_case(1).truncated(3.0)
    assert math.isclose(c.duration, 0.5)


def test_case3_load_comes_from_the_cache_to_the_bit(tmp_path):
    """The random load is kept in the on-disk cache: a second process reads it without
    importing scipy.signal (1.2 s), and the numbers are those computed, to the bit, with the
    cache on or off."""
    import os
    import subprocess
    import sys

    from eha_design.sim.cases import _filtered_noise

    code = ("import sys, numpy as np; from eha_design.sim.cases import get_case; "
            "np.save(sys.argv[1], get_case(3).F_load); print('scipy.signal' in sys.modules)")
    env = {**os.environ, "EHA_DESIGN_CACHE_DIR": str(tmp_path / "cache")}
    env.pop("EHA_DESIGN_NO_CACHE", None)
    seen = []
    for k, extra in enumerate(({}, {}, {"EHA_DESIGN_NO_CACHE": "1"})):
        out = tmp_path / f"F{k}.npy"
        run = subprocess.run([sys.executable, "-c", code, str(out)], env={**env, **extra},
                             capture_output=True, text=True, check=True)
        seen.append((run.stdout.strip(), np.load(out)))
    assert [s for s, _ in seen] == ["True", "False", "True"]  # built, read from the cache, built
    want = _filtered_noise(len(seen[0][1]), TS_DEFAULT, CASE3_LOAD_STD, CASE3_LOAD_CUTOFF_HZ,
                           CASE3_LOAD_ORDER, CASE3_SEED)
    for _, F in seen:
        assert np.array_equal(F, want)

"""Property tests (hypothesis): file round trips, the dead-zone inverse, the discrete
P-function step, and the controllers' state layouts.

Every value is drawn within the range its validator accepts, so a failure is a writer,
a reader or a law that is wrong for a valid input, never a bad draw. The expensive
objects (SymPy expressions turned into plain functions, the VDC) are built once per
module; the example counts are small so that the file costs seconds, not minutes.
"""

from __future__ import annotations

import dataclasses
import math
import tomllib
from importlib import resources

import numpy as np
import pytest
import sympy as sp
from hypothesis import HealthCheck, assume, given, settings
from hypothesis import strategies as st

from eha_design.controllers.gains import METADATA_KEYS, GainSet, gain_spec, load_gains
from eha_design.controllers.sensors import MAX_DELAY, SIGNALS, SensorProfile, SignalSensor, load_sensors
from eha_design.export.vectors import VectorSet
from eha_design.io import atomic_write_bytes
from eha_design.numeric.vdc_step import DZ_BLEND
from eha_design.numeric.vdc_step import dead_zone_inverse as smooth_dead_zone_inverse
from eha_design.plant import model
from eha_design.plant.params import PARAMETER_INFO, PARAMETER_NAMES, PlantParams, load_plant
from eha_design.vdc import pfunction
from eha_design.vdc.design import load_design

FAST = settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
FEW = settings(max_examples=15, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])

finite = st.floats(allow_nan=False, allow_infinity=False)
positive = st.floats(min_value=0.0, exclude_min=True, allow_nan=False, allow_infinity=False)
nonneg = st.floats(min_value=0.0, allow_nan=False, allow_infinity=False)
# Text that a file must carry through unchanged: any Unicode but the surrogates (which
# no UTF-8 file can hold), including quotes, backslashes and control characters.
text = st.text(st.characters(blacklist_categories=("Cs",)), max_size=40)
share = st.floats(min_value=0.0, max_value=1.0, allow_nan=False, allow_infinity=False)
RULE = {"pos": positive, "nonneg": nonneg, "real": finite, "share": share}


# --- round trips ---------------------------------------------------------------------------
@st.composite
def plants(draw):
    values = {n: draw(RULE[PARAMETER_INFO[n][0]]) for n in PARAMETER_NAMES}
    lo, hi = sorted((values["b_n"], values["b_p"]))
    assume(lo < hi)
    values["b_n"], values["b_p"] = lo, hi
    # (the dead zone within the bus, the plant's own rule: u_max drawn above both break points)
    values["u_max"] = math.nextafter(max(abs(lo), abs(hi)), math.inf) * draw(st.floats(1.0, 2.0))
    assume(math.isfinite(values["u_max"]))
    return PlantParams(**values, source=draw(text))


@FAST
@given(p=plants())
def test_plant_toml_round_trip(tmp_path, p):
    f = tmp_path / "plant.toml"
    f.write_text(p.to_toml(), encoding="utf-8")
    back = load_plant(f)
    assert back == p
    assert back.as_vector() == p.as_vector()  # == compares floats; this also holds the order


@st.composite
def gain_sets(draw):
    name = draw(st.sampled_from(["pid", "rsmc", "vdc"]))
    spec = gain_spec(name)
    values = {}
    for n in spec.names:
        if n in spec.defaults and draw(st.booleans()):
            continue  # a file may leave out a gain that has a default
        values[n] = draw(RULE[spec.rules[n]])
    for lo, hi in spec.below:  # the projection bounds a < b
        a = values.get(lo, spec.defaults.get(lo))
        b = values.get(hi, spec.defaults.get(hi))
        assume(a != b)
        if a > b:
            values[lo], values[hi] = b, a
    meta = {}
    keys = draw(st.lists(st.sampled_from(sorted(METADATA_KEYS)), unique=True))
    for k in keys:
        meta[k] = draw({
            "source": text, "plant": text, "status": text,
            "cases": st.lists(st.integers(1, 5), max_size=5),
            "seed": st.integers(-(2**63), 2**63),
            "cost": st.one_of(st.none(), finite),
            "options": st.fixed_dictionaries({}, optional={
                **{o: st.sampled_from(allowed) for o, allowed in spec.options.items()},
                "sensors": text}),
        }[k])
    return GainSet(name, values, meta)


@FAST
@given(g=gain_sets())
def test_gains_json_round_trip(tmp_path, g):
    back = load_gains(g.write(tmp_path / "gains.json"))
    assert back == g
    assert back.vector() == g.vector()


@st.composite
def sensor_profiles(draw):
    signals = {}
    for n in draw(st.lists(st.sampled_from(SIGNALS), unique=True)):
        signals[n] = SignalSensor(measured=draw(st.booleans()), quantum=draw(nonneg), noise=draw(nonneg),
                                  bias=draw(finite), lowpass_hz=draw(nonneg))
    name = draw(st.from_regex(r"[A-Za-z][A-Za-z0-9_-]{0,12}", fullmatch=True))
    return SensorProfile(name, signals, draw(st.integers(0, MAX_DELAY)), draw(text))


@FAST
@given(prof=sensor_profiles())
def test_sensor_profile_toml_round_trip(tmp_path, prof):
    f = tmp_path / f"{prof.name}.toml"  # a profile read from a file is named by the file
    f.write_text(prof.to_toml(), encoding="utf-8")
    back = load_sensors(f)
    assert back == prof
    assert back.to_dict() == prof.to_dict()


@st.composite
def vector_sets(draw):
    n = draw(st.integers(1, 6))
    nc, ng, nq = draw(st.integers(1, 5)), draw(st.integers(0, 5)), draw(st.integers(0, 5))

    def arr(*shape):
        return np.array(draw(st.lists(finite, min_size=math.prod(shape), max_size=math.prod(shape))),
                        dtype=float).reshape(shape)

    return VectorSet(draw(st.integers(0, 10**6)), arr(n, 6), arr(n, 6), arr(n), arr(n, nc), arr(ng), arr(nq))


@FAST
@given(v=vector_sets())
def test_vector_file_round_trip(tmp_path, v):
    f = atomic_write_bytes(tmp_path / v.file_name, v.to_bytes())
    back = VectorSet.from_bytes(f.read_bytes(), str(f))
    assert back.case == v.case
    for k in ("y", "r", "u", "c", "g", "q"):
        a, b = getattr(back, k), getattr(v, k)
        assert a.shape == b.shape and np.array_equal(a, b), k
        assert np.array_equal(np.signbit(a), np.signbit(b)), k  # bit for bit, -0.0 too
    np.testing.assert_array_equal(back.c_scale, v.c_scale)


def _toml_value(v) -> str:
    if isinstance(v, str):
        return '"' + v.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, float):
        return repr(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, list):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{ " + ", ".join(f"{k} = {_toml_value(x)}" for k, x in v.items()) + " }"
    raise TypeError(type(v))


def _design_toml(data: dict) -> str:
    """The design mapping as TOML (the package reads designs, it does not write them)."""
    lines = [f"{k} = {_toml_value(v)}" for k, v in data.items() if not isinstance(v, (dict, list))
             or (isinstance(v, list) and not (v and isinstance(v[0], dict)))]
    for k, v in data.items():
        if isinstance(v, dict):
            lines += ["", f"[{k}]"] + [f"{kk} = {_toml_value(x)}" for kk, x in v.items()]
    for sub in data["subsystem"]:
        lines += ["", "[[subsystem]]"] + [f"{kk} = {_toml_value(x)}" for kk, x in sub.items()]
    return "\n".join(lines) + "\n"


SHIPPED_DESIGN = tomllib.loads(resources.files("eha_design").joinpath("data", "design_eha5.toml").read_text("utf-8"))
DESIGN = load_design("eha5")


@st.composite
def design_numbers(draw):
    """New bounds and gains (a < b, k > 0, c > 0) for every parameter of the shipped design."""
    out = []
    for _ in DESIGN.parameters:
        a, b = draw(finite), draw(finite)
        assume(a != b)
        out.append((min(a, b), max(a, b), draw(positive), draw(positive)))
    return out


@FEW
@given(numbers=design_numbers())
def test_design_file_round_trip(tmp_path, numbers):
    """A design file with other bounds and P-function gains reads back as the shipped
    design with exactly those numbers (and nothing else changed)."""
    data = {k: v for k, v in SHIPPED_DESIGN.items()}
    data["subsystem"] = [dict(s) for s in SHIPPED_DESIGN["subsystem"]]
    it = iter(numbers)
    for s in data["subsystem"]:
        s["parameters"] = [{**p, "bounds": [a, b], "k": k, "c": c} for p, (a, b, k, c) in zip(s["parameters"], it)]
    f = tmp_path / "design.toml"
    f.write_text(_design_toml(data), encoding="utf-8")
    back = load_design(f)
    it = iter(numbers)
    subs = tuple(dataclasses.replace(s, parameters=tuple(
        dataclasses.replace(p, a=a, b=b, k=k, c=c) for p, (a, b, k, c) in zip(s.parameters, it)))
        for s in DESIGN.subsystems)
    assert back == dataclasses.replace(DESIGN, subsystems=subs, source=str(f))


# --- the dead-zone inverse ----------------------------------------------------------------
_u = sp.Symbol("u_d", real=True)
_DZ_ARGS = (model.u_e, model.m_p, model.m_n, model.b_p, model.b_n)
_INV_ARGS = (_u, model.m_p, model.m_n, model.b_p, model.b_n)
DZ = sp.lambdify(_DZ_ARGS, model.dead_zone(model.u_e), "math")
EXACT_INV = sp.lambdify(_INV_ARGS, model.dead_zone_inverse(_u), "math")
SMOOTH_INV = sp.lambdify(_INV_ARGS, smooth_dead_zone_inverse(_u), "math")
BRANCHES = sp.lambdify(_INV_ARGS, model.dead_zone_branch_inverses(_u), "math")
#: Outside this band the blend gives the other branch a weight ``(1 - tanh(|u_d|/DZ_BLEND))/2``
#: below ``BLEND_WEIGHT``: the band follows from the code's DZ_BLEND.
BLEND_WEIGHT = 1e-9
BAND = DZ_BLEND * math.atanh(1 - 2 * BLEND_WEIGHT)

slopes = st.floats(0.1, 10.0)
# A dead band with an interior: hypothesis found b_n = 0, b_p = 5e-324, whose midpoint rounds to
# b_n, so no value lies strictly between them (a band a billionth of a volt wide still has one).
breaks = st.tuples(st.floats(-5.0, 5.0), st.floats(-5.0, 5.0)).filter(lambda t: t[1] - t[0] >= 1e-9)


@FAST
@given(m_p=slopes, m_n=slopes, bnp=breaks, u_d=st.floats(-300.0, 300.0))
def test_exact_dead_zone_inverse_is_a_right_inverse(m_p, m_n, bnp, u_d):
    b_n, b_p = bnp
    u = EXACT_INV(u_d, m_p, m_n, b_p, b_n)
    assert DZ(u, m_p, m_n, b_p, b_n) == pytest.approx(u_d, rel=1e-12, abs=1e-12 * (abs(b_p) + abs(b_n)))


@FAST
@given(m_p=slopes, m_n=slopes, bnp=breaks, mag=st.floats(BAND, 300.0), sign=st.sampled_from([-1.0, 1.0]))
def test_smooth_dead_zone_inverse_outside_the_blend_band(m_p, m_n, bnp, mag, sign):
    """``DZ(inverse(u_d)) = u_d`` up to the other branch's weight in the blend, which is
    below BLEND_WEIGHT for ``|u_d| >= BAND``: the error is at most that weight times the
    distance between the branch inverses, scaled by the slope of the branch it lands on."""
    b_n, b_p = bnp
    u_d = sign * mag
    u = SMOOTH_INV(u_d, m_p, m_n, b_p, b_n)
    inv_p, inv_n = BRANCHES(u_d, m_p, m_n, b_p, b_n)
    slope = m_p if u_d > 0 else m_n
    bound = BLEND_WEIGHT * slope * abs(inv_p - inv_n) + 1e-12 * (abs(u_d) + slope * abs(u))
    assert abs(DZ(u, m_p, m_n, b_p, b_n) - u_d) <= bound


@FAST
@given(m_p=slopes, m_n=slopes, bnp=breaks)
def test_smooth_dead_zone_inverse_of_zero_is_inside_the_dead_zone(m_p, m_n, bnp):
    """No jump at ``u_d = 0``: the blend sits halfway between the break points, which the
    dead zone maps to 0."""
    b_n, b_p = bnp
    u = SMOOTH_INV(0.0, m_p, m_n, b_p, b_n)
    assert b_n < u < b_p
    assert DZ(u, m_p, m_n, b_p, b_n) == 0.0


# --- the discrete P-function ------------------------------------------------------------------
_P, _s, _k, _a, _b, _c, _Ts = sp.symbols("P s k a b c T_s", real=True)
PSTEP = sp.lambdify((_P, _s, _k, _a, _b, _c, _Ts), pfunction.discrete_step(_P, _s, _k, _a, _b, _c, _Ts), "math")


def _margin(S, k, c, Ts):
    """The module's discrete margin ``Ts k S e/(1 - e)``, ``e = exp(-k c Ts)``: where a
    constant ``|s| = S`` settles beyond a bound (:func:`pfunction.discrete_step`)."""
    e = math.exp(-k * c * Ts)
    return Ts * k * S * e / -math.expm1(-k * c * Ts)


def _outside(P, a, b):
    return max(a - P, P - b, 0.0)


pf_params = st.fixed_dictionaries({
    "a": st.floats(-10.0, 10.0), "width": st.floats(1e-3, 10.0), "k": st.floats(1e-3, 1e3),
    "c": st.floats(1e-3, 1e3), "Ts": st.floats(1e-5, 1e-2),
    # (no subnormal bound: there a float keeps no relative precision, and the margin's 1e-12
    # relative check failed at S = 2.2e-309, hypothesis' draw of 2026-12-18)
    "S": st.floats(0.0, 1e3, allow_subnormal=False)})


@FAST
@given(p=pf_params, start=st.floats(0.0, 1.0), s_seq=st.lists(st.floats(-1.0, 1.0), min_size=1, max_size=60))
def test_pfunction_step_stays_within_bounds_plus_margin(p, start, s_seq):
    a, b, k, c, Ts, S = p["a"], p["a"] + p["width"], p["k"], p["c"], p["Ts"], p["S"]
    margin = _margin(S, k, c, Ts)
    assert margin <= S / c * (1 + 1e-12)  # the discrete margin is within the continuous one (docstring)
    P = a + start * (b - a)
    for x in s_seq:
        P = PSTEP(P, S * x, k, a, b, c, Ts)
        assert _outside(P, a, b) <= margin * (1 + 1e-9) + 1e-12 * (abs(a) + abs(b)), (P, a, b, margin)


@FAST
@given(p=pf_params, side=st.sampled_from([-1.0, 1.0]), excess=st.floats(1.01, 1e3), x=st.floats(-1.0, 1.0))
def test_pfunction_step_moves_an_outside_estimate_toward_the_interval(p, side, excess, x):
    """Outside beyond the margin the step shrinks the distance (``d' <= e (d + Ts k S)``,
    which is below ``d`` exactly when ``d`` exceeds the margin); with ``s = 0`` it is
    the exact decay ``d' = e d``."""
    a, b, k, c, Ts, S = p["a"], p["a"] + p["width"], p["k"], p["c"], p["Ts"], p["S"]
    d = excess * max(_margin(S, k, c, Ts), 1e-6)
    P0 = b + d if side > 0 else a - d
    e = math.exp(-k * c * Ts)
    ulp = math.ulp(max(abs(a), abs(b)) + d)  # the resolution of P near the bound
    P1 = PSTEP(P0, S * x, k, a, b, c, Ts)
    d1 = _outside(P1, a, b)
    assert d1 <= e * (d + Ts * k * S) + 4 * ulp
    if d - e * (d + Ts * k * S) > 4 * ulp:  # a decrease that floating point can show
        assert d1 < d
        assert (P1 - P0) * side < 0  # toward the interval
    Pz = PSTEP(P0, 0.0, k, a, b, c, Ts)
    assert _outside(Pz, a, b) == pytest.approx(d * e, rel=1e-12, abs=4 * ulp)


# --- the controllers' state layout -------------------------------------------------------------
@pytest.fixture(scope="module")
def controllers():
    import eha_design.controllers.vdc  # noqa: F401  (registers vdc)
    from eha_design.controllers import get_controller

    return {(n, s): get_controller(n, sensors=s) for n in ("vdc", "pid", "rsmc") for s in (None, "typical")}


@pytest.mark.parametrize("name", ["vdc", "pid", "rsmc"])
@pytest.mark.parametrize("sensors", [None, "typical"])
def test_state_log_and_gain_layouts(controllers, name, sensors):
    from eha_design.controllers import shipped_gains
    from eha_design.plant.params import builtin_plant
    from eha_design.plant.signals import MEASUREMENT_NAMES, REFERENCE_NAMES

    ctrl = controllers[(name, sensors)]
    f = ctrl.step
    for names in (ctrl.state_names, ctrl.log_names, ctrl.gain_names):
        assert len(set(names)) == len(names), [n for n in names if list(names).count(n) > 1]
    assert (f.size1_in(0), f.size1_in(3)) == (len(ctrl.state_names), len(ctrl.gain_names))
    assert (f.size1_out(1), f.size1_out(2)) == (len(ctrl.state_names), len(ctrl.log_names))
    assert f.size1_out(0) == 1
    assert (f.size1_in(1), f.size1_in(2), f.size1_in(4)) == (len(MEASUREMENT_NAMES), len(REFERENCE_NAMES),
                                                             len(PARAMETER_NAMES))
    plant = builtin_plant()
    g = np.array(shipped_gains(name, plant).vector(ctrl.gain_names))
    y0 = np.array([1e-3, 0.01, 2e6, 10.0, 5.0, 100.0])  # a plausible reading, every entry distinct
    r0 = np.zeros(len(REFERENCE_NAMES))
    c0 = np.asarray(ctrl.initial_state(np.array(plant.as_vector()), g, y0, r0)).ravel()
    assert c0.shape == (len(ctrl.state_names),) and np.all(np.isfinite(c0))
    if name == "vdc":
        # the names address the vector: each estimate starts at its nominal value clipped to
        # its bounds, the previous-sample entries at the first reading, no previous voltage
        gd = dict(zip(ctrl.gain_names, g))
        vals = {model.P[n]: v for n, v in plant.as_dict().items()}
        for p in DESIGN.parameters:
            nominal = float(p.theta.subs(vals))
            want = min(max(nominal, gd[f"a_{p.name}"]), gd[f"b_{p.name}"])
            assert c0[ctrl.state_names.index(f"{p.name}_hat")] == pytest.approx(want, rel=1e-12), p.name
        at = {n: c0[k] for k, n in enumerate(ctrl.state_names)}
        for k, n in enumerate(model.STATE_NAMES):
            # an unmeasured velocity is read from the observer, which starts at rest
            want = at["v_hat"] if ctrl.sensors is not None and n in ctrl.sensors.unmeasured else y0[k]
            assert at[f"{n}_prev"] == want, n
        assert c0[ctrl.state_names.index("F_prev")] == y0[5]
        assert c0[ctrl.state_names.index("u_prev")] == 0.0

"""The generated VDC controller against the symbolic laws, finite differences and bounds."""

from pathlib import Path

import numpy as np
import pytest
import sympy as sp
from scipy.linalg import expm

from eha_design.plant import model
from eha_design.vdc import pfunction
from eha_design.vdc.design import REFERENCE, derive, load_design
from eha_design.vdc.filters import filter_step
from eha_design.plant.params import PARAMETER_NAMES, builtin_plant
from eha_design.controllers.vdc import design_defaults, design_gains, vdc_controller
from eha_design.numeric.vdc_step import LIMITS, dead_zone_inverse
from eha_design.plant.drive import current_limit_voltages

DER = derive(load_design())
PLANT = builtin_plant()


def _gains(plant=PLANT):
    """The rule's gains without the composite update: the seed's laws, which these tests
    evaluate symbolically (tests/test_composite.py covers the composite part)."""
    g = {**design_defaults(DER), **design_gains(plant).values}
    g.update({f"gamma_{s.name}": 0.0 for s in DER.design.subsystems})
    return g


def _random_point(rng, ctrl, g):
    """A random controller state and measurement within the drive's limits."""
    lay = ctrl.aux["layouts"]["c"]
    c = np.zeros(lay.size)
    c[lay.slice("theta_hat")] = [rng.uniform(p.a, p.b) for p in DER.design.parameters]
    # (the command filters' values and rates; the load's own filters, unused at omega_fl = 0, stay 0)
    c[lay.slice("filters")][:6] = rng.normal(size=6) * np.array([1e5, 1e5, 5, 500, 2, 200])
    c[lay.index("u_prev")] = rng.uniform(-50, 50)
    y = rng.normal(size=6) * [0.01, 0.005, 1e5, 5, 1, 500]
    r = rng.normal(size=6) * [0.01, 0.005, 0.05, 0.5, 5, 50]
    y[0] = r[0] + 1e-5 * rng.normal()  # tracking: lambda (x_ed - x_e) stays moderate
    c[lay.index("F_prev")] = y[5]  # the load was the same a sample ago (its rate is tested apart)
    c[lay.slice("y_prev")] = y[:5]  # the previous measurement (the composite update's)
    return c, y, r


def test_generated_step_equals_the_symbolic_laws():
    """The step's required values and estimates equal the SymPy laws evaluated directly."""
    ctrl = vdc_controller(derivatives="filter", friction_velocity="measured")
    gd = _gains()
    g = np.array([gd[n] for n in ctrl.gain_names])
    q = np.array(PLANT.as_vector())
    rng = np.random.default_rng(3)
    lc, llog = ctrl.aux["layouts"]["c"], ctrl.aux["layouts"]["log"]
    checked = held = 0
    for _ in range(30):
        c, y, r = _random_point(rng, ctrl, g)
        u, c_next, log = (np.asarray(v).ravel() for v in ctrl.step(c, y, r, g, q))
        vals = {s: y[k] for k, s in enumerate(model.STATE)} | {model.F_e: y[5]}
        vals |= {s: r[k] for k, s in enumerate(REFERENCE)}
        vals |= {model.P[n]: q[k] for k, n in enumerate(PARAMETER_NAMES)}
        theta, theta_next = c[lc.slice("theta_hat")], c_next[lc.slice("theta_hat")]
        vals |= {p.hat: theta[k] for k, p in enumerate(DER.design.parameters)}
        vals |= {s: gd[s.name] for s in DER.design.gains}
        d = DER.design
        vals[d.required_velocity] = float(DER.definitions[d.required_velocity].subs(vals))
        vals[d.subsystems[0].d_required] = float(DER.definitions[d.subsystems[0].d_required].subs(vals))
        req, upd = [], []
        for level, (s, law) in enumerate(zip(d.subsystems, DER.laws)):
            if level > 0:
                # the filter's rate, of which the law takes the share sigma (the rule's: 0.6 for
                # the cylinder), all of it beyond the flat trajectory's (no flat rates here)
                vals[s.d_required] = gd[f"sigma_{s.name}"] * c[lc.index(f"d{s.required}_f")]
            upd += [float(e.subs(vals)) for e in law.update]
            vals[s.next_required] = float(law.next_required.subs(vals))
            req.append(vals[s.next_required])
        if abs(req[2]) >= LIMITS[model.i_e][1] * PLANT.i_max or abs(req[0]) >= LIMITS[model.P_e][1] * PLANT.P_max:
            continue  # the drive's clamp is active: not the bare law
        checked += 1
        want = np.array(req)
        got = np.concatenate([log[llog.slice("required")], log[llog.slice("u_ed")]])  # req: ..., u_ed
        np.testing.assert_allclose(got, want, rtol=1e-10, atol=1e-12 * np.abs(want).max())
        pv = {model.P[n]: q[j] for j, n in enumerate(PARAMETER_NAMES)}
        u_d = float(dead_zone_inverse(sp.Float(req[3])).subs(pv))
        lo, hi = (float(e.subs(pv).subs(vals)) for e in current_limit_voltages(ctrl.Ts))
        want_u = min(max(u_d, max(-PLANT.u_max, lo)), min(PLANT.u_max, hi))
        assert u[0] == pytest.approx(want_u, rel=1e-10, abs=1e-9)
        # Conditional adaptation: the estimates hold while the voltage is limited.
        limited = want_u != u_d
        held += limited
        for k, p in enumerate(DER.design.parameters):
            sym = dict(zip(sp.symbols("P s k a b c Ts"), [theta[k], upd[k], gd[f"k_{p.name}"], gd[f"a_{p.name}"],
                                                           gd[f"b_{p.name}"], gd[f"c_{p.name}"], ctrl.Ts]))
            P_, s_, k_, a_, b_, c_, T_ = sp.symbols("P s k a b c Ts")
            want_th = theta[k] if limited else float(pfunction.discrete_step(P_, s_, k_, a_, b_, c_, T_).subs(sym))
            assert theta_next[k] == pytest.approx(want_th, rel=1e-10, abs=1e-12 * abs(p.b - p.a))
    assert checked >= 10 and 0 < held < checked  # both branches exercised


def _estimated_plant(q, theta_hat):
    """The plant vector with each symbol the design's parameters define set from the
    estimates (E_e = V_e / (4 C_h), F_s = F_sc + F_c, the others directly)."""
    from eha_design.vdc.design import parameter_coordinates
    coords = parameter_coordinates(DER.design.parameters, "test")
    vals = {p.true: v for p, v in zip(DER.design.parameters, theta_hat)}
    vals |= {model.P[n]: q[k] for k, n in enumerate(PARAMETER_NAMES)}
    out = np.array(q, dtype=float)
    for k, n in enumerate(PARAMETER_NAMES):
        if model.P[n] in coords:
            out[k] = float(coords[model.P[n]].subs(vals))
    return out


def test_exact_mode_reads_no_command_filter_and_holds_its_states():
    """Exact derivatives read no filter: the command and every other state come out the same
    whatever the filters hold, and the filters' states come out as they went in (so holding
    them, not stepping them, left every exact-mode trajectory the same to the bit)."""
    ctrl = vdc_controller(derivatives="exact")
    gd = _gains()
    g = np.array([gd[n] for n in ctrl.gain_names])
    q = np.array(PLANT.as_vector())
    filt = ctrl.aux["layouts"]["c"].slice("filters")
    rng = np.random.default_rng(1)
    for _ in range(5):
        c, y, r = _random_point(rng, ctrl, g)
        u, c_next, log = (np.asarray(v).ravel() for v in ctrl.step(c, y, r, g, q))
        c2 = c.copy()
        c2[filt] = rng.normal(size=c2[filt].size) * 10
        u2, c_next2, log2 = (np.asarray(v).ravel() for v in ctrl.step(c2, y, r, g, q))
        assert np.array_equal(u, u2) and np.array_equal(log, log2)
        assert np.array_equal(np.delete(c_next, np.arange(c.size)[filt]), np.delete(c_next2, np.arange(c.size)[filt]))
        assert np.array_equal(c_next[filt], c[filt]) and np.array_equal(c_next2[filt], c2[filt])


def test_exact_rates_match_finite_differences():
    """The AD rates equal the derivative of the required values along the model, the
    reference and the adaptation law (central differences, step 1e-7 s)."""
    ctrl = vdc_controller(derivatives="exact")
    gd = _gains()
    g = np.array([gd[n] for n in ctrl.gain_names])
    q = np.array(PLANT.as_vector())
    from eha_design.numeric.bridge import casadi_function
    chain = ctrl.aux["required_chain"]
    nominal = casadi_function("f", [("x", model.STATE), ("u", [model.u_e]), ("F_e", [model.F_e]), ("p", model.PARAMS)],
                              [("xdot", list(model.state_derivative(model.u_e)))])
    rng = np.random.default_rng(0)
    lc = ctrl.aux["layouts"]["c"]
    hats = lc.slice("theta_hat")
    for _ in range(5):
        c, y, r = _random_point(rng, ctrl, g)
        y[1] = 0.05 + abs(y[1])  # away from the friction's kink at v = 0
        r[1] = y[1] + 0.01
        req, rates = (np.asarray(v).ravel() for v in chain(c, y, r, g, q))
        # the estimates' rates: from the step's log of s and the P-function rate
        _, _, log = ctrl.step(c, y, r, g, q)
        logv = np.asarray(log).ravel()
        s = np.array([logv[ctrl.log_names.index(f"s_{p.name}")] for p in DER.design.parameters])
        th_rate = np.array([float(pfunction.rate(sp.Float(c[hats][k]), sp.Float(s[k]), gd[f"k_{p.name}"], gd[f"a_{p.name}"],
                                                 gd[f"b_{p.name}"], gd[f"c_{p.name}"]))
                            for k, p in enumerate(DER.design.parameters)])
        # along the controller's model: the estimates in place of the plant symbols
        xdot = np.asarray(nominal(y[:5], c[lc.index("u_prev")], y[5], _estimated_plant(q, c[hats]))).ravel()
        h = 1e-7

        def at(sign):
            cc = c.copy()
            cc[hats] += sign * h * th_rate
            yy = y.copy()
            yy[:5] += sign * h * xdot
            rr = r + sign * h * np.append(r[1:], 0.0)
            return np.asarray(chain(cc, yy, rr, g, q)[0]).ravel()

        fd = (at(1) - at(-1)) / (2 * h)
        for k in range(len(req)):
            lim = [LIMITS[model.P_e][1] * PLANT.P_max, np.inf, LIMITS[model.i_e][1] * PLANT.i_max][k]
            if abs(req[k]) < lim:  # clamps inactive
                assert rates[k] == pytest.approx(fd[k], rel=1e-4, abs=1e-6 * abs(fd[k]) + 1e-9), k


def test_filter_discretisation_is_the_matrix_exponential():
    w, T = 1234.0, 1e-4
    A = np.array([[0, 1], [-w**2, -2 * w]])
    M = expm(np.block([[A, np.array([[0], [w**2]])], [np.zeros((1, 3))]]) * T)
    x, dx, r = 0.3, -2.0, 1.5
    want = M[:2, :2] @ [x, dx] + M[:2, 2] * r
    got = [float(e) for e in filter_step(sp.Float(x), sp.Float(dx), sp.Float(r), sp.Float(w), sp.Float(T))]
    np.testing.assert_allclose(got, want, rtol=1e-12)


@pytest.mark.parametrize("u_d", [-200.0, -3.0, -0.8, 0.8, 3.0, 150.0])
def test_dead_zone_inverse(u_d):
    """DZ(inverse(u_d)) = u_d away from the blend (|u_d| >> DZ_BLEND)."""
    vals = {model.P[n]: v for n, v in PLANT.as_dict().items()}
    u = float(dead_zone_inverse(sp.Float(u_d)).subs(vals))
    assert float(model.dead_zone(sp.Float(u)).subs(vals)) == pytest.approx(u_d, rel=1e-6)


def test_estimates_respect_bounds_on_case5():
    """Over Case 5 each estimate stays within its bounds plus the P-function's margin,
    measured as the largest |s|/c the run produced (the correction dynamics)."""
    from eha_design.sim.cases import get_case
    from eha_design.sim.simulation import simulate_closed_loop

    ctrl = vdc_controller()
    gd = _gains()
    g = np.array([gd[n] for n in ctrl.gain_names])
    tr = simulate_closed_loop(ctrl, PLANT, get_case(5), g)
    assert tr.status == "ok"
    for p in DER.design.parameters:
        est = tr.extra[f"{p.name}_hat"]
        margin = np.max(np.abs(tr.extra[f"s_{p.name}"])) / p.c
        assert p.a - margin - 1e-15 <= est.min() and est.max() <= p.b + margin + 1e-15, p.name
    moved = [p.name for p in DER.design.parameters if np.ptp(tr.extra[f"{p.name}_hat"]) > 0]
    assert len(moved) >= 10  # the adaptation is active, so the bound check means something


def test_the_load_filter_band_limits_the_rates_of_the_measured_load():
    """``omega_fl``: each required value's part in the measured load gets its own command
    filter. At ``omega_fl = omega_f`` the two filters add up to the single one (the filter is
    linear; the same run to rounding), and ``0`` is that single filter. Narrower, the rates
    carry less of the load's high frequencies, whose chain to the required current grows
    with the square of the frequency: Case 3 (its random load; 0.6 s, typical, seed 0)
    measured 67.3 A RMS at 0 against 27.6 A at 80 rad/s (tracking 15.0 against 23.7 um)."""
    from eha_design.controllers import get_controller
    from eha_design.controllers.gains import build_options, load_gains
    from eha_design.sim.cases import get_case
    from eha_design.sim.simulation import simulate_closed_loop

    plant = builtin_plant()
    case = get_case(3).truncated(0.6)
    # the gains these figures were measured with (shipped before the flat rates)
    g = load_gains(Path(__file__).parent / "data" / "vdc_ringing_79hz.json")
    ctrl = get_controller("vdc", sensors="typical", **build_options(g))
    runs = {fl: simulate_closed_loop(ctrl, plant, case, g.replace(omega_fl=fl).vector(ctrl.gain_names),
                                     sensors="typical", seed=0)
            for fl in (0.0, g.values["omega_f"], 80.0)}
    single, split, narrow = runs.values()
    # (measured: 1.8e-14 of each state's range, 4.9e-12 V)
    assert np.max(np.abs(split.x - single.x) / np.ptp(single.x, axis=0)) < 1e-10
    np.testing.assert_allclose(split.u, single.u, rtol=0, atol=1e-9)
    w = case.window
    i_rms = {k: float(np.sqrt(np.mean(tr.x[w, 4] ** 2))) for k, tr in runs.items()}
    assert i_rms[80.0] < 0.5 * i_rms[0.0], i_rms


def test_the_step_built_without_the_load_filter_is_the_same_loop_at_omega_fl_0():
    """``load_filter=False`` (the tuner's loop while ``omega_fl`` stays 0) gives the full
    controller's run at ``omega_fl = 0`` to the bit, and ignores ``omega_fl`` (its filters'
    states carried unchanged); its graph is what the shipped gains were tuned through
    (``test_shipped_gains``: their recorded commands made again)."""
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.sim.cases import get_case
    from eha_design.sim.simulation import simulate_closed_loop

    plant = builtin_plant()
    case = get_case(3).truncated(0.3)
    g = shipped_gains("vdc")
    full = get_controller("vdc", sensors="typical")
    bare = get_controller("vdc", sensors="typical", load_filter=False)
    assert bare.state_names == full.state_names and bare.gain_names == full.gain_names
    assert bare.options["load_filter"] is False and full.options["load_filter"] is True

    def run(ctrl, fl):
        return simulate_closed_loop(ctrl, plant, case, g.replace(omega_fl=fl).vector(ctrl.gain_names),
                                    sensors="typical", seed=0)

    a, b = run(full, 0.0), run(bare, 0.0)
    assert np.array_equal(a.x, b.x) and np.array_equal(a.u, b.u)
    assert np.array_equal(run(bare, 250.0).u, b.u)  # omega_fl ignored
    assert not np.array_equal(run(full, 250.0).u, a.u)  # ... where the full controller uses it


def test_flat_rates_take_the_command_filters_lag_off_a_move():
    """Filter mode: a command filter's rate lags a ramping rate by 2/omega_f, and the piston lags
    the move by it. Fed the required values' rates along the reference's flat trajectory
    (``flat_rates=1``), the filters delay only what feedback adds. Case 2's step accelerating
    (0.2-0.3 s), the shipped gains, the proof's sensors: measured, a mean error of 1.89 um
    with the filters alone against 0.012 um fed."""
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.sim.cases import get_case
    from eha_design.sim.simulation import simulate_closed_loop

    plant, g, case = builtin_plant(), shipped_gains("vdc"), get_case(2).truncated(0.3)
    lag = {}
    for share in (0.0, 1.0):
        tr = simulate_closed_loop(get_controller("vdc", derivatives="filter", flat_rates=share), plant, case, g)
        assert tr.status == "ok", tr.message
        e, w = tr.x[:, 0] - tr.x_ref, (tr.t >= 0.2) & (tr.t < 0.3)
        lag[share] = abs(float(np.mean(e[w])))
    assert lag[0.0] > 0.5e-6  # the lag is there to take off
    assert lag[1.0] < 0.1 * lag[0.0], lag


@pytest.mark.parametrize("share, derivatives", [(-0.1, "filter"), (1.5, "filter"), (float("nan"), "filter"),
                                                 (True, "filter"), ("half", "filter"), (0.5, "exact")])
def test_a_bad_flat_rates_share_is_refused(share, derivatives):
    from eha_design.controllers import get_controller
    from eha_design.errors import ControllerError

    with pytest.raises(ControllerError, match="flat_rates"):
        get_controller("vdc", derivatives=derivatives, flat_rates=share)


def test_flat_rates_off_is_the_graph_the_filters_had():
    """``flat_rates=0`` given is the default build, without the flat trajectory, and records no
    share; a share adds the flat trajectory's arithmetic and is recorded. (Measured, not asserted
    here: the former shipped file on the default build gives its recorded figures to 4 digits,
    ``tests/measure_flat_rates.py --shares 0``.)"""
    from eha_design.controllers import get_controller

    off, on = get_controller("vdc", derivatives="filter"), get_controller("vdc", derivatives="filter", flat_rates=1)
    explicit = get_controller("vdc", derivatives="filter", flat_rates=0)
    assert explicit.step.n_instructions() == off.step.n_instructions() < on.step.n_instructions()
    assert "flat_rates" not in off.options and on.options["flat_rates"] == 1.0


def test_a_gains_files_build_options_build_its_loop():
    """The options the shipped file's gains were made for, for every command that runs them;
    a derivative mode given instead of the file's replaces it, and exact rates take no flat ones."""
    from eha_design.controllers import shipped_gains
    from eha_design.controllers.gains import build_options, load_gains

    g = shipped_gains("vdc")
    assert build_options(g) == {"derivatives": "filter", "flat_rates": 1.0}
    assert build_options(g, "exact") == {"derivatives": "exact"}
    assert build_options(load_gains(Path(__file__).parent / "data" / "vdc_ringing_79hz.json")) == {"derivatives": "filter"}
    assert build_options(shipped_gains("pid"), "exact") == {}

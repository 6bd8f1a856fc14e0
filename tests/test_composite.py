"""The composite (prediction-error, least-squares) update of the VDC estimates."""

from pathlib import Path

import numpy as np
import pytest
import sympy as sp

from eha_design.plant import model
from eha_design.sim.cases import Case, get_case
from eha_design.vdc.design import derive, load_design
from eha_design.controllers.gains import load_gains
from eha_design.plant.params import builtin_plant
from eha_design.sim.simulation import simulate_closed_loop
from eha_design.controllers.vdc import true_parameter_values, vdc_controller

DER = derive(load_design())
PLANT = builtin_plant()
SUBSYSTEMS = [s.name for s in DER.design.subsystems]
#: The parameters the Case 5 reference excites (eha_design.analysis.excitation; B_e and K_vis only
#: as a sum, C_el below 1 % of its balance).
EXCITED = ("m_e", "F_c", "F_sc", "C_h", "J_m", "B_m", "R_e")


def test_prediction_regressor_reproduces_the_balance():
    """``Y_p theta + known_p - input`` is the balance ``inertia d_flow - dynamics``."""
    for law in DER.laws:
        s, pr = law.subsystem, law.prediction
        lhs = pr.reproduce() - s.input
        want = s.inertia * s.d_flow - s.dynamics
        assert sp.simplify(sp.expand(lhs - want)) == 0, s.name


def _run(case, gamma):
    """Filter-derivative VDC with gains tuned over robust plants with ideal sensors (the
    composite update's own test: every balance measured, so every estimate can converge)."""
    ctrl = vdc_controller(derivatives="filter")
    vals = dict(load_gains(Path(__file__).parent / "data" / "vdc_filter_robust_ideal.json").values)
    vals.update({f"gamma_{n}": gamma for n in SUBSYSTEMS})
    tr = simulate_closed_loop(ctrl, PLANT, case, np.array([vals[n] for n in ctrl.gain_names]))
    assert tr.status == "ok", tr.message
    return tr


def test_prediction_error_vanishes_on_the_true_model():
    """On a plant equal to the controller's model the sampled balances hold: every
    prediction error stays below 0.5 % of its subsystem's input effort (measured: 0.12 %
    for the load, where the friction's steep tanh crosses v = 0 within a few samples,
    <= 0.01 % for the others; a flow's rate or the held voltage a sample off would make it
    of the order of the inertia term, 50-100 % of the input here)."""
    c5 = get_case(5).truncated(1.0)
    nominal = Case(c5.number, c5.title, c5.Ts, c5.reference, c5.F_load, c5.window_start, {}, c5.x0)
    tr = _run(nominal, gamma=0.0)
    x = dict(zip(model.STATE_NAMES, tr.x.T))
    inputs = {"actuator": PLANT.A_e * x["P_e"], "cylinder": PLANT.V_p * x["w_e"],
              "motor_torque": PLANT.K_m * x["i_e"], "motor_electrical": tr.u}
    for n in SUBSYSTEMS:
        eps = tr.extra[f"eps_{n}"][100:]
        scale = np.sqrt(np.mean(inputs[n][100:] ** 2))
        assert np.sqrt(np.mean(eps**2)) < 5e-3 * scale, n


@pytest.fixture(scope="module")
def case5_runs():
    case = get_case(5)
    return case, _run(case, gamma=0.0), _run(case, gamma=3000.0)


def test_composite_update_finds_the_case5_parameters(case5_runs):
    """Case 5: with the composite update every excited estimate ends within 10 % of the
    way from the nominal to the true value (and B_e + K_vis, which only the sum is
    identified, within 10 %); the seed's gradient law alone moves none 10 % of the way."""
    case, seed_only, composite = case5_runs
    nom, true = true_parameter_values(PLANT), true_parameter_values(case.true_plant(PLANT))
    for name in EXCITED:
        k = f"{name}_hat"
        progress = (composite.extra[k][-1] - nom[k]) / (true[k] - nom[k])
        assert abs(progress - 1) < 0.1, (name, progress)
        assert abs((seed_only.extra[k][-1] - nom[k]) / (true[k] - nom[k])) < 0.1, name
    total = lambda d: d["B_e_hat"] + d["K_vis_hat"]  # noqa: E731
    end = {k: composite.extra[k][-1] for k in ("B_e_hat", "K_vis_hat")}
    assert abs((total(end) - total(nom)) / (total(true) - total(nom)) - 1) < 0.1
    # Parameters the true plant shares with the nominal one stay put.
    for name in ("A_e", "V_p", "L_e", "K_e"):
        k = f"{name}_hat"
        assert abs(composite.extra[k][-1] / nom[k] - 1) < 0.02, name


def test_composite_update_keeps_the_tracking(case5_runs):
    """Identifying the plant does not cost tracking accuracy on Case 5 (within 10 %)."""
    case, seed_only, composite = case5_runs
    w = case.window
    rms = lambda tr: np.sqrt(np.mean((tr.x[w, 0] - tr.x_ref[w]) ** 2))  # noqa: E731
    assert rms(composite) < 1.1 * rms(seed_only)


def test_noise_floor_keeps_the_start_of_a_noisy_fit():
    """The actuator's balance under typical pressure and load noise, the velocity measured:
    with nu_actuator = 0 the normalised step scales the noise by 1/|psi| while the piston is
    near rest (the running power starts at 0) and throws the estimates off (measured at 2 s:
    m_e 421 kg, true 39); with nu from the profile's noise (balance_noise; 212 N with the velocity measured) every
    excited actuator estimate is within 5 % at 2 s (measured: m_e -1.0 %, F_c +0.8 %,
    F_sc -4.0 %)."""
    import dataclasses

    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.controllers.sensors import SignalSensor, load_sensors
    from eha_design.controllers.vdc import balance_noise

    typ = load_sensors("typical")
    prof = dataclasses.replace(typ, signals={**typ.signals, "v_e": SignalSensor(measured=True)})
    nu = balance_noise(PLANT, prof)
    assert nu["nu_actuator"] == pytest.approx(np.hypot(PLANT.A_e * 3e4, 10.0), rel=0.01)  # the file's noise figures
    # the voltage is the controller's own: the armature's noise is its current's rate alone
    assert nu["nu_motor_electrical"] == pytest.approx(PLANT.L_e * np.sqrt(2 * (0.2**2 + 0.1**2 / 12)) / 1e-4, rel=0.01)
    case = get_case(5).truncated(2.0)
    truth = true_parameter_values(case.true_plant(PLANT))
    ctrl = get_controller("vdc", sensors=prof)
    err = {}
    for floor in (False, True):
        g = shipped_gains("vdc").replace(gamma_actuator=3000.0, **(nu if floor else dict.fromkeys(nu, 0.0)))
        tr = simulate_closed_loop(ctrl, PLANT, case, g.vector(ctrl.gain_names), sensors=prof, seed=0)
        assert not tr.diverged
        err[floor] = {n: abs(tr.extra[f"{n}_hat"][-1] / truth[f"{n}_hat"] - 1) for n in ("m_e", "F_c", "F_sc")}
    assert max(err[True].values()) < 0.05, err[True]
    assert err[False]["m_e"] > 1.0, err[False]


def test_noise_floor_counts_the_noise_of_the_sampled_rate():
    """Each balance's rate (``J_m dw_e``, ``L_e di_e``, ``m_e dv_e``) is a difference of readings
    over a sample, the noisiest term of the balance, and the floor counts it: from the profile
    file's figures, ``J_m sqrt(2) 0.1 rad/s / Ts``, ``L_e sqrt(2) 0.2 A / Ts``, and along the
    encoder the second difference of its 1 um step. Case 2 starts at rest, where the motor's
    regressors are that noise alone: with the measured side's floor only (``K_m`` times the
    current's noise, and 0 V) the update threw the motor's estimates off before the step
    (measured, the true plant the nominal one: J_m -88 % and R_e -23 % at 0.1 s, R_e +20 % at
    0.5 s); with the rate's noise counted they stay within 1 % (measured: 0.6 %)."""
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.controllers.vdc import balance_noise

    var = lambda noise, quantum=0.0: noise**2 + quantum**2 / 12  # noqa: E731
    nu = balance_noise(PLANT, "typical")
    Ts = 1e-4
    assert nu["nu_motor_torque"] == pytest.approx(
        np.hypot(PLANT.J_m * np.sqrt(2 * var(0.1)) / Ts, PLANT.K_m * np.sqrt(var(0.2, 0.1))), rel=0.01)
    assert nu["nu_motor_electrical"] == pytest.approx(PLANT.L_e * np.sqrt(2 * var(0.2, 0.1)) / Ts, rel=0.01)
    encoder = PLANT.m_e * np.sqrt(var(0.0, 1e-6) / 4) / Ts**2
    assert nu["nu_actuator"] == pytest.approx(np.hypot(np.hypot(PLANT.A_e * np.sqrt(var(3e4, 2.5e3)),
                                                                np.sqrt(var(10.0, 2.0))), encoder), rel=0.01)
    case = get_case(2).truncated(0.5)
    truth = true_parameter_values(case.true_plant(PLANT))
    ctrl = get_controller("vdc", sensors="typical")
    err = {}
    measured_side = {"nu_motor_torque": PLANT.K_m * np.sqrt(var(0.2, 0.1)), "nu_motor_electrical": 0.0}
    for floor, g in (("rate", shipped_gains("vdc").replace(**nu)),
                     ("measured side", shipped_gains("vdc").replace(**{**nu, **measured_side}))):
        tr = simulate_closed_loop(ctrl, PLANT, case, g.vector(ctrl.gain_names), sensors="typical", seed=0)
        assert not tr.diverged
        err[floor] = {n: abs(tr.extra[f"{n}_hat"][-1] / truth[f"{n}_hat"] - 1) for n in ("J_m", "R_e")}
    assert max(err["rate"].values()) < 0.01, err
    assert err["measured side"]["R_e"] > 0.1, err


def test_without_a_velocity_sensor_the_load_balance_is_fitted_along_the_encoder():
    """Case 5 (2 s), typical sensors (no velocity sensor), the actuator's update on with the
    profile's noise floor: fitted late along the encoder's central difference, the excited
    actuator estimates end within 10 % (measured at 2 s: m_e +3.1 %, F_c +1.7 %, F_sc -4.7 %);
    along the observer's v_hat the fit learns the observer's error (m_e -48 %)."""
    from eha_design.controllers import get_controller, shipped_gains
    from eha_design.controllers.vdc import balance_noise

    assert get_controller("vdc", sensors="typical").options["fit_velocity"] == "encoder"
    assert get_controller("vdc", sensors="ideal").options["fit_velocity"] == "reading"
    assert get_controller("vdc", sensors="typical", fit_velocity="reading").options["fit_velocity"] == "reading"
    from eha_design.errors import ControllerError

    with pytest.raises(ControllerError, match="fit_velocity = 'observer' must be one of reading, encoder"):
        vdc_controller(fit_velocity="observer")
    case = get_case(5).truncated(2.0)
    truth = true_parameter_values(case.true_plant(PLANT))
    g = shipped_gains("vdc").replace(gamma_actuator=3000.0, **balance_noise(PLANT, "typical"))
    err = {}
    for fit in ("encoder", "reading"):
        ctrl = get_controller("vdc", sensors="typical", fit_velocity=fit)
        tr = simulate_closed_loop(ctrl, PLANT, case, g.vector(ctrl.gain_names), sensors="typical", seed=0)
        assert not tr.diverged
        err[fit] = {n: abs(tr.extra[f"{n}_hat"][-1] / truth[f"{n}_hat"] - 1) for n in ("m_e", "F_c", "F_sc")}
    assert max(err["encoder"].values()) < 0.1, err["encoder"]
    assert err["reading"]["m_e"] > 0.3, err["reading"]

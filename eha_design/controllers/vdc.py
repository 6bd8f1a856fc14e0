"""The adaptive VDC controller (the seed's method) in the controller registry.

The step itself is generated from the symbolic laws in :mod:`eha_design.numeric.vdc_step`;
this module holds what a user sets: the gains' defaults, the documented starting-gain rule
(:func:`design_gains`), the factory :func:`vdc_controller` and its registration.
"""

from __future__ import annotations

import numpy as np

from typing import TYPE_CHECKING

from ..errors import ControllerError
from ..numeric.vdc_stored import DERIVATIVE_MODES, vdc_functions, vdc_layouts
from ..plant.drive import TS_DEFAULT
from ..plant.params import PlantParams
from .base import SampledController, sample_period

if TYPE_CHECKING:  # annotations only: the derivation (SymPy) is imported where it is used
    from ..vdc.design import Derivation, Subsystem


#: Default command-filter bandwidth [rad/s].
OMEGA_F_DEFAULT = 1000.0
#: Default bandwidth of the prediction filter of the composite update [rad/s] ...
OMEGA_P_DEFAULT = 200.0
#: ... and its default rates gamma_<subsystem> [1/s]: 0 is the seed's gradient law alone.
GAMMA_DEFAULT = 0.0
#: The velocities the composite update can fit along (:func:`vdc_controller`).
FIT_VELOCITIES = ("reading", "encoder")
#: Default forgetting time of the least-squares gain [s].
TAU_LS_DEFAULT = 1.0
#: Default noise floor nu_<subsystem> of the composite update's normalisation [the balance's
#: units]: 0, as before it existed. Set it to the RMS sensor noise of the subsystem's measured
#: balance (:func:`balance_noise`) when that update is on.
NU_DEFAULT = 0.0
#: The unit of each subsystem's balance, by the flow it is written along.
BALANCE_UNITS = {"v_e": "N", "P_e": "m^3/s", "w_e": "N*m", "i_e": "V"}


def design_defaults(der: "Derivation") -> dict[str, float]:
    """The design file's adaptation constants, the default filter bandwidths, and the
    composite update off (the seed's method)."""
    return _defaults([(p.name, p.k, p.c, p.a, p.b) for p in der.design.parameters],
                     [s.name for s in der.design.subsystems])


def _defaults(parameters, subsystems) -> dict[str, float]:
    out = {"omega_f": OMEGA_F_DEFAULT, "omega_fl": 0.0, "omega_p": OMEGA_P_DEFAULT, "tau_ls": TAU_LS_DEFAULT}
    for name, k, c, a, b in parameters:
        out.update({f"k_{name}": k, f"c_{name}": c, f"a_{name}": a, f"b_{name}": b})
    out.update({f"gamma_{s}": GAMMA_DEFAULT for s in subsystems})
    out.update({f"nu_{s}": NU_DEFAULT for s in subsystems})
    out.update({f"sigma_{s}": 1.0 for s in subsystems[1:]})  # the filters' rates whole
    return out


def vdc_controller(*, Ts: float = TS_DEFAULT, derivatives: str = "filter", design: str | None = None,
                   dead_zone_compensation: bool = True, friction_velocity: str = "desired",
                   composite: bool = True, fit_velocity: str = "reading", load_filter: bool = True,
                   flat_rates: float = 0.0, rate_shares: bool = True) -> SampledController:
    """The adaptive VDC controller of ``design`` (default: the seed's ``eha5``).

    Parameters
    ----------
    Ts : float
        Sample period [s].
    derivatives : {"filter", "exact"}
        How the rates of the required values are formed (module docstring).
    design : str, optional
        Design file path or built-in name.
    dead_zone_compensation : bool
        Apply the smooth dead-zone inverse of the nominal model to ``u_ed``.
    composite : bool
        ``False`` builds the step without the composite update (its states are carried
        unchanged, its gains ignored): the same loop as ``gamma = 0``, cheaper to
        evaluate; the tuner optimises it (:data:`eha_design.tuning.tuner.UNTUNED_OFF`).
    fit_velocity : {"reading", "encoder"}
        The piston velocity the composite update fits its balances along: the reading
        ``v_e`` (a velocity sensor, or the proof's exact state), or, with no velocity
        sensor, the encoder's central difference two samples late
        (:mod:`eha_design.numeric.vdc_step`). :func:`eha_design.controllers.get_controller`
        takes ``"encoder"`` for a sensor profile that does not measure ``v_e``.
    load_filter : bool
        ``False`` builds the step without the measured load's own command filter
        (:func:`eha_design.numeric.vdc_step._filters_next`; its states are carried unchanged,
        ``omega_fl`` ignored): the same values as ``omega_fl = 0``, in the graph the shipped
        gains were tuned through; the tuner optimises it while ``omega_fl`` is held at 0.
    flat_rates : float
        Filter mode: the share ``k`` in [0, 1] of each required value's rate along the
        reference's flat trajectory fed to its command filter
        (:func:`eha_design.numeric.vdc_step._flat_rate`), which takes the filter's lag off the
        move. 0 (the default) builds the step without it, the graph of the gains files made
        before it; the shipped file records 1 (:func:`eha_design.controllers.gains.build_options`
        builds a file's controller). Measured in ``tests/measure_flat_rates.py``.
    rate_shares : bool
        ``False`` builds the filter-mode step without the rate shares ``sigma_<subsystem>``
        (:func:`eha_design.numeric.vdc_step._required_rate`; the gains ignored): the same values
        as every share at 1, in the graph the shipped gains were tuned through; the tuner
        optimises it while the shares are 1 and not tuned.
    """
    if derivatives not in DERIVATIVE_MODES:
        raise ControllerError(f"derivatives = {derivatives!r} must be one of {', '.join(DERIVATIVE_MODES)}")
    Ts = sample_period("vdc", Ts)
    if friction_velocity not in ("desired", "measured"):
        raise ControllerError(f"friction_velocity = {friction_velocity!r} must be 'desired' or 'measured'")
    if fit_velocity not in FIT_VELOCITIES:
        raise ControllerError(f"fit_velocity = {fit_velocity!r} must be one of {', '.join(FIT_VELOCITIES)}")
    from .gains import is_flat_share

    if not is_flat_share(flat_rates):
        raise ControllerError(f"flat_rates = {flat_rates!r} must be a number in [0, 1]")
    if flat_rates and derivatives != "filter":
        raise ControllerError(f"flat_rates = {flat_rates!r} needs derivatives = 'filter' (it feeds the command filters)")
    # from the on-disk cache when it holds this build (no SymPy then), else derived and stored
    fns = vdc_functions(design, derivatives, float(Ts), bool(dead_zone_compensation), friction_velocity,
                        bool(composite), fit_velocity, bool(load_filter), float(flat_rates), bool(rate_shares))
    init, layouts = fns["init"], vdc_layouts(fns)

    def initial_state(q: np.ndarray, g: np.ndarray, y0: np.ndarray, r0: np.ndarray) -> np.ndarray:
        return np.asarray(init(y0, r0, g, q)).ravel()

    return SampledController(name="vdc", step=fns["step"], gain_names=layouts["g"].names,
                             state_names=layouts["c"].names, log_names=layouts["log"].names,
                             initial_state=initial_state, Ts=float(Ts),
                             options={"derivatives": derivatives, "design": design or "eha5",
                                      "dead_zone_compensation": bool(dead_zone_compensation),
                                      "friction_velocity": friction_velocity, "composite": bool(composite),
                                      "fit_velocity": fit_velocity, "load_filter": bool(load_filter),
                                      **({"flat_rates": float(flat_rates)} if flat_rates else {}),
                                      **({} if rate_shares else {"rate_shares": False})},
                             aux={"initial_state": init, "required_chain": fns["chain"], "layouts": layouts,
                                  # the estimates of each subsystem (the estimates figure's panels)
                                  "estimate_groups": tuple((s, tuple(f"{p}_hat" for p in ps))
                                                           for s, ps in fns["names"]["subsystem_parameters"])})


def _reference_build(design: str | None) -> dict:
    """The filter-mode build that reports and the starting-gain rule read the design from."""
    return vdc_functions(design, "filter", TS_DEFAULT, True, "desired")


def true_parameter_values(plant: PlantParams, design: str | None = None) -> dict[str, float]:
    """The true values of the design's uncertain parameters for ``plant`` (for reports)."""
    fns = _reference_build(design)
    vals = np.asarray(fns["theta"](plant.as_vector())).ravel()
    return {f"{p[0]}_hat": float(v) for p, v in zip(fns["names"]["parameters"], vals)}


def outside_bounds(gains, plant: PlantParams, design: str | None = None) -> list[tuple[str, float, float, float]]:
    """``(name, true value, a, b)`` of each uncertain parameter whose true value for
    ``plant`` lies outside the projection bounds ``[a_<name>, b_<name>]`` of ``gains`` (a
    :class:`~eha_design.controllers.gains.GainSet` or a name -> value mapping).

    The stability proof takes every true value within its bounds (Definition 1's P-function;
    ``eha-design verify`` lists it as a stated assumption): outside them the estimate is held
    away from the value it should reach. Gains made for one plant (their bounds bracket it,
    :func:`design_gains`) can miss another one's by an order of magnitude."""
    from .gains import GainSet

    values = gains.values if isinstance(gains, GainSet) else gains
    out = []
    for key, v in true_parameter_values(plant, design).items():
        name = key[:-len("_hat")]
        a, b = values.get(f"a_{name}"), values.get(f"b_{name}")
        if a is not None and b is not None and not a <= v <= b:
            out.append((name, v, float(a), float(b)))
    return out


#: The drive's dead zone, which the VDC inverts with its model's values (the proof takes the
#: applied voltage equal to the command: a dead zone "absent or exactly inverted").
DEAD_ZONE_PARAMETERS = ("m_p", "m_n", "b_p", "b_n")


def exact_parameters(design: str | None = None, dead_zone: bool = True) -> tuple[str, ...]:
    """The plant parameters the VDC's laws take as exactly known: each subsystem's ``known``
    list of the design (``eha-design verify`` states it as an assumption) and, when it
    compensates the dead zone, the dead zone's (:data:`DEAD_ZONE_PARAMETERS`)."""
    from ..vdc.design import load_design

    names = [str(sym) for sub in load_design(design).subsystems for sym in sub.known]
    return tuple(dict.fromkeys(names + (list(DEAD_ZONE_PARAMETERS) if dead_zone else [])))


def differs_from_model(model: PlantParams, true: PlantParams, names) -> list[str]:
    """Those of ``names`` whose value in ``true`` differs from the controller's ``model``
    (relatively, beyond rounding): where the laws' exact cancellations no longer cancel."""
    out = []
    for n in names:
        a, b = float(getattr(model, n)), float(getattr(true, n))
        if abs(a - b) > 1e-12 * max(abs(a), abs(b)):
            out.append(n)
    return out


def bounds_listed(items: list[tuple[str, float, float, float]]) -> str:
    """:func:`outside_bounds` ``items`` in words: ``m_e = 8 outside [10, 100], ...``."""
    return ", ".join(f"{n} = {v:.4g} outside [{a:.4g}, {b:.4g}]" for n, v, a, b in items)


def bounds_warning(items: list[tuple[str, float, float, float]], plant_label: str, remedy: str) -> str:
    """One line naming each parameter of :func:`outside_bounds` ``items``, what it means, and
    ``remedy``."""
    return (f"plant {plant_label}: {bounds_listed(items)}: the gains' projection bounds (a_*, b_*) do not bracket "
            "this plant, so its estimates cannot reach the true values and the stability proof's "
            f"premise does not hold ({remedy})")


def balance_noise(plant: PlantParams, sensors, design: str | None = None,
                  fit_velocity: str | None = None, Ts: float = TS_DEFAULT) -> dict[str, float]:
    """``{"nu_<subsystem>": value}``: the RMS noise that the sensor noise and quantisation of
    ``sensors`` (a profile name, file or :class:`~eha_design.controllers.sensors.SensorProfile`)
    put in each subsystem's balance, to first order at ``plant``'s nominal parameters: the
    floor ``nu`` of the composite update's normalisation (:mod:`eha_design.numeric.vdc_step`).

    Two terms: the measured side (``input - known``: ``A_e P_e - F_e`` for the actuator; the
    voltage is the controller's own, so it adds none), and the sampled rate (``m_e dv_e``,
    ``J_m dw_e``, ``L_e di_e``, ``C_h dP_e``), a difference of readings over one sample:
    ``(y_k - y_{k-1}) / Ts`` (``Ts`` the sample period), or along the encoder
    (``fit_velocity = "encoder"``, the default when the profile does not measure ``v_e``) the
    second difference ``(x_k - x_{k-1} - x_{k-4} + x_{k-5}) / (4 Ts^2)``. The other regressors' noise is left
    out: small (``R_e i_e``: 0.07 V against the rate's 4.9 V on li2018) or, for the friction
    near rest, bounded by the forces themselves and weighed down along the encoder.

    On li2018 under ``typical``: the actuator 482 N (the pressure's 0.03 MPa on 7e-3 m^2 and
    the load cell's 10 N: 212 N; the encoder's 1 um step through the second difference, times
    m_e: 433 N), the motor's torque 1.84 N m (J_m times the speed's 0.1 rad/s differenced) and
    its voltage 4.86 V (L_e times the current's 0.2 A and its 0.1 A step differenced).
    Measured on Case 2 (a step from rest, the true plant the nominal one), the gains shipped
    before the flat rates (tests/data/vdc_ringing_79hz.json), seed 0: with the measured side
    alone (0.046 N m, 0 V) the update moved J_m -88 % and R_e -23 % in the 0.1 s at rest
    before the step, and R_e ended +20 % off (1.290 um RMS; seeds 1, 2: 0.559, 0.686 um);
    with the rate's noise too, both within 1 % (0.660, 0.713, 0.682 um)."""
    import casadi as ca

    from ..numeric.vdc_step import sampled_rate_variance
    from ..plant.signals import MEASUREMENT_NAMES
    from .sensors import load_sensors

    prof = load_sensors(sensors)
    if fit_velocity is None:
        fit_velocity = fit_velocity_for(prof)
    fns = _reference_build(design)
    q = plant.as_vector()
    y, u = ca.SX.sym("y", len(MEASUREMENT_NAMES)), ca.SX.sym("u")
    jac = ca.Function("J", [y, u], [ca.jacobian(fns["balance"](y, u, q), y)])
    J = np.asarray(jac(np.zeros(len(MEASUREMENT_NAMES)), 0.0))
    var = np.array([prof.signals[n].variance if prof.signals[n].measured else 0.0 for n in MEASUREMENT_NAMES])
    nu2 = (J**2) @ var
    coef = np.asarray(fns["rate"](np.zeros(len(MEASUREMENT_NAMES)), q, fns["theta"](q))).ravel()
    for k, flow in enumerate(fns["names"]["subsystem_flows"]):
        late = flow == "v_e" and fit_velocity == "encoder"
        nu2[k] += coef[k] ** 2 * sampled_rate_variance(var[MEASUREMENT_NAMES.index("x_e" if late else flow)], Ts, late)
    return {f"nu_{name}": float(np.sqrt(v)) for name, v in zip(fns["names"]["subsystems"], nu2)}


def fit_velocity_for(sensors) -> str:
    """The velocity the composite update fits along under ``sensors``: the encoder's
    differences when the profile does not measure ``v_e`` (the observer's ``v_hat`` misses
    it where the friction's shape lives: :mod:`eha_design.numeric.vdc_step`), else the reading."""
    from .sensors import load_sensors

    return "encoder" if "v_e" in load_sensors(sensors).unmeasured else "reading"


# --- registration: gains, starting gains, the controller registry ---------------------------
#: Decay rates [1/s] of the four local loops used by :func:`design_gains`.
DESIGN_RATES = {"k1": 100.0, "k2": 200.0, "k4": 400.0, "k6": 3000.0}
DESIGN_LAMBDA = 100.0
#: Rate cap of the composite update's least-squares gain in the starting gains [1/s].
COMPOSITE_GAMMA = 3000.0
#: Rate share ``sigma`` of the subsystem written along the load pressure in the starting gains.
PRESSURE_RATE_SHARE = 0.6


def _fits_a_pressure_rate(s: "Subsystem") -> bool:
    """Whether the balance of ``s`` is written along the load pressure (its rate term is the
    pressure's sampled difference)."""
    from ..plant import model

    return s.flow == model.P_e


def design_gains(plant: PlantParams, design: str | None = None):
    """Starting gains for any plant, by a documented rule (not tuned).

    * Stabilizing gains equal to the couplings they cancel, ``k3 = A_e``, ``k5 = V_p``,
      ``k7 = K_m``: then the solved weights are all ``1/A_e`` and the error dynamics'
      coupling is skew-symmetric, the "lossless" choice.
    * Local gains from target decay rates of each subsystem's error,
      ``k1 = m_e r1, k2 = V_e/(4 E_e) r2, k4 = J_m r3, k6 = L_e r4`` with
      ``r = (100, 200, 400, 3000) 1/s`` (:data:`DESIGN_RATES`), slow to fast from the
      load to the armature, the fastest still 3x below the 10 kHz sample rate's
      Nyquist limit; ``lambda = 100 1/s``.
    * Filter bandwidth and adaptation constants: the defaults (design file).
    * The composite update on, ``gamma = COMPOSITE_GAMMA``, for every subsystem but the one
      written along the load pressure (the gain file default, 0, is the seed's gradient law
      alone): scale-free, so one value serves any plant. Measured on Case 5 with ideal
      sensors (filter derivatives, ``tau_ls = 1 s``): gamma = 1000 left K_vis at 96 % and C_h
      at 87 % of the way to its true value after 4 s, 3000 brought every excited estimate
      within 6 %, 10000 no closer (K_vis 108 %). Under ``typical`` sensors (no velocity
      sensor: the load's balance is fitted along the encoder, measured in
      :func:`eha_design.numeric.vdc_step._composite_update`), Case 5 with the cylinder's
      update on as well: 5.07 um against 4.93 um, and C_h -18 % (re-measured 2026-12-18,
      gamma_cylinder 3000, on tests/data/vdc_ringing_79hz.json: 5.061 um against 4.909, C_h -11 %;
      on the shipped gains: 5.099 against 4.786 um, C_h -10.9 %): the pressure's noise,
      differenced, is noise in the C_h column (errors in variables; a profile with the
      pressure's 0.03 MPa noise alone gave -16 %, its 3 kHz low-pass alone +0.7 %), so that
      one stays off.
    * The composite update's noise floors ``nu_<subsystem>`` from the ``typical`` profile
      (:func:`balance_noise`; the tuner takes them from the profile it tunes for).
    * The rate share ``sigma = PRESSURE_RATE_SHARE`` (0.6) for the subsystem written along the
      load pressure, 1 for the others (:func:`eha_design.numeric.vdc_step._required_rate`): its
      law takes 0.6 of its command filter's rate beyond the flat trajectory's, the part that
      feeds back the errors' and the load's rates through ``C_h``. Measured on li2018, typical
      sensors, the gains shipped before it (tuned at 1), ``sigma_cylinder`` 1 / 0.8 / 0.7 / 0.6
      / 0.5 / 0.4: Case 3 13.75 / 12.48 / 12.23 / 12.27 / 12.55 / 13.10 um at 50.5 / 44.9 / 42.1
      / 39.5 / 37.0 / 34.6 A, Case 5 4.885 / 4.814 / 4.798 / 4.797 / 4.812 / 4.840 um, Cases 1
      and 4 within 1 %, Case 2 0.512 / 0.557 / 0.532 / 0.537 / 0.522 / 0.515 um; the other
      subsystems' shares at 0.6 helped no case by as much (``tests/measure_rate_shares.py``).
      Tuned free from every share at 1 (``tune --tune-shares``) the cylinder's went to 0.73
      and the others stayed above 0.97.
    """
    from ..vdc.design import load_design
    from .gains import GainSet

    vals = {
        "lambda": DESIGN_LAMBDA,
        "k1": plant.m_e * DESIGN_RATES["k1"],
        "k2": plant.V_e / (4 * plant.E_e) * DESIGN_RATES["k2"],
        "k3": plant.A_e,
        "k4": plant.J_m * DESIGN_RATES["k4"],
        "k5": plant.V_p,
        "k6": plant.L_e * DESIGN_RATES["k6"],
        "k7": plant.K_m,
        **{f"gamma_{s.name}": 0.0 if _fits_a_pressure_rate(s) else COMPOSITE_GAMMA
           for s in load_design(design).subsystems},
        **balance_noise(plant, "typical", design),
        **{f"sigma_{s.name}": PRESSURE_RATE_SHARE if _fits_a_pressure_rate(s) else 1.0
           for s in load_design(design).subsystems[1:]},
    }
    # The design file's projection bounds and update gains are stated for li2018; for
    # another plant each is scaled by the ratio of that plant's nominal parameter to
    # li2018's (bounds linearly, update gains k ~ theta/rms(s) by the square), so that
    # the bounds still bracket the nominal value.
    from ..plant.params import builtin_plant

    ref = builtin_plant()
    if plant != ref:
        fns = _reference_build(design)
        th_p = np.asarray(fns["theta"](plant.as_vector())).ravel()
        th_r = np.asarray(fns["theta"](ref.as_vector())).ravel()
        for p, tp, tr in zip(load_design(design).parameters, th_p, th_r):
            ratio = tp / tr if tr > 0 and tp > 0 else 1.0
            vals.update({f"a_{p.name}": p.a * ratio, f"b_{p.name}": p.b * ratio,
                         f"k_{p.name}": p.k * ratio**2})
    return GainSet("vdc", vals, {"source": f"eha_design.controllers.vdc.design_gains rule on plant {plant.source}"})


def _register() -> None:
    from .registry import register_controller
    from ._entry import ControllerEntry
    from .gains import GainSpec

    # the names from the stored build of the default design: registering derives nothing
    ref = _reference_build(None)
    info, names = ref["names"], vdc_layouts(ref)["g"].names
    rules = {n: ("real" if n[:2] in ("a_", "b_") else "nonneg" if n.startswith(("gamma_", "nu_")) or n == "omega_fl"
                 else "share" if n.startswith("sigma_") else "pos") for n in names}
    units = {"lambda": "1/s", "k1": "N*s/m", "k2": "m^3/(s*Pa)", "k3": "m^2", "k4": "N*m*s/rad",
             "k5": "m^3/rad", "k6": "V/A", "k7": "V*s/rad", "omega_f": "rad/s", "omega_fl": "rad/s", "omega_p": "rad/s", "tau_ls": "s",
             **{f"gamma_{s}": "1/s" for s in info["subsystems"]},
             **{f"sigma_{s}": "1" for s in info["subsystems"][1:]},
             **{f"nu_{s}": BALANCE_UNITS.get(f, "balance units")
                for s, f in zip(info["subsystems"], info["subsystem_flows"])}}
    # Definition 1's projection bounds need a < b: the design file's rule
    # (eha_design.vdc.design.DesignParameter), held for the gains that carry them.
    below = tuple((p[5], p[6]) for p in info["parameters"])
    defaults = _defaults([p[:5] for p in info["parameters"]], info["subsystems"])
    spec = GainSpec("vdc", names, rules, units, "vdc_default.json", defaults, below,
                    {"derivatives": DERIVATIVE_MODES})
    register_controller(ControllerEntry("vdc", vdc_controller, spec, design_gains,
                                        "adaptive Virtual Decomposition Control (the seed's method)"),
                        replace=True)


_register()

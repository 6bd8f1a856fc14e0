"""The adaptive VDC controller as a sampled CasADi function, generated from the symbolic laws.

Nothing of the control or adaptation laws is typed here: the expressions come from
:func:`eha_design.vdc.design.derive` (regressors, laws, update functions), the P-function
from :mod:`eha_design.vdc.pfunction`, the controller's own model from
:mod:`eha_design.plant.model`, and all of them cross to CasADi through
:func:`eha_design.numeric.bridge.to_casadi`.

The step (see :mod:`eha_design.controllers.base`) runs the subsystems from the load to the
motor voltage, each handing its required value to the next:

    v_er -> P_ed -> w_ed -> i_ed -> u_ed -> dead-zone inverse -> saturation -> u_e

Rates of the required values (``dP_ed``, ``dw_ed``, ``di_ed``), two ways
(``derivatives=``):

* ``"filter"`` (default): a critically damped command filter per required value
  (:mod:`eha_design.vdc.filters`, bandwidth ``omega_f``); its rate is the estimate of the
  derivative, while the *unfiltered* required value sets the local error, because
  filtering the error as well costs orders of magnitude in accuracy. With ``flat_rates``
  (a share ``k``) each filter is also fed ``k`` times the exact rate its required value
  has along the reference's flat trajectory (:func:`_flat_rate`), so that its lag
  delays only what feedback adds to the rate. Of that added part each subsystem's law
  takes the share ``sigma_<subsystem>`` (gains in [0, 1], 1 the filter's rate whole:
  :func:`_required_rate`).
* ``"exact"``: the total time derivative by CasADi AD, along the controller's own
  model with the current estimates (the previous sample's voltage for ``di_e/dt``), the
  reference's next derivative, and the adaptation law for ``d theta_hat/dt``; the load
  force's rate is the backward difference of its measurement.

Adaptation: each estimate follows its P-function (Definition 1) driven by ``s = e_i Y_i``,
except while the voltage is limited or a required value is clamped: then that part
holds (conditional adaptation), since the errors are not the proof's. Beyond the seed,
a composite update (:func:`_composite_update`, gains ``gamma_<subsystem>``, off at 0)
adds a least-squares fit of each subsystem's sampled balance, which holds whatever the
command. The step logs the
estimates, the required values, ``u_ed``, every ``s_*`` and every regressor entry ``Y_*``
(for :mod:`eha_design.analysis.excitation`).

Start-up: the estimates start at the nominal parameters (clipped to their bounds), and
the filter states at the exact required values and rates at ``t = 0``, so the filter
does not have to catch up with a jump it would otherwise see at the first sample.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import lru_cache

import casadi as ca
import numpy as np
import sympy as sp

from ..errors import ControllerError
from ..plant import drive, model
from ..plant.drive import current_limit_voltages
from ..plant.signals import MEASUREMENT_NAMES, REFERENCE_NAMES
from ..plant.params import PARAMETER_NAMES
from ..vdc import pfunction
from ..vdc.design import REFERENCE, Derivation, Subsystem, derive, load_design, parameter_coordinates
from ..vdc.filters import filter_step
from .bridge import casadi_function, to_casadi
from .functions import within_drive
from .layout import Layout


#: The feedback gains of the laws (seed Table I names), the command-filter bandwidth and that
#: of the measured load's part (0: one filter; :func:`_filters_next`).
CORE_GAINS = ("lambda", "k1", "k2", "k3", "k4", "k5", "k6", "k7", "omega_f", "omega_fl")
#: With ``fit_velocity="encoder"`` (no velocity sensor) the composite update fits each balance
#: that involves the piston velocity two samples late, along the encoder's central
#: difference over +-2 samples (:func:`_composite_update`). The readings it keeps for that:
#: the whole measurement at k-2 and k-3, the position at k-4 and k-5.
FIT_HISTORY = tuple([f"{n}_prev2" for n in MEASUREMENT_NAMES] + [f"{n}_prev3" for n in MEASUREMENT_NAMES]
                    + ["x_e_prev4", "x_e_prev5"])


def sampled_rate_variance(var: float, Ts: float, along_encoder: bool) -> float:
    """The variance of a balance's sampled rate (:func:`_composite_update`) for white reading
    noise of variance ``var``: the flow's difference over one sample, ``(y_k - y_{k-1}) / Ts``,
    or along the encoder (``var`` the position's) the difference over one sample of its
    central differences over +-2 samples, ``(x_k - x_{k-1} - x_{k-4} + x_{k-5}) / (4 Ts^2)``."""
    return 4 * var / (4 * Ts**2) ** 2 if along_encoder else 2 * var / Ts**2


#: Floor of the normalisation (the regressors vanish at rest, so does epsilon).
NORM_FLOOR = 1e-30
#: Time constant [s] of the running mean of ||psi||^2 that normalises the update.
POWER_TAU = 1.0
#: Width of the smooth blend between the two branches of the dead-zone inverse [V].
DZ_BLEND = 0.05
#: Required values clamped to a fraction of the plant's limits (flow -> (limit, fraction)),
#: the headroom of :mod:`eha_design.plant.drive`.
LIMITS = {model.i_e: ("i_max", drive.VDC_CURRENT_FRACTION), model.P_e: ("P_max", drive.VDC_PRESSURE_FRACTION)}

def composite_state_names(s: Subsystem) -> tuple[str, ...]:
    """The composite update's states of subsystem ``s``, in their order: the filtered
    prediction regressor (one per parameter), the filtered input, the running power of
    the regressor, and the least-squares gain's upper triangle row by row (:func:`_upper`)."""
    ps = s.parameters
    return tuple(f"{n}_{s.name}" for n in [f"phi_{p.name}" for p in ps] + ["b", "power"]
                 + [f"G_{a.name}_{c.name}" for i, a in enumerate(ps) for c in ps[i:]])


def _upper_pairs(n: int) -> list[tuple[int, int]]:
    return [(i, j) for i in range(n) for j in range(i, n)]


def _upper(G: ca.SX, n: int) -> list:
    """The upper triangle of a symmetric ``G``, row by row."""
    return [G[i, j] for i, j in _upper_pairs(n)]


def _sym_from_upper(v: list, n: int) -> ca.SX:
    """The symmetric matrix whose :func:`_upper` is ``v``."""
    G = ca.SX(n, n)
    for (i, j), x in zip(_upper_pairs(n), v):
        G[i, j] = G[j, i] = x
    return G


def vdc_layouts(der: Derivation) -> dict[str, Layout]:
    """The layouts of the step's state ``"c"``, its ``"log"`` and its gains ``"g"``.

    * ``c``: the estimates ``theta_hat``; the command filters (value and rate of each
      required value but the first, then those of its measured load's part, ``*_fl``:
      :func:`_filters_next`); the previous measurement ``y_prev`` and, per
      subsystem, ``composite_<name>`` (:func:`composite_state_names`), the composite
      update's; ``fit_history``, the readings its late fit keeps (:data:`FIT_HISTORY`); the
      previous load ``F_prev`` and voltage ``u_prev``.
    * ``log``: the estimates, the required values, ``u_ed``, every ``s_*``, every
      regressor entry ``Y_*``, the prediction errors ``eps_<subsystem>``.
    * ``g``: ``core`` (:data:`CORE_GAINS`), ``adaptation`` (``k_, c_, a_, b_`` of every
      uncertain parameter), ``composite`` (``omega_p``, ``tau_ls``, ``gamma_<subsystem>``,
      ``nu_<subsystem>``), ``rate_shares`` (``sigma_<subsystem>`` of each subsystem but the
      first: :func:`_required_rate`).
    """
    d = der.design
    ps, levels = d.parameters, d.subsystems[1:]  # levels: the required values with a rate
    hats = [f"{p.name}_hat" for p in ps]
    c = Layout([("theta_hat", hats),
                ("filters", [n for s in levels for n in (f"{s.required}_f", f"d{s.required}_f")]
                 + [n for s in levels for n in (f"{s.required}_fl", f"d{s.required}_fl")]),
                ("y_prev", [f"{n}_prev" for n in model.STATE_NAMES]),
                *[(f"composite_{s.name}", composite_state_names(s)) for s in d.subsystems],
                ("fit_history", FIT_HISTORY), ("F_prev", ["F_prev"]), ("u_prev", ["u_prev"])])
    log = Layout([("theta_hat", hats), ("required", [str(s.required) for s in levels]),
                  ("u_ed", [str(d.command)]), ("s", [f"s_{p.name}" for p in ps]),
                  ("Y", [f"Y_{p.name}" for p in ps]), ("eps", [f"eps_{s.name}" for s in d.subsystems])])
    g = Layout([("core", CORE_GAINS),
                ("adaptation", [f"{x}_{p.name}" for p in ps for x in "kcab"]),
                ("composite", ["omega_p", "tau_ls", *(f"gamma_{s.name}" for s in d.subsystems),
                               *(f"nu_{s.name}" for s in d.subsystems)]),
                ("rate_shares", [f"sigma_{s.name}" for s in levels])])
    return {"c": c, "log": log, "g": g}


def _stack(layout: Layout, parts: dict[str, list]) -> ca.SX:
    """The vector of ``layout`` from each block's entries (scalars or vectors), checked
    against the block's size so that no block can shift the ones after it."""
    out = []
    for block, elems in layout.blocks:
        n = sum(int(ca.SX(v).numel()) for v in parts[block])
        if n != len(elems):
            raise ControllerError(f"layout block {block!r}: {n} entries, expected {len(elems)}")
        out += parts[block]
    return ca.vertcat(*out)


def dead_zone_inverse(u_d: sp.Expr) -> sp.Expr:
    """A smooth right inverse of the model's dead zone: ``DZ(inverse(u_d)) ~ u_d``.

    The branch inverses of :func:`eha_design.plant.model.dead_zone_branch_inverses` are blended
    by ``tanh(u_d / DZ_BLEND)`` so the command has no jump at ``u_d = 0``.
    """
    inv_p, inv_n = model.dead_zone_branch_inverses(u_d)
    sigma = (1 + sp.tanh(u_d / DZ_BLEND)) / 2
    return sigma * inv_p + (1 - sigma) * inv_n


class _Builder:
    """One build's options and symbol table: the step's CasADi inputs ``c, y, r, g, q``
    (laid out by :func:`vdc_layouts`) and the map from the derivation's symbols to them."""

    def __init__(self, der: Derivation, mode: str, Ts: float, dead_zone_comp: bool, friction_velocity: str,
                 composite: bool, fit_velocity: str = "reading", load_filter: bool = True,
                 flat_rates: float = 0.0, rate_shares: bool = True):
        self.der, self.mode, self.Ts, self.dzc = der, mode, Ts, dead_zone_comp
        self.with_rate_shares = rate_shares
        self.fv, self.with_composite, self.fit_velocity = friction_velocity, composite, fit_velocity
        self.with_load_filter, self.flat_rates = load_filter, flat_rates
        self.flat_states: ca.SX | None = None  # the reference's flat trajectory, formed once (_flat_rate)
        # (placeholder, flat rate) of each law's share of its flat rate (_required_rate), held
        # fixed in the later levels' rates and replaced once all are formed (_resolve_flat_used)
        self.flat_used: list[tuple[ca.SX, ca.SX]] = []
        self.params = der.design.parameters
        self.layouts = vdc_layouts(der)
        lc = self.layouts["c"]
        self.c = ca.SX.sym("c", lc.size)
        self.y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
        self.r = ca.SX.sym("r", len(REFERENCE_NAMES))
        self.g = ca.SX.sym("g", self.layouts["g"].size)
        self.q = ca.SX.sym("q", len(PARAMETER_NAMES))
        self.theta_hat = self.c[lc.slice("theta_hat")]
        self.u_prev = self.c[lc.index("u_prev")]
        self.F_prev = self.c[lc.index("F_prev")]
        # The load's rate enters the exact rates as a placeholder, replaced at the end by
        # the backward difference of the measured load: differentiating through that
        # difference again would turn it into a (noisy) second difference.
        self.dF = ca.SX.sym("dF_e")
        self.table = self._symbol_table()

    def _symbol_table(self) -> dict[sp.Symbol, ca.SX]:
        t: dict[sp.Symbol, ca.SX] = {}
        for k, s in enumerate(model.STATE):
            t[s] = self.y[k]
        t[model.F_e] = self.y[5]
        for k, s in enumerate(REFERENCE):
            t[s] = self.r[k]
        for k, n in enumerate(PARAMETER_NAMES):
            t[model.P[n]] = self.q[k]
        for k, p in enumerate(self.params):
            t[p.hat] = self.theta_hat[k]
        for s in self.der.design.gains:
            t[s] = self.G(s.name)
        return t

    def G(self, name: str) -> ca.SX:
        """The gain ``name``."""
        return self.g[self.layouts["g"].index(name)]

    def C(self, name: str) -> ca.SX:
        """The state entry ``name``."""
        return self.c[self.layouts["c"].index(name)]

    def T(self, expr: sp.Expr) -> ca.SX:
        return to_casadi([self.compensation_form(expr)], self.table)[0]

    def compensation_form(self, expr: sp.Expr) -> sp.Expr:
        """Evaluate the nonlinear (friction) functions of the velocity at the desired velocity
        ``dx_ed`` instead of the measured ``v_e`` when ``friction_velocity="desired"``."""
        if self.fv == "measured":
            return expr
        return expr.replace(lambda e: isinstance(e, (sp.tanh, sp.exp, sp.Abs)) and e.has(model.v_e),
                            lambda e: e.subs(model.v_e, REFERENCE[1]))

    def composite_states(self, s: Subsystem) -> list:
        lc = self.layouts["c"]
        sl = lc.slice(f"composite_{s.name}")
        return [self.c[k] for k in range(sl.start, sl.stop)]


def _composite_update(b: _Builder) -> tuple[list, list[list], list]:
    """The prediction-error part of the update (composite adaptation), per parameter.

    Each subsystem's balance along the measured flow, ``Y_p theta + known_p = input``
    (:attr:`eha_design.vdc.design.SubsystemLaw.prediction`), is integrated over the last
    sample period: the flow's rate as ``(flow_k - flow_{k-1}) / Ts``, the other terms
    by the trapezoid rule, the voltage and the load as held (zero-order hold), so the
    identity holds to O(Ts^2) with no differentiation of a measurement. Both sides
    pass the same low-pass (bandwidth ``omega_p``), which keeps the identity exact;
    the prediction error ``eps = phi theta_hat - b`` then vanishes at the true
    parameters whatever the tracking error. Returns the steps in the units of the
    P-function's ``s`` (divided by ``Ts k``), the next composite states per subsystem, and
    ``eps`` per subsystem (:func:`_composite_subsystem`: the least-squares step).

    Without a velocity sensor (``fit_velocity="encoder"``) a balance that involves ``v_e``
    is fitted over the interval [k-3, k-2] instead, with ``v_e`` at its ends from the
    encoder's central differences ``(x_{k-j+2} - x_{k-j-2}) / (4 Ts)``, and the load's (the
    actuator's) rows weighed by ``|v| / sqrt(v^2 + alpha^2)``. Why: the causal observer's
    ``v_hat`` misses the velocity by a few mm/s where the friction's shape lives (``beta``
    = 1 mm/s, ``alpha`` = 10 mm/s on li2018), so the fit learns its error. Measured on
    Case 5, typical sensors, ``gamma_actuator`` = 3000, ``nu`` from the profile: along
    ``v_hat``, m_e -47 %, F_c +14 %, F_sc +18 %, K_vis -61 %, 5.06 um RMS; along the late
    encoder difference, m_e +3.5 %, F_c +1.1 %, F_sc -2.1 %, K_vis -3.1 %, 4.93 um (offline
    least squares on one run's readings, without the weight: F_sc +107 %).
    """
    d = b.der.design
    if not b.with_composite:  # the same state layout, carried unchanged
        return ([ca.SX(0)] * len(b.params), [b.composite_states(s) for s in d.subsystems],
                [ca.SX(0)] * len(d.subsystems))
    yp = b.c[b.layouts["c"].slice("y_prev")]
    common: dict = {model.P[n]: b.q[k] for k, n in enumerate(PARAMETER_NAMES)}
    u_applied = to_casadi([model.applied_voltage(model.u_e)], {**common, model.u_e: b.u_prev})[0]
    common.update({model.u_e: u_applied, model.F_e: b.F_prev})
    now = {s: b.y[k] for k, s in enumerate(model.STATE)}
    prev = {s: yp[k] for k, s in enumerate(model.STATE)}
    # Late (two samples): the readings at k-2 and k-3, the piston velocity there from the
    # encoder's central differences over +-2 samples, the load held over the interval.
    h = b.c[b.layouts["c"].slice("fit_history")]
    n_y, ix, iF = len(MEASUREMENT_NAMES), MEASUREMENT_NAMES.index("x_e"), MEASUREMENT_NAMES.index("F_e")
    y2, y3, x4, x5 = h[:n_y], h[n_y:2 * n_y], h[2 * n_y], h[2 * n_y + 1]
    v2 = (b.y[ix] - x4) / (4 * b.Ts)
    v3 = (yp[ix] - x5) / (4 * b.Ts)
    late_now = {s: (v2 if s == model.v_e else y2[k]) for k, s in enumerate(model.STATE)}
    late_prev = {s: (v3 if s == model.v_e else y3[k]) for k, s in enumerate(model.STATE)}
    alpha = ca.exp(-b.G("omega_p") * b.Ts)
    s_comp, p_next, eps_all = [], [], []
    for s, law in zip(d.subsystems, b.der.laws):
        j = model.STATE.index(s.flow)
        exprs = list(law.prediction.Y) + [s.input - law.prediction.known]
        if b.fit_velocity == "encoder" and (any(e.has(model.v_e) for e in exprs) or s.flow == model.v_e):
            if any(e.has(model.u_e) for e in exprs):
                raise ControllerError(f"subsystem {s.name}: a balance in both v_e and u_e cannot be fitted late")
            dflow = (late_now[s.flow] - late_prev[s.flow]) / b.Ts
            held = {**common, model.F_e: y3[iF]}
            a_now = to_casadi(exprs, {**held, **late_now, s.d_flow: dflow})
            a_prev = to_casadi(exprs, {**held, **late_prev, s.d_flow: dflow})
            if s.flow == model.v_e:
                # The friction's shape lives at |v| ~ beta..alpha: where the velocity estimate's
                # error (the encoder's step over 4 samples is 2.5 mm/s) is as large as the
                # velocity, the rows are weighed down, below the nominal Stribeck velocity.
                v_mid = (v2 + v3) / 2
                a_str = b.q[PARAMETER_NAMES.index("alpha")]
                sw = ca.fabs(v_mid) / ca.sqrt(v_mid**2 + a_str**2)
                a_now, a_prev = [v * sw for v in a_now], [v * sw for v in a_prev]
        else:
            dflow = (b.y[j] - yp[j]) / b.Ts
            a_now = to_casadi(exprs, {**common, **now, s.d_flow: dflow})
            a_prev = to_casadi(exprs, {**common, **prev, s.d_flow: dflow})
        steps, nxt, eps = _composite_subsystem(b, s, a_now, a_prev, alpha)
        s_comp += steps
        p_next.append(nxt)
        eps_all.append(eps)
    return s_comp, p_next, eps_all


def _composite_subsystem(b: _Builder, s: Subsystem, a_now: list, a_prev: list, alpha: ca.SX) -> tuple[list, list, ca.SX]:
    """One subsystem's filtered balance and least-squares step: ``(steps, next states, eps)``.

    In coordinates relative to each parameter's scale (its nominal value),
    ``psi = phi * scale``, and normalised by the regressor's running power, a
    least-squares step with forgetting time ``tau_ls`` drives ``eps`` to zero along every
    excited direction, whatever the units of the subsystem; ``gamma`` caps the gain (and
    0 switches the update off).
    """
    state = b.composite_states(s)
    n = len(s.parameters)
    filt = [alpha * state[m] + (1 - alpha) * (a_now[m] + a_prev[m]) / 2 for m in range(n + 1)]
    phi, b_ = filt[:n], filt[n]
    power = state[n + 1]
    th = [b.theta_hat[b.params.index(p)] for p in s.parameters]
    eps = sum((f * h for f, h in zip(phi, th)), ca.SX(0)) - b_
    scale = []
    for p in s.parameters:
        nom = ca.fabs(b.T(p.theta))
        half_range = (b.G(f"b_{p.name}") - b.G(f"a_{p.name}")) / 2
        scale.append(ca.if_else(nom > 0, nom, half_range))
    psi = [f * sc for f, sc in zip(phi, scale)]
    psi2 = sum((v * v for v in psi), ca.SX(0))
    # Normalised by the running mean of ||psi||^2 (plus the instant value, which
    # bounds the step per sample): every sample weighs alike, so the estimates go
    # to the least-squares fit of the balance; normalising by the instant value
    # alone would weigh the near-rest samples most, where the friction's steep
    # tanh makes the sampled balance least exact.
    a_pow = float(np.exp(-b.Ts / POWER_TAU))
    power_next = a_pow * power + (1 - a_pow) * psi2
    # ... and never below nu^2, the balance's own sensor noise (gain nu_<subsystem>, in the
    # balance's units): at rest and at the start (the running power starts at 0) the
    # normalised step would otherwise scale noise by 1/|psi|. Measured on Case 5, velocity
    # measured exactly, the rest typical, gamma_actuator = 3000: nu_actuator = 0 threw m_e to
    # 737 kg at 0.5 s (true 39) and left it at 83 at 4 s; nu_actuator = 100 N: 38.5 at 4 s.
    m2 = power_next + psi2 + b.G(f"nu_{s.name}") ** 2 + NORM_FLOOR
    psi_v = ca.vertcat(*psi)
    # Least squares with exponential forgetting (information R_k = mu R_{k-1} +
    # Ts psi psi^T, gain Gamma = R^-1 by Sherman-Morrison): along every excited
    # direction the error decays at 1/tau_ls, however correlated the columns (a
    # gradient law crawls along the weak ones: friction F_c vs K_vis). The gain's
    # trace is capped at n gamma, so an unexcited direction (B_e vs K_vis) cannot
    # wind it up; gamma = 0 keeps it at zero: the seed's law alone.
    Gm = _sym_from_upper(state[n + 2:], n)
    mu = ca.exp(-b.Ts / b.G("tau_ls"))
    # (with the normalised regressor psi / m, m^2 = the running power + ||psi||^2)
    Gp = ca.mtimes(Gm, psi_v)
    G_next = (Gm - b.Ts * ca.mtimes(Gp, Gp.T) / (mu * m2 + b.Ts * ca.dot(psi_v, Gp))) / mu
    gamma = b.G(f"gamma_{s.name}")
    # (fmax: with gamma = 0 the gain is 0 and no 0/0 arises, even in a branch not taken)
    G_next = G_next * ca.fmin(1, n * gamma / ca.fmax(ca.trace(G_next), NORM_FLOOR))
    dvartheta = -b.Ts * ca.mtimes(G_next, psi_v) * eps / m2
    steps = [dvartheta[k] * sc / (b.Ts * b.G(f"k_{p.name}")) for k, (p, sc) in enumerate(zip(s.parameters, scale))]
    return steps, filt + [power_next] + _upper(G_next, n), eps


def _model_rates(b: _Builder) -> tuple[ca.SX, ca.SX]:
    """The rates of the measurement and the reference the exact rates differentiate along.

    The controller's own model of the plant: the current estimates where the design
    has a parameter (E_e from C_h = V_e/(4 E_e), F_s from F_sc + F_c, ...), nominal
    values elsewhere, the last applied voltage. Along the nominal model instead, the
    rates contradict the laws (which use the estimates) once the estimates have
    converged: measured on Case 5 with the composite update, RMS 67 um instead of 16.
    """
    d = b.der.design
    t_model = dict(b.table)
    t_model[model.u_e] = b.u_prev
    coords = parameter_coordinates(d.parameters, f"{d.source}: the controller's model")
    estimated = [e.subs(coords).subs({p.true: p.hat for p in d.parameters})
                 for e in model.state_derivative(model.u_e)]
    xdot = ca.vertcat(*to_casadi(estimated, t_model))
    return ca.vertcat(xdot, b.dF), ca.vertcat(b.r[1:], 0)


@dataclass
class _Laws:
    """The laws of every subsystem, from the load to the motor voltage."""
    required: list = field(default_factory=list)  # the required values handed down (clamped)
    load_parts: list = field(default_factory=list)  # their parts in the measured load (_filters_next)
    rates_exact: list = field(default_factory=list)  # their total time derivatives
    clamped: list = field(default_factory=list)  # the drive-limit clamps, active or not
    updates: list = field(default_factory=list)  # s of each estimate (the seed's laws)
    regressors: list = field(default_factory=list)  # Y_i entries (eha_design.analysis.excitation)
    theta_next: list = field(default_factory=list)  # the estimates' next values ...
    theta_held: list = field(default_factory=list)  # ... and while the loop is limited
    theta_rate: list = field(default_factory=list)  # their rates (for the exact rates)
    rates_flat: list = field(default_factory=list)  # the exact rates along the flat trajectory (_flat_rate)


class _PStep:
    """The P-function's rate and sampled step (Definition 1), once, in placeholder symbols."""

    def __init__(self, Ts: float):
        self.P = sp.Symbol("P_", real=True)
        self.s, *self.constants = sp.symbols("s_ k_ a_ b_ c_")
        self.rate = pfunction.rate(self.P, self.s, *self.constants)
        self.step = pfunction.discrete_step(self.P, self.s, *self.constants, sp.Float(Ts))


def _subsystem_laws(b: _Builder, s_comp: list, ydot: ca.SX, rdot: ca.SX) -> _Laws:
    """The subsystems from the load down, each handing its required value to the next;
    each required value and its rate enter the symbol table as they are formed."""
    d, der, t = b.der.design, b.der, b.table
    t[d.required_velocity] = b.T(der.definitions[d.required_velocity])
    t[d.subsystems[0].d_required] = b.T(der.definitions[d.subsystems[0].d_required])
    pf = _PStep(b.Ts)
    out = _Laws()
    k_th = 0
    for level, (s, law) in enumerate(zip(d.subsystems, der.laws)):
        if level > 0:
            t[s.d_required] = _required_rate(b, s, k_th, out, ydot, rdot)
        for p, upd, y_k in zip(s.parameters, law.update, law.regressor.Y):
            _adapt(b, pf, k_th, p, upd, y_k, s_comp[k_th], out)
            k_th += 1
        nxt = b.T(law.next_required)
        nxt_flow = d.subsystems[level + 1].flow if level + 1 < len(d.subsystems) else None
        if nxt_flow in LIMITS:
            nxt = _clamp(b, nxt, nxt_flow, out)
        t[s.next_required] = nxt
        if level < len(d.subsystems) - 1:
            out.required.append(nxt)
            out.load_parts.append(ca.jacobian(nxt, b.y[5]) * b.y[5])
    return out


def _required_rate(b: _Builder, s: Subsystem, k_th: int, out: _Laws, ydot: ca.SX, rdot: ca.SX) -> ca.SX:
    """The rate of ``s``'s required value: the exact one (along the model, the reference
    and the adaptation so far) is always formed, for the chain; the filter's in filter mode."""
    r_i = b.table[s.required]
    th = b.theta_hat[:k_th]
    moving = [(b.y, ydot), (b.r, rdot)] + ([(th, ca.vertcat(*out.theta_rate))] if k_th else [])
    if b.mode == "exact":
        # One forward sweep along all that moves (measurement, reference, estimates so far):
        # a sweep per argument repeats the partials of the shared terms (exact-mode step
        # 6 197 -> 4 827 instructions; the same rates to ~1e-13 of their range, measured on
        # recorded runs: only the order of the sums differs).
        # Where the rest goes: the estimates' rate holds the composite step, which the later
        # levels' rates differentiate through the current reading; held fixed there, the step
        # (built alone, ideal sensors) is 2 903 instructions, not 4 928, but the values move
        # (starting gains, Case 3, ideal: 14.86 -> 17.66 um), so it is differentiated.
        dr = ca.jtimes(r_i, ca.vertcat(*[a for a, _ in moving]), ca.vertcat(*[v for _, v in moving]))
    else:
        # Filter mode evaluates these rates once, for the filters' start (the initial
        # state): a sweep per argument, as the shipped filter-mode gains were tuned with.
        # The tuner follows the last bits of its start (measured: the fused sweep moved the
        # re-tuned k6 by 38 % and left Case 5 chattering), so this keeps their recorded
        # command reproducing them.
        dr = sum((ca.jtimes(r_i, a, v) for a, v in moving[1:]), ca.jtimes(r_i, *moving[0]))
    out.rates_exact.append(dr)
    if b.mode == "exact":
        return dr
    if b.flat_rates:
        out.rates_flat.append(_flat_rate(b, r_i, moving))
    rate = b.C(f"d{s.required}_f")
    if b.with_load_filter:
        rate = ca.if_else(b.G("omega_fl") > 0, rate + b.C(f"d{s.required}_fl"), rate)
    # The filter's rate is the flat trajectory's (k D, noise-free) plus the filtered rate of
    # what feedback and the load add to the required value, which lags it by ~2/omega_f. The
    # law takes a share sigma of that second part: sigma = 1 (the default) the filter's rate
    # whole, the same value to the bit (1*x + 0*y = x). Why a share: the inertia times that
    # lagging rate (C_h dP_ed/dt in the cylinder's law) feeds back the rate of the errors
    # and of the load; the gains shipped before the shares at sigma_cylinder 0.6, not re-tuned,
    # typical sensors: Case 3 12.27 um at 39.5 A RMS against 13.75 um at 50.5 A, Case 5 4.797
    # against 4.885 um (tests/measure_rate_shares.py).
    if not b.with_rate_shares:  # (rate_shares=False: the graph of before the shares)
        return rate
    sigma = b.G(f"sigma_{s.name}")
    if not b.flat_rates:
        return sigma * rate
    # The flat rate enters the law as a placeholder, which the later levels' rates hold fixed
    # as they hold the filter's state: differentiated through, it would bring the chain's
    # second derivatives (measured on the shipped step: 3 430 instructions held, 5 999 not).
    held = ca.SX.sym(f"flat_rate_{s.name}")
    b.flat_used.append((held, b.flat_rates * out.rates_flat[-1]))
    return sigma * rate + (1 - sigma) * held


def _flat_rate(b: _Builder, r_i: ca.SX, moving: list) -> ca.SX:
    """The exact rate of the required value ``r_i`` with the plant on the reference's flat
    trajectory (:func:`eha_design.plant.model.flat_inverse` of the nominal model, the load as
    measured and its rate 0): what the rate is when the piston tracks, free of the sensors'
    noise. Fed to the command filter (``flat_rates``), it takes the filter's lag off that
    part: a critically damped filter's rate lags a ramping rate by ``2/omega_f``, and the
    piston then lags the move (Case 2, the gains shipped before them,
    ``tests/data/vdc_ringing_79hz.json``, ideal sensors: the error over the acceleration
    1.23 um at ``omega_f`` 649 rad/s, 0.63 at 1300, 0.34 at 2600; under ``typical`` sensors a
    wider filter chatters)."""

    if b.flat_states is None:
        states, u_d = model.flat_inverse(tuple(REFERENCE), model.F_e)
        ff = casadi_function("vdc_flat_trajectory", [("r", REFERENCE), ("F_e", [model.F_e]), ("p", model.PARAMS)],
                             [("x_d", list(states)), ("u_d", [u_d])])
        b.flat_states = ca.vertcat(*ff(b.r, b.y[5], b.q))
    full = ca.jtimes(r_i, ca.vertcat(*[a for a, _ in moving]), ca.vertcat(*[v for _, v in moving]))
    return ca.substitute(full, ca.vertcat(b.y[:5], b.u_prev, b.dF), ca.vertcat(b.flat_states, 0))


def _adapt(b: _Builder, pf: _PStep, k: int, p, upd: sp.Expr, y_k: sp.Expr, s_comp: ca.SX, out: _Laws) -> None:
    """The adaptation of estimate ``k`` (Definition 1), driven by the seed's ``s`` plus the
    composite step."""
    s_sx = b.T(upd)
    out.updates.append(s_sx)
    out.regressors.append(b.T(y_k))
    vals = {pf.P: b.theta_hat[k], **{sym: b.G(f"{x}_{p.name}") for x, sym in zip("kabc", pf.constants)}}
    s_all = s_sx + s_comp
    out.theta_rate.append(to_casadi([pf.rate], {**vals, pf.s: s_all})[0])
    out.theta_next.append(to_casadi([pf.step], {**vals, pf.s: s_all})[0])
    # While the loop is limited only the prediction part (valid whatever the
    # command) adapts; with gamma = 0 the estimate holds.
    out.theta_held.append(to_casadi([pf.step], {**vals, pf.s: s_comp})[0])


def _clamp(b: _Builder, nxt: ca.SX, flow: sp.Symbol, out: _Laws) -> ca.SX:
    """The drive's limits: a required current (pressure) beyond a fraction of i_max
    (P_max) is clamped, as a real drive does; while a clamp is active the proof's
    assumption of an exact required value does not hold."""
    lim_name, frac = LIMITS[flow]
    lim = frac * b.q[PARAMETER_NAMES.index(lim_name)]
    out.clamped.append(ca.fabs(nxt) > lim)
    return ca.fmin(ca.fmax(nxt, -lim), lim)


def _voltage(b: _Builder) -> tuple[ca.SX, ca.SX, ca.SX]:
    """``(u_ed, the dead-zone compensated command, the applied voltage)``: the latter
    within ``u_max`` and the current limit."""
    u_ed = b.table[b.der.design.command]
    u_cmd = b.T(dead_zone_inverse(b.der.design.command)) if b.dzc else u_ed
    u_max = b.q[PARAMETER_NAMES.index("u_max")]
    u_lo, u_hi = (b.T(e) for e in current_limit_voltages(b.Ts))
    return u_ed, u_cmd, within_drive(u_cmd, u_lo, u_hi, u_max)


def _filters_next(b: _Builder, laws: "_Laws") -> list:
    """The command filters' next states, driven by the unfiltered required values.

    With ``omega_fl > 0`` each required value's part in the measured load (``F_e`` times
    its derivative in ``F_e``) has its own filter, of bandwidth ``omega_fl``, and the rest
    the ``omega_f`` one; the rate handed down is the sum of their rates. The required value
    itself keeps the whole load at once: only its rate is band-limited. Why: the chain of
    rates down to the required current differentiates the load twice, so above the loop's
    bandwidth it asks for a current growing with the square of the frequency. Measured on
    Case 3 (the gains shipped before the flat rates, ``tests/data/vdc_ringing_79hz.json``,
    typical), the controller's load reading replaced by the load low-passed at 60 Hz without
    lag (not causal): 10.83 um at 38.1 A RMS against 13.70 um at
    62.5 A; a causal low-pass of the reading itself, lag included, was worse on both (at 200 Hz:
    15.89 um, 61.7 A). ``omega_fl = 0`` (the default): one filter, as before.

    Built without the load filter (``load_filter=False``: the tuner's loop while ``omega_fl``
    is held at 0) the load's filters are carried unchanged and the one filter is the graph
    of before the load filter existed, operation for operation. The same values as with it
    at ``omega_fl = 0``, but not the same derivatives to the last bit (the reverse sweep sums
    in another order), and the tuner follows the last bits: measured, the shipped VDC's
    recorded command gave lambda 110.4 instead of its 125.5 through the split graph."""
    if b.mode == "exact":
        # Exact derivatives read no filter (_required_rate): the filters' states are held,
        # not stepped. The same command to the bit, in fewer instructions (the exact-mode
        # step with typical sensors 5 278 -> 5 014).
        return [b.c[b.layouts["c"].slice("filters")]]
    levels = b.der.design.subsystems[1:]
    flat = laws.rates_flat or [0] * len(levels)
    xs, dxs = sp.symbols("xs dxs", real=True)
    rs, ws = sp.symbols("rs ws", real=True)
    nx, ndx = filter_step(xs, dxs, rs, ws, sp.Float(b.Ts))
    on = b.G("omega_fl") > 0
    main, load = [], []
    for s, r_i, l_i, d_i in zip(levels, laws.required, laws.load_parts, flat):
        x_l, dx_l = b.C(f"{s.required}_fl"), b.C(f"d{s.required}_fl")
        if b.with_load_filter:
            load += to_casadi([nx, ndx], {xs: x_l, dxs: dx_l, rs: ca.if_else(on, l_i, 0),
                                          ws: ca.if_else(on, b.G("omega_fl"), b.G("omega_f"))})
            r_i = ca.if_else(on, r_i - l_i, r_i)
        else:
            load += [x_l, dx_l]
        if b.flat_rates:
            # xi'' = w^2 (r - xi) + 2 w (k D - xi'): the filter's input led by 2 k D / w
            r_i = r_i + (2 * b.flat_rates / b.G("omega_f")) * d_i
        main += to_casadi([nx, ndx], {xs: b.C(f"{s.required}_f"), dxs: b.C(f"d{s.required}_f"),
                                      rs: r_i, ws: b.G("omega_f")})
    return main + load


def _build(b: _Builder) -> tuple[ca.Function, ca.Function, ca.Function]:
    """``vdc_step(c, y, r, g, q) -> (u, c_next, log)`` and ``vdc_required(c, y, r, g, q) ->
    (required, rates)``."""
    d = b.der.design
    s_comp, p_next, eps_log = _composite_update(b)
    ydot, rdot = _model_rates(b)
    laws = _subsystem_laws(b, s_comp, ydot, rdot)
    u_ed, u_cmd, u_out = _voltage(b)
    # Conditional adaptation: while the voltage saturates or a required value is
    # clamped, the errors e_i are not those of the proof (the required values are not
    # applied) and integrating them winds the estimates away from the plant; only the
    # composite part adapts then (the P-function's bounds are unaffected).
    limited = ca.logic_or(ca.fabs(u_out - u_cmd) > 0, _any(laws.clamped))
    theta_next = [ca.if_else(limited, th, tn) for th, tn in zip(laws.theta_held, laws.theta_next)]
    f_next = _filters_next(b, laws)
    c_next = _stack(b.layouts["c"], {
        "theta_hat": theta_next, "filters": f_next, "y_prev": [b.y[:5]],
        **{f"composite_{s.name}": p for s, p in zip(d.subsystems, p_next)}, "fit_history": _history_next(b),
        "F_prev": [b.y[5]], "u_prev": [u_out]})
    log = _stack(b.layouts["log"], {"theta_hat": [b.theta_hat], "required": laws.required, "u_ed": [u_ed],
                                    "s": laws.updates, "Y": laws.regressors, "eps": eps_log})
    dF_est = (b.y[5] - b.F_prev) / b.Ts
    held, flat = _resolve_flat_used(b)
    u_out, c_next, log = (ca.substitute(ca.substitute(v, held, flat), b.dF, dF_est) for v in (u_out, c_next, log))
    req_v, rates_v = (ca.substitute(ca.substitute(ca.vertcat(*v), held, flat), b.dF, dF_est)
                      for v in (laws.required, laws.rates_exact))
    # Common subexpressions merged (the laws and the exact rates repeat the same model
    # terms): the same operations on the same operands, so the same numbers, in fewer
    # instructions (exact mode: 10 539 -> 6 197; filter mode: 2 310 -> 2 118). The exact
    # rates' single forward sweep (_required_rate) then took exact mode to 4 827.
    step = ca.Function("vdc_step", [b.c, b.y, b.r, b.g, b.q], ca.cse([u_out, c_next, log]),
                       ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])
    chain = ca.Function("vdc_required", [b.c, b.y, b.r, b.g, b.q], [req_v, rates_v],
                        ["c", "y", "r", "g", "q"], ["required", "rates"])
    # (for the initial state: the load's part starts in its own filter)
    load_parts = ca.Function("vdc_load_parts", [b.c, b.y, b.r, b.g, b.q],
                             [ca.substitute(ca.substitute(ca.vertcat(*laws.load_parts), held, flat), b.dF, dF_est)])
    return step, chain, load_parts


def _resolve_flat_used(b: _Builder) -> tuple[ca.SX, ca.SX]:
    """The placeholders of :attr:`_Builder.flat_used` and their flat rates, each written without
    the placeholders of the levels above it (a level's flat rate holds those fixed)."""
    held, flat = [], []
    for sym, expr in b.flat_used:
        flat.append(ca.substitute(expr, ca.vertcat(*held), ca.vertcat(*flat)) if held else expr)
        held.append(sym)
    return ca.vertcat(*held), ca.vertcat(*flat)


def _history_next(b: _Builder) -> list:
    """The readings kept for the late fit, one sample on: k-1 becomes k-2, and so on."""
    h = b.c[b.layouts["c"].slice("fit_history")]
    n_y, ix = len(MEASUREMENT_NAMES), MEASUREMENT_NAMES.index("x_e")
    y1 = ca.vertcat(b.c[b.layouts["c"].slice("y_prev")], b.F_prev)  # the measurement at k-1
    return [y1, h[:n_y], h[n_y + ix], h[2 * n_y]]


def _any(flags: list) -> ca.SX:
    out = ca.SX(0)
    for f in flags:
        out = ca.logic_or(out, f)
    return out


@lru_cache(maxsize=None)
def build_vdc_step(design_spec: str | None, mode: str, Ts: float, dead_zone_comp: bool, friction_velocity: str,
           composite: bool = True, fit_velocity: str = "reading", load_filter: bool = True,
           flat_rates: float = 0.0, rate_shares: bool = True):
    der = derive(load_design(design_spec))
    if der.design.control_input != model.u_e:
        raise ControllerError(f"design {der.design.name!r}: the VDC controller drives the motor voltage; "
                              f"its control input is {der.design.control_input}")
    b = _Builder(der, mode, Ts, dead_zone_comp, friction_velocity, composite, fit_velocity, load_filter, flat_rates,
                 rate_shares)
    step, chain, load_parts = _build(b)
    theta_fun = casadi_function("vdc_theta_nominal", [("q", model.PARAMS)],
                                [("theta", [p.theta for p in der.design.parameters])])
    init = _initial_state_function(b, chain, load_parts, theta_fun)
    return der, b, step, chain, theta_fun, init


def _initial_state_function(b: _Builder, chain: ca.Function, load_parts: ca.Function,
                            theta_fun: ca.Function) -> ca.Function:
    """``vdc_initial_state(y0, r0, g, q) -> c0``.

    The estimates start at the nominal parameters clipped to their bounds; the filters
    at the exact required values and rates at ``t = 0`` (evaluated with those estimates,
    zero filter states and no previous voltage).
    """
    lc, lg = b.layouts["c"], b.layouts["g"]
    y0, r0 = ca.SX.sym("y0", b.y.numel()), ca.SX.sym("r0", b.r.numel())
    g, q = ca.SX.sym("g", b.g.numel()), ca.SX.sym("q", b.q.numel())
    lo = ca.vertcat(*[g[lg.index(f"a_{p.name}")] for p in b.params])
    hi = ca.vertcat(*[g[lg.index(f"b_{p.name}")] for p in b.params])
    th = ca.fmin(ca.fmax(theta_fun(q), lo), hi)
    rest = {"y_prev": [y0[:5]], "F_prev": [y0[5]], "u_prev": [0], "fit_history": [y0, y0, y0[0], y0[0]]}
    for s in b.der.design.subsystems:
        n = len(s.parameters)
        rest[f"composite_{s.name}"] = [0] * (n + 2) + _upper(g[lg.index(f"gamma_{s.name}")] * ca.SX.eye(n), n)
    nf = len(lc.block_names("filters"))
    c_start = _stack(lc, {"theta_hat": [th], "filters": [ca.DM.zeros(nf)], **rest})
    req, rates = chain(c_start, y0, r0, g, q)
    # (with omega_fl > 0 the load's part starts in its own filter, at rest: the load's rate is 0 at t = 0)
    nl = nf // 4
    on = g[lg.index("omega_fl")] > 0
    load = ca.if_else(on, load_parts(c_start, y0, r0, g, q), 0) if b.with_load_filter else ca.DM.zeros(nl)
    filt = ([v for j in range(nl) for v in (req[j] - load[j], rates[j])]
            + [v for j in range(nl) for v in (load[j], 0)])
    # The prediction filters start at rest: a first sample the plant did not spend at
    # y0 (a non-equilibrium start) enters them once, weighted by 1 - exp(-omega_p Ts).
    c0 = ca.densify(_stack(lc, {"theta_hat": [th], "filters": filt, **rest}))
    return ca.Function("vdc_initial_state", [y0, r0, g, q], [c0], ["y0", "r0", "g", "q"], ["c0"])

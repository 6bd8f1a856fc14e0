"""The adaptive VDC controller as a sampled CasADi function, generated from the symbolic laws.

Nothing of the control or adaptation laws is typed here: the expressions come from
:func:`eha_design.design.derive` (regressors, laws, update functions), the P-function
from :mod:`eha_design.pfunction`, the controller's own model from
:mod:`eha_design.model`, and all of them cross to CasADi through
:func:`eha_design.bridge.to_casadi`.

The step (see :mod:`eha_design.controller`) runs the subsystems from the load to the
motor voltage, each handing its required value to the next:

    v_er -> P_ed -> w_ed -> i_ed -> u_ed -> dead-zone inverse -> saturation -> u_e

Rates of the required values (``dP_ed``, ``dw_ed``, ``di_ed``), two ways
(``derivatives=``):

* ``"filter"`` (default): a critically damped command filter per required value
  (:mod:`eha_design.filters`, bandwidth ``omega_f``); its rate is the estimate of the
  derivative, while the *unfiltered* required value sets the local error, because
  filtering the error as well costs orders of magnitude in accuracy.
* ``"exact"``: the total time derivative by CasADi AD, along the controller's own
  nominal model (the previous sample's voltage for ``di_e/dt``), the reference's next
  derivative, and the adaptation law for ``d theta_hat/dt``; the load force's rate is
  the backward difference of its measurement.

Adaptation: each estimate follows its P-function (Definition 1) driven by ``s = e_i Y_i``,
except while the voltage is limited or a required value is clamped: then the estimates
hold (conditional adaptation), since the errors are not the proof's. The step logs the
estimates, the required values, ``u_ed``, every ``s_*`` and every regressor entry ``Y_*``
(for :mod:`eha_design.excitation`).

Start-up: the estimates start at the nominal parameters (clipped to their bounds), and
the filter states at the exact required values and rates at ``t = 0``, so the filter
does not have to catch up with a jump it would otherwise see at the first sample.
"""

from __future__ import annotations

from functools import lru_cache

import casadi as ca
import numpy as np
import sympy as sp

from . import model, pfunction
from .bridge import casadi_function, to_casadi
from .controller import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController
from .design import REFERENCE, Derivation, derive, load_design
from .errors import ControllerError
from .filters import filter_step
from .params import PARAMETER_NAMES, PlantParams

#: The feedback gains of the laws (seed Table I names) and the command-filter bandwidth.
CORE_GAINS = ("lambda", "k1", "k2", "k3", "k4", "k5", "k6", "k7", "omega_f")
#: Default command-filter bandwidth [rad/s].
OMEGA_F_DEFAULT = 1000.0
#: Width of the smooth blend between the two branches of the dead-zone inverse [V].
DZ_BLEND = 0.05
DERIVATIVE_MODES = ("filter", "exact")
#: Required values clamped to a fraction of the plant's limits (flow -> (limit, fraction)):
#: the headroom lets the inner loops overshoot their clamped reference (measured: the
#: current overshoots a clamped i_ed by 10-50 A at start-up) without crossing the limit.
LIMITS = {model.i_e: ("i_max", 0.8), model.P_e: ("P_max", 0.9)}


def gain_names(der: Derivation) -> tuple[str, ...]:
    """``lambda, k1..k7, omega_f`` then ``k_, c_, a_, b_`` of every uncertain parameter."""
    names = list(CORE_GAINS)
    for p in der.design.parameters:
        names += [f"k_{p.name}", f"c_{p.name}", f"a_{p.name}", f"b_{p.name}"]
    return tuple(names)


def design_defaults(der: Derivation) -> dict[str, float]:
    """The design file's adaptation constants and the default filter bandwidth."""
    out = {"omega_f": OMEGA_F_DEFAULT}
    for p in der.design.parameters:
        out.update({f"k_{p.name}": p.k, f"c_{p.name}": p.c, f"a_{p.name}": p.a, f"b_{p.name}": p.b})
    return out


def dead_zone_inverse(u_d: sp.Expr) -> sp.Expr:
    """A smooth right inverse of the model's dead zone: ``DZ(inverse(u_d)) ~ u_d``.

    Each branch of :func:`eha_design.model.dead_zone` is solved for its input; the two
    are blended by ``tanh(u_d / DZ_BLEND)`` so the command has no jump at ``u_d = 0``.
    """
    u = model.u_e
    branches = [(expr, cond) for expr, cond in model.dead_zone(u).args if expr != 0]
    pos = next(e for e, c in branches if c.has(model.b_p))
    neg = next(e for e, c in branches if c.has(model.b_n))
    inv_p = sp.solve(sp.Eq(pos, u_d), u)[0]
    inv_n = sp.solve(sp.Eq(neg, u_d), u)[0]
    sigma = (1 + sp.tanh(u_d / DZ_BLEND)) / 2
    return sigma * inv_p + (1 - sigma) * inv_n


#: The current limiter keeps |i_e| below this fraction of i_max ...
CURRENT_LIMIT_FRACTION = 0.95
#: ... reaching it no faster than in this many sample periods.
CURRENT_LIMIT_SAMPLES = 2


def current_limit_voltages(Ts: float) -> tuple[sp.Expr, sp.Expr]:
    """The voltage window that keeps the armature current within the drive's limit.

    The armature balance of the model, solved for the voltage at which
    ``di_e/dt = (+-i_lim - i_e) / tau`` (``i_lim = CURRENT_LIMIT_FRACTION i_max``,
    ``tau = CURRENT_LIMIT_SAMPLES Ts``), bounds the command: the current approaches the
    limit at most exponentially and never crosses it in the nominal model. This is the
    drive's protection layer; the VDC's stabilizing term ``k7 e3`` would otherwise push
    the current past a clamped ``i_ed`` when the motor speed lags far behind ``w_ed``
    (start-up on a moving reference).
    """
    arm = next(b for b in model.balances(model.u_e) if b.flow == model.i_e)
    i_lim = CURRENT_LIMIT_FRACTION * model.P["i_max"]
    tau = CURRENT_LIMIT_SAMPLES * Ts
    solve = lambda di: sp.solve(sp.Eq(arm.inertia * di, arm.rhs), model.u_e)[0]  # noqa: E731
    return solve((-i_lim - model.i_e) / tau), solve((i_lim - model.i_e) / tau)


class _Builder:
    """Assembles the step function from the derivation (one instance per build)."""

    def __init__(self, der: Derivation, mode: str, Ts: float, dead_zone_comp: bool, friction_velocity: str):
        self.der, self.mode, self.Ts, self.dzc = der, mode, Ts, dead_zone_comp
        self.fv = friction_velocity
        d = der.design
        self.params = d.parameters
        self.gnames = gain_names(der)
        self.levels = d.subsystems[1:]  # subsystems whose required value needs a rate
        self.nth = len(self.params)
        self.nf = 2 * len(self.levels)
        self.nc = self.nth + self.nf + 2
        self.c = ca.SX.sym("c", self.nc)
        self.y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
        self.r = ca.SX.sym("r", len(REFERENCE_NAMES))
        self.g = ca.SX.sym("g", len(self.gnames))
        self.q = ca.SX.sym("q", len(PARAMETER_NAMES))
        self.theta_hat = self.c[: self.nth]
        self.u_prev = self.c[self.nc - 1]
        self.F_prev = self.c[self.nc - 2]
        # The load's rate enters the exact rates as a placeholder, replaced at the end by
        # the backward difference of the measured load: differentiating through that
        # difference again would turn it into a (noisy) second difference.
        self.dF = ca.SX.sym("dF_e")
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
        gsym = {n: k for k, n in enumerate(self.gnames)}
        for s in d.gains:
            t[s] = self.g[gsym[s.name]]
        self.gidx = gsym
        self.table = t

    def G(self, name: str) -> ca.SX:
        return self.g[self.gidx[name]]

    def T(self, expr: sp.Expr) -> ca.SX:
        return to_casadi([self.compensation_form(expr)], self.table)[0]

    def compensation_form(self, expr: sp.Expr) -> sp.Expr:
        """Evaluate the nonlinear (friction) functions of the velocity at the desired velocity
        ``dx_ed`` instead of the measured ``v_e`` when ``friction_velocity="desired"``."""
        if self.fv == "measured":
            return expr
        return expr.replace(lambda e: isinstance(e, (sp.tanh, sp.exp, sp.Abs)) and e.has(model.v_e),
                            lambda e: e.subs(model.v_e, REFERENCE[1]))

    def build(self) -> tuple[ca.Function, ca.Function]:
        d, der = self.der.design, self.der
        t = self.table
        # The controller's own model of the plant (nominal q, last applied voltage).
        t_model = dict(t)
        t_model[model.u_e] = self.u_prev
        xdot = ca.vertcat(*to_casadi(list(model.state_derivative(model.u_e)), t_model))
        ydot = ca.vertcat(xdot, self.dF)
        rdot = ca.vertcat(self.r[1:], 0)

        t[d.required_velocity] = self.T(der.definitions[d.required_velocity])
        t[d.subsystems[0].d_required] = self.T(der.definitions[d.subsystems[0].d_required])
        theta_next, theta_rate, updates = [], [], []
        required, rates_exact = [], []
        clamped = []  # the drive-limit clamps of the required values, active or not
        regressors = []  # Y_i entries, logged for excitation analysis (eha_design.excitation)
        k_th = 0
        for level, (s, law) in enumerate(zip(d.subsystems, der.laws)):
            if level > 0:
                r_i = t[s.required]
                # Exact rate: along the model, the reference and the adaptation so far.
                th = self.theta_hat[:k_th]
                dr = ca.jtimes(r_i, self.y, ydot) + ca.jtimes(r_i, self.r, rdot)
                if k_th:
                    dr += ca.jtimes(r_i, th, ca.vertcat(*theta_rate))
                rates_exact.append(dr)
                if self.mode == "exact":
                    t[s.d_required] = dr
                else:
                    t[s.d_required] = self.c[self.nth + 2 * (level - 1) + 1]
            # Adaptation of this subsystem's parameters (Definition 1).
            for p, upd, y_k in zip(s.parameters, law.update, law.regressor.Y):
                s_sx = self.T(upd)
                updates.append(s_sx)
                regressors.append(self.T(y_k))
                P = self.theta_hat[k_th]
                k, c_, a, b = (self.G(f"{x}_{p.name}") for x in "kcab")
                theta_rate.append(to_casadi([pfunction.rate(p.hat, sp.Symbol("s_"), sp.Symbol("k_"), sp.Symbol("a_"),
                                                            sp.Symbol("b_"), sp.Symbol("c_"))],
                                            {p.hat: P, sp.Symbol("s_"): s_sx, sp.Symbol("k_"): k,
                                             sp.Symbol("a_"): a, sp.Symbol("b_"): b, sp.Symbol("c_"): c_})[0])
                theta_next.append(to_casadi([pfunction.discrete_step(
                    p.hat, sp.Symbol("s_"), sp.Symbol("k_"), sp.Symbol("a_"), sp.Symbol("b_"), sp.Symbol("c_"),
                    sp.Float(self.Ts))],
                    {p.hat: P, sp.Symbol("s_"): s_sx, sp.Symbol("k_"): k, sp.Symbol("a_"): a,
                     sp.Symbol("b_"): b, sp.Symbol("c_"): c_})[0])
                k_th += 1
            nxt = self.T(law.next_required)
            nxt_flow = d.subsystems[level + 1].flow if level + 1 < len(d.subsystems) else None
            if nxt_flow in LIMITS:
                # The drive's limits: a required current (pressure) beyond a fraction of
                # i_max (P_max) is clamped, as a real drive does; while a clamp is active
                # the proof's assumption of an exact required value does not hold.
                lim_name, frac = LIMITS[nxt_flow]
                lim = frac * self.q[PARAMETER_NAMES.index(lim_name)]
                clamped.append(ca.fabs(nxt) > lim)
                nxt = ca.fmin(ca.fmax(nxt, -lim), lim)
            t[s.next_required] = nxt
            if level < len(d.subsystems) - 1:
                required.append(nxt)
        u_ed = t[d.command]
        u_cmd = self.T(dead_zone_inverse(d.command)) if self.dzc else u_ed
        u_max = self.q[PARAMETER_NAMES.index("u_max")]
        u_lo, u_hi = (self.T(e) for e in current_limit_voltages(self.Ts))
        u_out = ca.fmin(ca.fmax(u_cmd, ca.fmax(-u_max, u_lo)), ca.fmin(u_max, u_hi))
        # Conditional adaptation: while the voltage saturates or a required value is
        # clamped, the errors e_i are not those of the proof (the required values are not
        # applied) and integrating them winds the estimates away from the plant; the
        # estimates hold instead (the P-function's bounds are unaffected).
        limited = ca.logic_or(ca.fabs(u_out - u_cmd) > 0, _any(clamped))
        theta_next = [ca.if_else(limited, self.theta_hat[k], tn) for k, tn in enumerate(theta_next)]

        # Command filters: driven by the unfiltered required values.
        f_next = []
        for j, r_i in enumerate(required):
            x0, dx0 = self.c[self.nth + 2 * j], self.c[self.nth + 2 * j + 1]
            xs, dxs = sp.symbols("xs dxs", real=True)
            rs, ws = sp.symbols("rs ws", real=True)
            nx, ndx = filter_step(xs, dxs, rs, ws, sp.Float(self.Ts))
            f_next += to_casadi([nx, ndx], {xs: x0, dxs: dx0, rs: r_i, ws: self.G("omega_f")})
        c_next = ca.vertcat(*theta_next, *f_next, self.y[5], u_out)
        log = ca.vertcat(self.theta_hat, *required, u_ed, *updates, *regressors)
        dF_est = (self.y[5] - self.F_prev) / self.Ts
        u_out, c_next, log = (ca.substitute(v, self.dF, dF_est) for v in (u_out, c_next, log))
        req_v, rates_v = (ca.substitute(ca.vertcat(*v), self.dF, dF_est) for v in (required, rates_exact))
        step = ca.Function("vdc_step", [self.c, self.y, self.r, self.g, self.q], [u_out, c_next, log],
                           ["c", "y", "r", "g", "q"], ["u", "c_next", "log"])
        chain = ca.Function("vdc_required", [self.c, self.y, self.r, self.g, self.q],
                            [req_v, rates_v],
                            ["c", "y", "r", "g", "q"], ["required", "rates"])
        return step, chain


def _any(flags: list) -> ca.SX:
    out = ca.SX(0)
    for f in flags:
        out = ca.logic_or(out, f)
    return out


@lru_cache(maxsize=None)
def _build(design_spec: str | None, mode: str, Ts: float, dead_zone_comp: bool, friction_velocity: str):
    der = derive(load_design(design_spec))
    if der.design.control_input != model.u_e:
        raise ControllerError(f"design {der.design.name!r}: the VDC controller drives the motor voltage; "
                              f"its control input is {der.design.control_input}")
    b = _Builder(der, mode, Ts, dead_zone_comp, friction_velocity)
    step, chain = b.build()
    theta_fun = casadi_function("vdc_theta_nominal", [("q", model.PARAMS)],
                                [("theta", [p.theta for p in der.design.parameters])])
    init = _initial_state_function(b, chain, theta_fun)
    return der, b, step, chain, theta_fun, init


def _initial_state_function(b: "_Builder", chain: ca.Function, theta_fun: ca.Function) -> ca.Function:
    """``vdc_initial_state(y0, r0, g, q) -> c0``.

    The estimates start at the nominal parameters clipped to their bounds; the filters
    at the exact required values and rates at ``t = 0`` (evaluated with those estimates,
    zero filter states and no previous voltage).
    """
    y0, r0 = ca.SX.sym("y0", b.y.numel()), ca.SX.sym("r0", b.r.numel())
    g, q = ca.SX.sym("g", b.g.numel()), ca.SX.sym("q", b.q.numel())
    lo = ca.vertcat(*[g[b.gidx[f"a_{p.name}"]] for p in b.params])
    hi = ca.vertcat(*[g[b.gidx[f"b_{p.name}"]] for p in b.params])
    th = ca.fmin(ca.fmax(theta_fun(q), lo), hi)
    req, rates = chain(ca.vertcat(th, ca.DM.zeros(b.nf), y0[5], 0), y0, r0, g, q)
    filt = [v for j in range(b.nf // 2) for v in (req[j], rates[j])]
    c0 = ca.densify(ca.vertcat(th, *filt, y0[5], 0))
    return ca.Function("vdc_initial_state", [y0, r0, g, q], [c0], ["y0", "r0", "g", "q"], ["c0"])


def vdc_controller(*, Ts: float = 1e-4, derivatives: str = "filter", design: str | None = None,
                   dead_zone_compensation: bool = True, friction_velocity: str = "desired") -> SampledController:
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
    """
    if derivatives not in DERIVATIVE_MODES:
        raise ControllerError(f"derivatives = {derivatives!r} must be one of {', '.join(DERIVATIVE_MODES)}")
    if not (np.isfinite(Ts) and Ts > 0):
        raise ControllerError(f"Ts = {Ts!r} must be a positive number [s]")
    if friction_velocity not in ("desired", "measured"):
        raise ControllerError(f"friction_velocity = {friction_velocity!r} must be 'desired' or 'measured'")
    der, b, step, chain, theta_fun, init = _build(design, derivatives, float(Ts), bool(dead_zone_compensation),
                                                  friction_velocity)
    params = der.design.parameters

    def initial_state(q: np.ndarray, g: np.ndarray, y0: np.ndarray, r0: np.ndarray) -> np.ndarray:
        return np.asarray(init(y0, r0, g, q)).ravel()

    state_names = tuple(f"{p.name}_hat" for p in params) + tuple(
        n for s in der.design.subsystems[1:] for n in (f"{s.required}_f", f"d{s.required}_f")) + ("F_prev", "u_prev")
    log_names = tuple(f"{p.name}_hat" for p in params) + tuple(
        str(s.required) for s in der.design.subsystems[1:]) + (str(der.design.command),) + tuple(
        f"s_{p.name}" for p in params) + tuple(f"Y_{p.name}" for p in params)
    return SampledController(name="vdc", step=step, gain_names=b.gnames, state_names=state_names,
                             log_names=log_names, initial_state=initial_state, Ts=float(Ts),
                             options={"derivatives": derivatives, "design": design or "eha5",
                                      "dead_zone_compensation": bool(dead_zone_compensation),
                                      "friction_velocity": friction_velocity},
                             aux={"initial_state": init, "required_chain": chain})


def true_parameter_values(plant: PlantParams, design: str | None = None) -> dict[str, float]:
    """The true values of the design's uncertain parameters for ``plant`` (for reports)."""
    der, _, _, _, theta_fun, _ = _build(design, "filter", 1e-4, True, "desired")
    vals = np.asarray(theta_fun(plant.as_vector())).ravel()
    return {f"{p.name}_hat": float(v) for p, v in zip(der.design.parameters, vals)}


# --- registration: gains, starting gains, the controller registry ---------------------------
#: Decay rates [1/s] of the four local loops used by :func:`design_gains`.
DESIGN_RATES = {"k1": 100.0, "k2": 200.0, "k4": 400.0, "k6": 3000.0}
DESIGN_LAMBDA = 100.0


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
    """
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
    }
    # The design file's projection bounds and update gains are stated for li2018; for
    # another plant each is scaled by the ratio of that plant's nominal parameter to
    # li2018's (bounds linearly, update gains k ~ theta/rms(s) by the square), so that
    # the bounds still bracket the nominal value.
    from .params import builtin_plant

    ref = builtin_plant()
    if plant != ref:
        der, _, _, _, theta_fun, _ = _build(design, "filter", 1e-4, True, "desired")
        th_p = np.asarray(theta_fun(plant.as_vector())).ravel()
        th_r = np.asarray(theta_fun(ref.as_vector())).ravel()
        for p, tp, tr in zip(der.design.parameters, th_p, th_r):
            ratio = tp / tr if tr > 0 and tp > 0 else 1.0
            vals.update({f"a_{p.name}": p.a * ratio, f"b_{p.name}": p.b * ratio,
                         f"k_{p.name}": p.k * ratio**2})
    return GainSet("vdc", vals, {"source": f"eha_design.vdc.design_gains rule on plant {plant.source}"})


def _register() -> None:
    from .controllers import register_controller
    from .controllers._entry import ControllerEntry
    from .gains import GainSpec

    der = derive(load_design())
    names = gain_names(der)
    rules = {n: ("real" if n[:2] in ("a_", "b_") else "pos") for n in names}
    units = {"lambda": "1/s", "k1": "N*s/m", "k2": "m^3/(s*Pa)", "k3": "m^2", "k4": "N*m*s/rad",
             "k5": "m^3/rad", "k6": "V/A", "k7": "V*s/rad", "omega_f": "rad/s"}
    spec = GainSpec("vdc", names, rules, units, "vdc_default.json", design_defaults(der))
    register_controller(ControllerEntry("vdc", vdc_controller, spec, design_gains,
                                        "adaptive Virtual Decomposition Control (the seed's method)"),
                        replace=True)


_register()

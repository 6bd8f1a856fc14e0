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
  filtering the error as well costs orders of magnitude in accuracy.
* ``"exact"``: the total time derivative by CasADi AD, along the controller's own
  model with the current estimates (the previous sample's voltage for ``di_e/dt``), the
  reference's next derivative, and the adaptation law for ``d theta_hat/dt``; the load
  force's rate is the backward difference of its measurement.

Adaptation: each estimate follows its P-function (Definition 1) driven by ``s = e_i Y_i``,
except while the voltage is limited or a required value is clamped: then that part
holds (conditional adaptation), since the errors are not the proof's. Beyond the seed,
a composite update (:meth:`_Builder.composite`, gains ``gamma_<subsystem>``, off at 0)
adds a least-squares fit of each subsystem's sampled balance, which holds whatever the
command. The step logs the
estimates, the required values, ``u_ed``, every ``s_*`` and every regressor entry ``Y_*``
(for :mod:`eha_design.analysis.excitation`).

Start-up: the estimates start at the nominal parameters (clipped to their bounds), and
the filter states at the exact required values and rates at ``t = 0``, so the filter
does not have to catch up with a jump it would otherwise see at the first sample.
"""

from __future__ import annotations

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


#: The feedback gains of the laws (seed Table I names) and the command-filter bandwidth.
CORE_GAINS = ("lambda", "k1", "k2", "k3", "k4", "k5", "k6", "k7", "omega_f")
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


def gain_names(der: Derivation) -> tuple[str, ...]:
    """``lambda, k1..k7, omega_f``, ``k_, c_, a_, b_`` of every uncertain parameter, then
    the composite update's ``omega_p``, ``tau_ls`` and ``gamma_<subsystem>``."""
    names = list(CORE_GAINS)
    for p in der.design.parameters:
        names += [f"k_{p.name}", f"c_{p.name}", f"a_{p.name}", f"b_{p.name}"]
    names += ["omega_p", "tau_ls"]
    names += [f"gamma_{s.name}" for s in der.design.subsystems]
    return tuple(names)


def dead_zone_inverse(u_d: sp.Expr) -> sp.Expr:
    """A smooth right inverse of the model's dead zone: ``DZ(inverse(u_d)) ~ u_d``.

    The branch inverses of :func:`eha_design.plant.model.dead_zone_branch_inverses` are blended
    by ``tanh(u_d / DZ_BLEND)`` so the command has no jump at ``u_d = 0``.
    """
    inv_p, inv_n = model.dead_zone_branch_inverses(u_d)
    sigma = (1 + sp.tanh(u_d / DZ_BLEND)) / 2
    return sigma * inv_p + (1 - sigma) * inv_n


class _Builder:
    """Assembles the step function from the derivation (one instance per build)."""

    def __init__(self, der: Derivation, mode: str, Ts: float, dead_zone_comp: bool, friction_velocity: str,
                 composite: bool):
        self.der, self.mode, self.Ts, self.dzc = der, mode, Ts, dead_zone_comp
        self.fv, self.with_composite = friction_velocity, composite
        d = der.design
        self.params = d.parameters
        self.gnames = gain_names(der)
        self.levels = d.subsystems[1:]  # subsystems whose required value needs a rate
        self.nth = len(self.params)
        self.nf = 2 * len(self.levels)
        # Composite update: the previous measurement, then each subsystem's
        # composite_state_names.
        self.off_y = self.nth + self.nf
        self.off_p = self.off_y + len(model.STATE)
        self.np_ = sum(len(composite_state_names(s)) for s in d.subsystems)
        self.nc = self.off_p + self.np_ + 2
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

    def composite(self) -> tuple[list, list, list]:
        """The prediction-error part of the update (composite adaptation), per parameter.

        Each subsystem's balance along the measured flow, ``Y_p theta + known_p = input``
        (:attr:`eha_design.vdc.design.SubsystemLaw.prediction`), is integrated over the last
        sample period: the flow's rate as ``(flow_k - flow_{k-1}) / Ts``, the other terms
        by the trapezoid rule, the voltage and the load as held (zero-order hold), so the
        identity holds to O(Ts^2) with no differentiation of a measurement. Both sides
        pass the same low-pass (bandwidth ``omega_p``), which keeps the identity exact;
        the prediction error ``eps = phi theta_hat - b`` then vanishes at the true
        parameters whatever the tracking error. In coordinates relative to each
        parameter's scale (its nominal value), ``psi = phi * scale``, and normalised by the
        regressor's running power, a least-squares step with forgetting time ``tau_ls``
        drives ``eps`` to zero along every excited direction, whatever the units of the
        subsystem; ``gamma`` caps the gain (and 0 switches the update off). Returns the
        steps in the units of the P-function's ``s`` (divided by ``Ts k``), the next
        composite states, and ``eps`` per subsystem.
        """
        d = self.der.design
        if not self.with_composite:  # the same state layout, carried unchanged
            return ([ca.SX(0)] * self.nth, [self.c[self.off_p + m] for m in range(self.np_)],
                    [ca.SX(0)] * len(d.subsystems))
        yp = self.c[self.off_y: self.off_p]
        common: dict = {model.P[n]: self.q[k] for k, n in enumerate(PARAMETER_NAMES)}
        u_applied = to_casadi([model.applied_voltage(model.u_e)], {**common, model.u_e: self.u_prev})[0]
        common.update({model.u_e: u_applied, model.F_e: self.F_prev})
        now = {s: self.y[k] for k, s in enumerate(model.STATE)}
        prev = {s: yp[k] for k, s in enumerate(model.STATE)}
        alpha = ca.exp(-self.G("omega_p") * self.Ts)
        s_comp, p_next, eps_all = [], [], []
        off = self.off_p
        for s, law in zip(d.subsystems, self.der.laws):
            pr, n = law.prediction, len(s.parameters)
            j = model.STATE.index(s.flow)
            dflow = (self.y[j] - yp[j]) / self.Ts
            exprs = list(pr.Y) + [s.input - pr.known]
            a_now = to_casadi(exprs, {**common, **now, s.d_flow: dflow})
            a_prev = to_casadi(exprs, {**common, **prev, s.d_flow: dflow})
            filt = [alpha * self.c[off + m] + (1 - alpha) * (a_now[m] + a_prev[m]) / 2 for m in range(n + 1)]
            phi, b = filt[:n], filt[n]
            power = self.c[off + n + 1]
            th = [self.theta_hat[self.params.index(p)] for p in s.parameters]
            eps = sum((f * h for f, h in zip(phi, th)), ca.SX(0)) - b
            eps_all.append(eps)
            scale = []
            for p in s.parameters:
                nom = ca.fabs(self.T(p.theta))
                half_range = (self.G(f"b_{p.name}") - self.G(f"a_{p.name}")) / 2
                scale.append(ca.if_else(nom > 0, nom, half_range))
            psi = [f * sc for f, sc in zip(phi, scale)]
            psi2 = sum((v * v for v in psi), ca.SX(0))
            # Normalised by the running mean of ||psi||^2 (plus the instant value, which
            # bounds the step per sample): every sample weighs alike, so the estimates go
            # to the least-squares fit of the balance; normalising by the instant value
            # alone would weigh the near-rest samples most, where the friction's steep
            # tanh makes the sampled balance least exact.
            a_pow = float(np.exp(-self.Ts / POWER_TAU))
            power_next = a_pow * power + (1 - a_pow) * psi2
            m2 = power_next + psi2 + NORM_FLOOR
            psi_v = ca.vertcat(*psi)
            # Least squares with exponential forgetting (information R_k = mu R_{k-1} +
            # Ts psi psi^T, gain Gamma = R^-1 by Sherman-Morrison): along every excited
            # direction the error decays at 1/tau_ls, however correlated the columns (a
            # gradient law crawls along the weak ones: friction F_c vs K_vis). The gain's
            # trace is capped at n gamma, so an unexcited direction (B_e vs K_vis) cannot
            # wind it up; gamma = 0 keeps it at zero: the seed's law alone.
            Gm = _sym_from_upper([self.c[off + n + 2 + k] for k in range(len(_upper_pairs(n)))], n)
            mu = ca.exp(-self.Ts / self.G("tau_ls"))
            # (with the normalised regressor psi / m, m^2 = the running power + ||psi||^2)
            Gp = ca.mtimes(Gm, psi_v)
            G_next = (Gm - self.Ts * ca.mtimes(Gp, Gp.T) / (mu * m2 + self.Ts * ca.dot(psi_v, Gp))) / mu
            gamma = self.G(f"gamma_{s.name}")
            # (fmax: with gamma = 0 the gain is 0 and no 0/0 arises, even in a branch not taken)
            G_next = G_next * ca.fmin(1, n * gamma / ca.fmax(ca.trace(G_next), NORM_FLOOR))
            dvartheta = -self.Ts * ca.mtimes(G_next, psi_v) * eps / m2
            p_next += filt + [power_next] + _upper(G_next, n)
            off += len(composite_state_names(s))
            for k, (p, sc) in enumerate(zip(s.parameters, scale)):
                s_comp.append(dvartheta[k] * sc / (self.Ts * self.G(f"k_{p.name}")))
        return s_comp, p_next, eps_all

    def build(self) -> tuple[ca.Function, ca.Function]:
        d, der = self.der.design, self.der
        t = self.table
        s_comp, p_next, eps_log = self.composite()
        # The controller's own model of the plant: the current estimates where the design
        # has a parameter (E_e from C_h = V_e/(4 E_e), F_s from F_sc + F_c, ...), nominal
        # values elsewhere, the last applied voltage. Along the nominal model instead, the
        # rates contradict the laws (which use the estimates) once the estimates have
        # converged: measured on Case 5 with the composite update, RMS 67 um instead of 16.
        t_model = dict(t)
        t_model[model.u_e] = self.u_prev
        coords = parameter_coordinates(d.parameters, f"{d.source}: the controller's model")
        estimated = [e.subs(coords).subs({p.true: p.hat for p in d.parameters})
                     for e in model.state_derivative(model.u_e)]
        xdot = ca.vertcat(*to_casadi(estimated, t_model))
        ydot = ca.vertcat(xdot, self.dF)
        rdot = ca.vertcat(self.r[1:], 0)

        t[d.required_velocity] = self.T(der.definitions[d.required_velocity])
        t[d.subsystems[0].d_required] = self.T(der.definitions[d.subsystems[0].d_required])
        theta_next, theta_held, theta_rate, updates = [], [], [], []
        # The P-function's rate and sampled step, once, in placeholder symbols.
        P_sym = sp.Symbol("P_", real=True)
        s_sym, *constants = sp.symbols("s_ k_ a_ b_ c_")
        rate = pfunction.rate(P_sym, s_sym, *constants)
        step = pfunction.discrete_step(P_sym, s_sym, *constants, sp.Float(self.Ts))
        required, rates_exact = [], []
        clamped = []  # the drive-limit clamps of the required values, active or not
        regressors = []  # Y_i entries, logged for excitation analysis (eha_design.analysis.excitation)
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
                vals = {P_sym: P, **{sym: self.G(f"{x}_{p.name}") for x, sym in zip("kabc", constants)}}
                s_all = s_sx + s_comp[k_th]
                theta_rate.append(to_casadi([rate], {**vals, s_sym: s_all})[0])
                theta_next.append(to_casadi([step], {**vals, s_sym: s_all})[0])
                # While the loop is limited only the prediction part (valid whatever the
                # command) adapts; with gamma = 0 the estimate holds.
                theta_held.append(to_casadi([step], {**vals, s_sym: s_comp[k_th]})[0])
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
        # applied) and integrating them winds the estimates away from the plant; only the
        # composite part adapts then (the P-function's bounds are unaffected).
        limited = ca.logic_or(ca.fabs(u_out - u_cmd) > 0, _any(clamped))
        theta_next = [ca.if_else(limited, th, tn) for th, tn in zip(theta_held, theta_next)]

        # Command filters: driven by the unfiltered required values.
        f_next = []
        for j, r_i in enumerate(required):
            x0, dx0 = self.c[self.nth + 2 * j], self.c[self.nth + 2 * j + 1]
            xs, dxs = sp.symbols("xs dxs", real=True)
            rs, ws = sp.symbols("rs ws", real=True)
            nx, ndx = filter_step(xs, dxs, rs, ws, sp.Float(self.Ts))
            f_next += to_casadi([nx, ndx], {xs: x0, dxs: dx0, rs: r_i, ws: self.G("omega_f")})
        c_next = ca.vertcat(*theta_next, *f_next, self.y[:5], *p_next, self.y[5], u_out)
        log = ca.vertcat(self.theta_hat, *required, u_ed, *updates, *regressors, *eps_log)
        dF_est = (self.y[5] - self.F_prev) / self.Ts
        u_out, c_next, log = (ca.substitute(v, self.dF, dF_est) for v in (u_out, c_next, log))
        req_v, rates_v = (ca.substitute(ca.vertcat(*v), self.dF, dF_est) for v in (required, rates_exact))
        # Common subexpressions merged (the laws and the exact rates repeat the same model
        # terms): the same operations on the same operands, so the same numbers, in fewer
        # instructions (exact mode: 10 539 -> 6 197; filter mode: 2 310 -> 2 118).
        step = ca.Function("vdc_step", [self.c, self.y, self.r, self.g, self.q], ca.cse([u_out, c_next, log]),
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
def build_vdc_step(design_spec: str | None, mode: str, Ts: float, dead_zone_comp: bool, friction_velocity: str,
           composite: bool = True):
    der = derive(load_design(design_spec))
    if der.design.control_input != model.u_e:
        raise ControllerError(f"design {der.design.name!r}: the VDC controller drives the motor voltage; "
                              f"its control input is {der.design.control_input}")
    b = _Builder(der, mode, Ts, dead_zone_comp, friction_velocity, composite)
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
    comp0 = []
    for s in b.der.design.subsystems:
        n = len(s.parameters)
        comp0 += [0] * (n + 2) + _upper(g[b.gidx[f"gamma_{s.name}"]] * ca.SX.eye(n), n)
    rest = (y0[:5], *comp0, y0[5], 0)
    req, rates = chain(ca.vertcat(th, ca.DM.zeros(b.nf), *rest), y0, r0, g, q)
    filt = [v for j in range(b.nf // 2) for v in (req[j], rates[j])]
    # The prediction filters start at rest: a first sample the plant did not spend at
    # y0 (a non-equilibrium start) enters them once, weighted by 1 - exp(-omega_p Ts).
    c0 = ca.densify(ca.vertcat(th, *filt, *rest))
    return ca.Function("vdc_initial_state", [y0, r0, g, q], [c0], ["y0", "r0", "g", "q"], ["c0"])

r"""python-control interoperability: the plant and the controllers as ``control`` systems.

Everything here wraps the toolkit's generated CasADi functions; no equation is typed
again:

* :func:`plant_system` - the plant as a continuous-time ``control.NonlinearIOSystem``
  (states ``x_e, v_e, P_e, w_e, i_e``; inputs ``u_e, F_e``; outputs the five states;
  ``params`` keyed by the plant's symbol names) whose ``updfcn`` evaluates
  :func:`eha_design.numeric.functions.plant_function`.
* :func:`sampled_plant_system` - the same plant sampled with zero-order hold at ``Ts``
  (``dt = Ts``), advanced by :func:`eha_design.sim.simulation.plant_sample_function`, the
  per-sample map the simulation itself uses.
* :func:`controller_system` - a :class:`~eha_design.controllers.base.SampledController`
  (``pid``, ``rsmc``, ``vdc``) as a discrete-time system with ``dt = Ts``: inputs the
  measurements ``x_e .. i_e, F_e`` and the reference ``x_ed, dx_ed, .., d5x_ed``, output
  ``u_e``, states the controller's state; ``updfcn``/``outfcn`` evaluate
  ``controller.step``.
* :func:`closed_loop_system` - the two interconnected with ``control.interconnect``.
* :func:`linearize` - the plant at an operating point as a ``control.StateSpace`` with
  the exact Jacobian (CasADi's algorithmic differentiation of the generated plant).
* :func:`loop_analysis` - Bode plot and stability margins of a controller's loop
  linearised at an operating point (``pid`` by default).

Why the closed loop is discrete. python-control's ``interconnect`` requires one common
timebase: a continuous plant (``dt = 0``) and a controller with ``dt = Ts`` are rejected
(``ValueError: Systems have incompatible timebases``, python-control 0.10). A sampled controller
with zero-order hold *is* a discrete-time system seen at its samples, so the loop is
built from :func:`sampled_plant_system` (the plant's exact behaviour at the sample
instants for a held input, up to the RK4 sub-steps the simulation uses) and the
controller: ``control.input_output_response`` on it then reproduces
:func:`eha_design.sim.simulation.simulate_closed_loop` sample by sample.

Parameters. python-control hands every subsystem of an interconnection the merged
``params`` of all of them, so the names must not collide: the plant's (true)
parameters are keyed by their symbol names (``A_e``, ``V_p``, ...), the controller's
gains by their gain names (``Kp_x``, ``k1``, ...) and the plant parameters the
controller *believes* by ``nominal_<symbol>`` (``nominal_A_e``, ...). Each function
reads its own keys only.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any, Mapping, Sequence

import casadi as ca
import numpy as np

from ..controllers.base import MEASUREMENT_NAMES, REFERENCE_NAMES, SampledController
from ..errors import CaseError, ControllerError, GainsError, ParameterError
from ..plant.model import STATE_NAMES
from ..numeric.functions import plant_function, plant_jacobian_function, zoh
from ..plant.params import PARAMETER_NAMES, PlantParams, builtin_plant, check_plant
from ..sim.simulation import N_SUB_DEFAULT, TS_DEFAULT, plant_sample_function

if TYPE_CHECKING:  # annotations only: python-control and matplotlib load when used
    import control
    from matplotlib.figure import Figure

    from ..sim.cases import Case

#: Input names of the plant systems.
PLANT_INPUTS = ("u_e", "F_e")
#: Output name of the controller systems.
CONTROL_OUTPUT = "u_e"
#: Prefix of the controller's nominal plant parameters in its ``params``.
NOMINAL_PREFIX = "nominal_"


def _plant_params(plant: PlantParams | None) -> dict[str, float]:
    plant = builtin_plant() if plant is None else plant
    if not isinstance(plant, PlantParams):
        raise ParameterError(f"plant must be a PlantParams, got {type(plant).__name__}")
    return plant.as_dict()


def _vector(params: Mapping[str, Any], names: Sequence[str], prefix: str = "") -> np.ndarray:
    try:
        return np.array([float(params[prefix + n]) for n in names])
    except KeyError as exc:
        raise ParameterError(f"params has no entry {exc.args[0]!r}") from None


# --- the plant ---------------------------------------------------------------------------
def plant_system(plant: PlantParams | None = None, *, name: str = "eha") -> "control.NonlinearIOSystem":
    """The plant as a continuous-time ``control.NonlinearIOSystem``.

    Parameters
    ----------
    plant : PlantParams, optional
        Default parameter values (``params``); default the built-in ``li2018``.
    name : str
        System name.

    Returns
    -------
    control.NonlinearIOSystem
        ``dt = 0``; states and outputs ``x_e [m], v_e [m/s], P_e [Pa], w_e [rad/s],
        i_e [A]``; inputs ``u_e`` (commanded voltage [V], through saturation and dead
        zone) and ``F_e`` (load force [N]); ``params`` keyed by
        :data:`~eha_design.plant.params.PARAMETER_NAMES`.
    """
    return _plant_nlsys(plant_function(), 0, plant, name)


def sampled_plant_system(plant: PlantParams | None = None, *, Ts: float = TS_DEFAULT,
                         n_sub: int = N_SUB_DEFAULT, name: str = "eha_sampled") -> "control.NonlinearIOSystem":
    """The plant sampled with zero-order hold: a discrete-time ``NonlinearIOSystem``, ``dt = Ts``.

    ``x[k+1]`` is :func:`eha_design.sim.simulation.plant_sample_function` (``n_sub`` RK4
    sub-steps over ``Ts`` with the inputs held), the same map the simulation uses.
    Signals and ``params`` as :func:`plant_system`.
    """
    if not (isinstance(Ts, (int, float)) and math.isfinite(Ts) and Ts > 0):
        raise ControllerError(f"Ts = {Ts!r} must be a positive sample period [s]")
    if not (isinstance(n_sub, (int, np.integer)) and n_sub >= 1):
        raise ControllerError(f"n_sub = {n_sub!r} must be a positive integer")
    return _plant_nlsys(plant_sample_function(float(Ts), int(n_sub)), float(Ts), plant, name)


def _plant_nlsys(f, dt: float, plant: PlantParams | None, name: str) -> "control.NonlinearIOSystem":
    """A plant map ``f(x, u_e, F_e, p)`` (the derivative for ``dt = 0``, the next state for
    ``dt > 0``) as a ``NonlinearIOSystem`` whose outputs are its states."""
    import control

    def updfcn(t: float, x: np.ndarray, u: np.ndarray, params: Mapping[str, Any]) -> np.ndarray:
        return np.asarray(f(x, u[0], u[1], _vector(params, PARAMETER_NAMES))).reshape(-1)

    def outfcn(t: float, x: np.ndarray, u: np.ndarray, params: Mapping[str, Any]) -> np.ndarray:
        return np.asarray(x, dtype=float).reshape(-1)

    return control.nlsys(updfcn, outfcn, inputs=list(PLANT_INPUTS), outputs=list(STATE_NAMES),
                         states=list(STATE_NAMES), params=_plant_params(plant), dt=dt, name=name)


# --- the controllers ---------------------------------------------------------------------
def _resolve_controller(controller: SampledController | str) -> SampledController:
    if isinstance(controller, SampledController):
        return controller
    if isinstance(controller, str):
        from ..controllers import get_controller

        return get_controller(controller)
    raise ControllerError(f"controller must be a SampledController or a registry name, got {controller!r}")


def _gain_dict(controller: SampledController, gains: Any, nominal: PlantParams | None) -> dict[str, float]:
    if gains is None:
        from ..controllers import starting_gains

        gains = starting_gains(controller.name, nominal)
    names = controller.gain_names
    if isinstance(gains, Mapping):  # by name: GainSet checks names and signs, fills defaults
        from ..controllers.gains import GainSet

        gains = GainSet(controller.name, dict(gains))
    if hasattr(gains, "vector"):  # a GainSet, checked for this controller by name
        if getattr(gains, "controller", controller.name) != controller.name:
            raise GainsError(f"gains are for controller {gains.controller!r}, not {controller.name!r}")
        values = gains.vector(names)
    else:
        try:
            values = list(np.asarray(gains, dtype=float).reshape(-1))
        except (TypeError, ValueError):
            raise GainsError(f"{controller.name}: gains {gains!r} are not numbers") from None
        if len(values) != len(names):
            raise GainsError(f"{controller.name}: {len(values)} gains given, expected {len(names)} "
                             f"({', '.join(names)})")
    out = {n: float(v) for n, v in zip(names, values)}
    bad = [n for n, v in out.items() if not math.isfinite(v)]
    if bad:
        raise GainsError(f"{controller.name}: gain {bad[0]} = {out[bad[0]]!r} is not finite")
    return out


def controller_system(controller: SampledController | str, gains: Any = None,
                      nominal: PlantParams | None = None, *, name: str | None = None) -> "control.NonlinearIOSystem":
    """A sampled controller as a discrete-time ``control.NonlinearIOSystem`` (``dt = Ts``).

    Parameters
    ----------
    controller : SampledController or str
        The controller, or its registry name (``"pid"``, ``"rsmc"``, ``"vdc"``; built
        with default options).
    gains : GainSet, mapping, array_like, optional
        Gains (by name, or ordered as ``controller.gain_names``); default the
        controller's starting gains for ``nominal``.
    nominal : PlantParams, optional
        The plant parameters the controller believes (its ``q``); default ``li2018``.
    name : str, optional
        System name; default the controller's name.

    Returns
    -------
    control.NonlinearIOSystem
        Inputs ``x_e, v_e, P_e, w_e, i_e, F_e`` (measurements) then ``x_ed, dx_ed, ...,
        d5x_ed`` (reference); output ``u_e`` [V]; states ``controller.state_names``;
        ``params``: the gains by name and the nominal plant as ``nominal_<symbol>``.
        ``outfcn`` is the step's ``u`` and ``updfcn`` its ``c_next`` (the output depends
        on the inputs of the same sample, as a real drive's does).
    """
    import control

    ctrl = _resolve_controller(controller)
    gain_names = ctrl.gain_names
    clash = sorted(set(gain_names) & (set(PARAMETER_NAMES) | {NOMINAL_PREFIX + n for n in PARAMETER_NAMES}))
    if clash:  # python-control merges the params of interconnected systems
        raise ControllerError(f"{ctrl.name}: gain name {clash[0]!r} collides with a plant parameter key")
    params: dict[str, float] = dict(_gain_dict(ctrl, gains, nominal))
    params.update({NOMINAL_PREFIX + n: v for n, v in _plant_params(nominal).items()})
    step = ctrl.step
    ny = len(MEASUREMENT_NAMES)

    def _eval(x: np.ndarray, u: np.ndarray, prm: Mapping[str, Any]):
        g = _vector(prm, gain_names)
        q = _vector(prm, PARAMETER_NAMES, NOMINAL_PREFIX)
        u = np.asarray(u, dtype=float).reshape(-1)
        return step(np.asarray(x, dtype=float).reshape(-1), u[:ny], u[ny:], g, q)

    def updfcn(t: float, x: np.ndarray, u: np.ndarray, prm: Mapping[str, Any]) -> np.ndarray:
        return np.asarray(_eval(x, u, prm)[1]).reshape(-1)

    def outfcn(t: float, x: np.ndarray, u: np.ndarray, prm: Mapping[str, Any]) -> np.ndarray:
        return np.asarray(_eval(x, u, prm)[0]).reshape(-1)

    return control.nlsys(updfcn, outfcn, inputs=list(MEASUREMENT_NAMES) + list(REFERENCE_NAMES),
                         outputs=[CONTROL_OUTPUT], states=list(ctrl.state_names), params=params,
                         dt=float(ctrl.Ts), name=ctrl.name if name is None else name)


# --- the closed loop ---------------------------------------------------------------------
@dataclass(frozen=True)
class ClosedLoop:
    """A discrete closed loop: sampled plant and controller, interconnected.

    Attributes
    ----------
    system : control.InterconnectedSystem
        Inputs ``F_e`` (load force, true and measured) and ``x_ed, dx_ed, ..., d5x_ed``;
        outputs ``x_e, v_e, P_e, w_e, i_e, u_e``; states the plant's then the controller's.
    plant : control.NonlinearIOSystem
        :func:`sampled_plant_system`.
    controller : control.NonlinearIOSystem
        :func:`controller_system`.
    sampled : SampledController
        The toolkit controller inside (for its ``initial_state``).
    gains : tuple of float
        The gains, ordered as ``sampled.gain_names``.
    nominal : PlantParams
        What the controller believes.
    """

    system: "control.InterconnectedSystem"
    plant: "control.NonlinearIOSystem"
    controller: "control.NonlinearIOSystem"
    sampled: SampledController
    gains: tuple[float, ...]
    nominal: PlantParams

    @property
    def Ts(self) -> float:
        """Sample period [s]."""
        return float(self.sampled.Ts)

    def inputs(self, case: "Case") -> tuple[np.ndarray, np.ndarray]:
        """Time points and input array (``F_e`` then the reference) of a case, for
        ``control.input_output_response``."""
        self._check_case(case)
        U = np.vstack([case.F_load[None, :], np.asarray(case.reference, dtype=float).T])
        return case.t.copy(), U

    def initial_state(self, case: "Case") -> np.ndarray:
        """``[x0; c0]``: the case's plant state and the controller's own start
        (``SampledController.initial_state`` at the first sample), as the simulation does."""
        self._check_case(case)
        x0 = np.asarray(case.x0, dtype=float)
        q = np.asarray(self.nominal.as_vector(), dtype=float)
        y0 = np.concatenate([x0, [case.F_load[0]]])
        c0 = np.asarray(self.sampled.initial_state(q, np.asarray(self.gains), y0, case.reference[0]),
                        dtype=float).reshape(-1)
        return np.concatenate([x0, c0])

    def _check_case(self, case: "Case") -> None:
        if not math.isclose(case.Ts, self.Ts, rel_tol=1e-9):
            from ..errors import CaseError

            raise CaseError(f"case {case.number} runs at Ts = {case.Ts!r} s, the loop at {self.Ts!r} s")


def closed_loop_system(controller: SampledController | str, plant: PlantParams | None = None,
                       gains: Any = None, nominal: PlantParams | None = None, *,
                       n_sub: int = N_SUB_DEFAULT, name: str = "eha_loop") -> ClosedLoop:
    """Plant (sampled at the controller's ``Ts``) and controller, ``control.interconnect``-ed.

    Parameters
    ----------
    controller : SampledController or str
        The controller or its registry name.
    plant : PlantParams, optional
        The true plant (the loop's plant ``params``); default ``li2018``.
    gains : optional
        As :func:`controller_system`.
    nominal : PlantParams, optional
        What the controller believes; default ``plant``.
    n_sub : int
        RK4 sub-steps per sample of the plant.
    name : str
        Name of the interconnected system.

    Returns
    -------
    ClosedLoop
        See the class; signals are connected by name (``u_e`` from the controller to the
        plant, the states from the plant to the controller, ``F_e`` to both).
    """
    import control

    ctrl = _resolve_controller(controller)
    true = builtin_plant() if plant is None else plant
    nominal = true if nominal is None else nominal
    gsys = controller_system(ctrl, gains, nominal, name="controller")
    psys = sampled_plant_system(true, Ts=ctrl.Ts, n_sub=n_sub, name="plant")
    loop = control.interconnect(
        [psys, gsys], inplist=["F_e", *REFERENCE_NAMES], outlist=[*STATE_NAMES, CONTROL_OUTPUT],
        inputs=["F_e", *REFERENCE_NAMES], outputs=[*STATE_NAMES, CONTROL_OUTPUT], name=name)
    g = tuple(gsys.params[n] for n in ctrl.gain_names)
    return ClosedLoop(loop, psys, gsys, ctrl, g, nominal)


# --- linearisation -----------------------------------------------------------------------
def linearize(plant: PlantParams | None = None, x0: Sequence[float] | None = None,
              u0: float = 0.0, F0: float = 0.0) -> "control.StateSpace":
    """The plant linearised at an operating point, as a continuous ``control.StateSpace``.

    ``A = d xdot/dx`` and ``B = [d xdot/du_e, d xdot/dF_e]`` are CasADi's exact
    (algorithmic) derivatives of :func:`eha_design.numeric.functions.plant_function`
    (:func:`eha_design.numeric.functions.plant_jacobian_function`), not finite differences;
    ``C = I``, ``D = 0``.

    Parameters
    ----------
    plant : PlantParams, optional
        Default ``li2018``.
    x0 : array_like, shape (5,), optional
        State of the operating point ``(x_e [m], v_e [m/s], P_e [Pa], w_e [rad/s], i_e [A])``;
        default at rest. It need not be an equilibrium.
    u0 : float
        Commanded voltage [V]. Inside the dead zone ``d xdot/du_e = 0``.
    F0 : float
        Load force [N].

    Returns
    -------
    control.StateSpace
        Inputs ``u_e, F_e``; states and outputs ``x_e .. i_e``; ``dt = 0``.
    """
    import control

    p = np.array(list(_plant_params(plant).values()))
    x = np.zeros(5) if x0 is None else np.asarray(x0, dtype=float).reshape(-1)
    if x.shape != (5,) or not np.all(np.isfinite(x)):
        raise ParameterError(f"x0 = {x0!r} must be 5 finite numbers (x_e, v_e, P_e, w_e, i_e)")
    for nm, v in (("u0", u0), ("F0", F0)):
        if not math.isfinite(float(v)):
            raise ParameterError(f"{nm} = {v!r} is not a finite number")
    A, B, E = (np.array(M) for M in plant_jacobian_function()(x, float(u0), float(F0), p))
    return control.ss(A, np.hstack([B, E]), np.eye(5), np.zeros((5, 2)), inputs=list(PLANT_INPUTS),
                      outputs=list(STATE_NAMES), states=list(STATE_NAMES), name="eha_linearized")


def linearize_controller(controller: SampledController | str, gains: Any = None,
                         nominal: PlantParams | None = None, c0: Sequence[float] | None = None,
                         y0: Sequence[float] | None = None, r0: Sequence[float] | None = None
                         ) -> "control.StateSpace":
    """A sampled controller linearised at a point: a discrete ``control.StateSpace`` (``dt = Ts``).

    ``c[k+1] = A c + B y``, ``u = C c + D y`` with ``y`` the six measurements and the
    reference held at ``r0``: the exact CasADi Jacobians of ``controller.step`` with
    respect to its state and measurements. Default point: everything zero (no error, no
    limit active, integrators empty).
    """
    import control

    ctrl = _resolve_controller(controller)
    g = np.array(list(_gain_dict(ctrl, gains, nominal).values()))
    q = np.array(list(_plant_params(nominal).values()))
    nc = len(ctrl.state_names)
    c0 = np.zeros(nc) if c0 is None else np.asarray(c0, dtype=float).reshape(-1)
    y0 = np.zeros(len(MEASUREMENT_NAMES)) if y0 is None else np.asarray(y0, dtype=float).reshape(-1)
    r0 = np.zeros(len(REFERENCE_NAMES)) if r0 is None else np.asarray(r0, dtype=float).reshape(-1)
    c = ca.SX.sym("c", nc)
    y = ca.SX.sym("y", len(MEASUREMENT_NAMES))
    u, c_next, _ = ctrl.step(c, y, r0, g, q)
    jac = ca.Function("controller_jac", [c, y], [ca.jacobian(c_next, c), ca.jacobian(c_next, y),
                                                 ca.jacobian(u, c), ca.jacobian(u, y)])
    A, B, C, D = (np.array(M) for M in jac(c0, y0))
    return control.ss(A, B, C, D, float(ctrl.Ts), inputs=list(MEASUREMENT_NAMES), outputs=[CONTROL_OUTPUT],
                      states=list(ctrl.state_names), name=f"{ctrl.name}_linearized")


@dataclass(frozen=True)
class LoopAnalysis:
    """Bode plot and margins of a linearised sampled loop, broken at the plant input ``u_e``.

    Attributes
    ----------
    figure : matplotlib.figure.Figure
        Magnitude [dB] and phase [deg] of the loop transfer ``L(e^{j w Ts})`` up to the
        Nyquist frequency, with the margins in the title.
    gain_margin : float
        Gain margin (a ratio; ``inf`` without a phase crossover below Nyquist).
    phase_margin : float
        Phase margin [deg] (``inf`` without a gain crossover).
    loop : control.StateSpace
        The discrete open loop ``L`` from ``u_e`` to minus the controller's output
        (negative feedback convention), ``dt = Ts``.
    frequencies : ndarray
        The plotted frequencies [rad/s].
    response : ndarray of complex
        ``L`` at those frequencies.
    """

    figure: "Figure"
    gain_margin: float
    phase_margin: float
    loop: "control.StateSpace"
    frequencies: np.ndarray
    response: np.ndarray

    @property
    def gain_margin_db(self) -> float:
        """Gain margin [dB]."""
        return 20.0 * math.log10(self.gain_margin) if self.gain_margin > 0 else -math.inf


def loop_analysis(controller: SampledController | str = "pid", plant: PlantParams | None = None,
                  gains: Any = None, *, v_op: float | None = None, n_points: int = 800) -> LoopAnalysis:
    """Bode plot and stability margins of ``controller``'s loop, linearised.

    The plant is linearised by :func:`linearize` at the operating point the baselines'
    design uses (:func:`eha_design.controllers._common.design_operating_point`: piston
    velocity ``v_op``, half the bus voltage - beyond the dead zone, on the friction's
    sliding slope) and discretised with zero-order hold at the controller's ``Ts``
    (``control.c2d``); the controller by :func:`linearize_controller` (exact Jacobian of
    its step, no limit active). The loop is broken at the plant input: ``L = -K_y G``,
    SISO. The margins come from :func:`eha_design.controllers._common.loop_margins`
    (the PID design's own margin computation: a dense frequency grid refined around
    lightly damped modes, then ``control.margin``), not duplicated here. Calling
    ``control.stability_margins`` on :attr:`LoopAnalysis.loop` directly is not reliable
    for this plant: it goes through transfer-function polynomials and, measured on the
    default PID loop, reports a phase margin of 3 deg at a "gain crossover" of 790 rad/s
    where ``|L|`` is in fact 12 dB.

    The cascade's nested integrators make the loop conditionally stable: the phase is
    below -180 deg at low frequency and rises through it at a gain well above 1, so the
    gain margin ``control.margin`` reports can be *below* 1 - the factor by which the loop
    gain may be reduced before the loop goes unstable.

    Parameters
    ----------
    controller : SampledController or str
        Default ``"pid"``.
    plant : PlantParams, optional
        Plant and controller's nominal model; default ``li2018``.
    gains : optional
        Default the controller's starting gains for ``plant``.
    v_op : float, optional
        Piston velocity of the operating point [m/s]; default the PID design's ``V_OP``.
    n_points : int
        Points of the Bode plot.

    Returns
    -------
    LoopAnalysis
    """
    if isinstance(n_points, (bool, np.bool_)) or not isinstance(n_points, (int, np.integer)) or n_points < 2:
        raise CaseError(f"loop_analysis: n_points = {n_points!r} must be an integer >= 2 (points of the Bode plot)")
    check_plant(plant, "loop_analysis: plant", optional=True)
    import control
    from matplotlib.figure import Figure

    from ..controllers import _common, pid

    ctrl = _resolve_controller(controller)
    plant = builtin_plant() if plant is None else plant
    Ts = float(ctrl.Ts)
    x_op, u_op = _common.design_operating_point(plant, pid.V_OP if v_op is None else float(v_op))
    G = linearize(plant, x_op, u_op)
    Ad, Bd = zoh(G.A, G.B, Ts)
    Bd = Bd[:, :1]  # u_e column; F_e is a disturbance
    K = linearize_controller(ctrl, gains, plant)
    Ac, Bc, Cc, Dc = (np.asarray(M) for M in (K.A, K.B, K.C, K.D))
    Bcx, Dcx = Bc[:, :5], Dc[:, :5]  # the controller sees the plant's states; F_e is not fed back
    nx, nc = Ad.shape[0], Ac.shape[0]
    # Loop broken at u_e: plant states x, controller states c; L = -(Cc c + Dc x).
    A_L = np.block([[Ad, np.zeros((nx, nc))], [Bcx, Ac]])
    B_L = np.vstack([Bd, np.zeros((nc, 1))])
    C_L = -np.hstack([Dcx, Cc])
    L_sys = control.ss(A_L, B_L, C_L, np.zeros((1, 1)), Ts, inputs=["u_e"], outputs=["-u_c"],
                       name=f"{ctrl.name}_loop")
    gm, pm = _common.loop_margins(A_L, B_L, C_L, lambda z: 1.0, Ts)

    w = np.logspace(0, math.log10(math.pi / Ts), int(n_points) + 1)[:-1]
    H = np.array([_common.frequency_response(A_L, B_L, C_L, wk, Ts) for wk in w])
    mag_db = 20 * np.log10(np.abs(H))
    phase = np.degrees(np.unwrap(np.angle(H)))
    phase -= 360.0 * np.ceil(phase[0] / 360.0)  # low-frequency phase in (-360, 0], as loop_margins

    fig = Figure(figsize=(7.0, 5.5), layout="constrained")
    ax_m, ax_p = fig.subplots(2, 1, sharex=True)
    ax_m.semilogx(w, mag_db)
    ax_m.axhline(0.0, color="0.5", lw=0.8)
    ax_m.set_ylabel("|L| [dB]")
    ax_p.semilogx(w, phase)
    for k in range(int(np.floor(phase.min() / 360.0)), int(np.ceil(phase.max() / 360.0)) + 1):
        ax_p.axhline(-180.0 + 360.0 * k, color="0.5", lw=0.8)
    ax_p.set_ylabel("phase [deg]")
    ax_p.set_xlabel("frequency [rad/s]")
    gm_db = 20 * math.log10(gm) if math.isfinite(gm) and gm > 0 else math.inf
    fig.suptitle(f"{ctrl.name} loop broken at u_e (Ts = {Ts:g} s): "
                 f"GM = {gm_db:.1f} dB, PM = {pm:.1f} deg")
    for ax in (ax_m, ax_p):
        ax.grid(True, which="both", lw=0.3)
    return LoopAnalysis(fig, gm, pm, L_sys, w, H)


__all__ = [
    "CONTROL_OUTPUT",
    "ClosedLoop",
    "LoopAnalysis",
    "NOMINAL_PREFIX",
    "PLANT_INPUTS",
    "closed_loop_system",
    "controller_system",
    "linearize",
    "linearize_controller",
    "loop_analysis",
    "plant_system",
    "sampled_plant_system",
]

"""``eha-design simulate``: run the plant open loop, or a controller on a simulation case.

Without ``--case`` (the original behaviour): a voltage step ``--voltage`` for
``--duration`` seconds, optionally written to ``--csv``.

With ``--case N``: the controller (default the shipped VDC) runs the case and the command
writes, in ``--out`` (default ``out/case<N>_<controller>``), ``metrics.json``,
``trajectory.csv`` and the figures ``error.png``, ``voltage_current.png``, ``pressure.png``
(and ``estimates.png`` when the controller logs parameter estimates; none with
``--no-figures``). Every input is checked before anything is written; the files are written
in a staging folder and moved into ``--out`` together (:func:`eha_design.io.commit_staged`),
so an earlier run there stays whole until this one is complete.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

from ..numeric.vdc_stored import DERIVATIVE_MODES
from ..limits import MAX_DURATION_S, MAX_N_SUB
from .common import (
    CONTROLLER_NAMES,
    OBSERVER_NAMES,
    add_sensor_arguments,
    bounds_remedy,
    check_out_file,
    check_out_folder,
    controller_and_gains,
    finite_float,
    path_arg,
    positive_float,
    write_png,
)

CONTROLLERS = (*CONTROLLER_NAMES, "open-loop")
FIGURES = ("error.png", "voltage_current.png", "pressure.png", "estimates.png")
#: The one field of metrics.json that is not a result (the run's wall time), left out with --reproducible.
TIMING_FIELD = "elapsed_s"
#: Each figure's drawing and encoding time [s] (Case 1, VDC, measured one by one): the
#: weights by which :func:`_draw_figures` shares them between two processes.
FIGURE_COST = {"voltage_current.png": 0.45, "estimates.png": 0.38, "error.png": 0.23, "pressure.png": 0.12}


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate the EHA open loop, or a controller on a simulation case",
        description="Simulate the EHA plant. Without --case, --controller open-loop applies a "
        "voltage step --voltage at t = 0 to the plant at rest for --duration seconds. With "
        "--case N the controller runs case N (1-5, seed Section V) and metrics, trajectory and "
        "figures are written to --out.",
    )
    p.add_argument("--controller", choices=CONTROLLERS, default=None,
                   help="controller (default: vdc with --case, the shipped deployable one; open-loop without)")
    p.add_argument("--case", default=None, metavar="N",
                   help="simulation case 1-5 (reference, load, true plant, metric window)")
    p.add_argument("--voltage", type=finite_float, default=None,
                   help="open-loop voltage step [V] (default 20; within the plant's u_max)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help=f"simulated time [s] (open loop: default 0.5, at most {MAX_DURATION_S:g}; with --case: "
                   "cut the case to its first DURATION seconds, at most the case's length)")
    p.add_argument("--plant", default=None,
                   help="plant TOML file or built-in name (default li2018)")
    p.add_argument("--gains", type=path_arg, default=None,
                   help="gains JSON file (default: the shipped tuned gains for li2018, the starting-gain "
                   "rule for other plants)")
    p.add_argument("--derivatives", choices=DERIVATIVE_MODES, default=None,
                   help="VDC: how the required signals' derivatives are formed (ignored by pid, rsmc)")
    p.add_argument("--observer", choices=OBSERVER_NAMES, default=None,
                   help="model (experimental): the controller reads the nominal model's estimates of every "
                   "state, corrected by all the readings (eha_design.controllers.model_observer); it pays with "
                   "exact derivatives and gains made for it, e.g. tests/data/vdc_model_observer_hand.json "
                   "(default: the gains file's options.observer, else the readings)")
    add_sensor_arguments(p)
    p.add_argument("--integrator", default=None, metavar="NAME",
                   help="the plant's integrator between samples: rk4 (default) or a linearly implicit "
                   "Rosenbrock method ros2, ros3, ros3p (exact Jacobian; cheaper, less accurate at the "
                   "default steps: see eha_design.sim.simulation)")
    p.add_argument("--n-sub", type=int, default=None, metavar="N",
                   help=f"integration steps per sample period (default 10, at most {MAX_N_SUB})")
    p.add_argument("--out", type=path_arg, default=None,
                   help="output folder with --case (default out/case<N>_<controller>)")
    p.add_argument("--json", action="store_true",
                   help="with --case: print one JSON object instead of the table")
    p.add_argument("--no-figures", action="store_true",
                   help="with --case: write metrics.json and trajectory.csv only (drawing the figures "
                   "is most of the command's time; figures of an earlier run in --out are removed)")
    p.add_argument("--csv", type=path_arg, default=None,
                   help="open loop without --case: write the trajectory here "
                   "(t,x,v,P,w,i,u,x_ref,F_load; SI units)")
    from .common import add_cache_argument, add_reproducible_argument

    add_cache_argument(p)
    add_reproducible_argument(p)
    p.set_defaults(func=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    from ..errors import CaseError

    if args.controller is None:
        args.controller = "open-loop" if args.case is None else "vdc"
    if args.voltage is not None and args.controller != "open-loop":
        raise CaseError(f"--voltage is the open loop's step; --controller {args.controller} sets its own voltage")
    if args.case is None:
        return _run_open_loop(args)
    return _run_case(args)


def _open_loop_voltage(args: argparse.Namespace, plant) -> float:
    """``--voltage`` (default 20 V), within the plant's rail: the drive clips beyond it, and the
    run would record a voltage it never applied."""
    from ..errors import CaseError

    voltage = 20.0 if args.voltage is None else args.voltage
    if abs(voltage) > plant.u_max:
        raise CaseError(f"--voltage = {voltage:g} V is beyond the plant's u_max = {plant.u_max:g} V "
                        f"({plant.source})")
    return voltage


def _run_open_loop(args: argparse.Namespace) -> int:
    from ..errors import CaseError
    from ..plant.params import load_plant
    from ..sim.simulation import check_duration, simulate_open_loop

    if args.controller != "open-loop":
        raise CaseError(f"--controller {args.controller} needs --case N (1-5)")
    for opt in ("gains", "derivatives", "observer", "out"):
        if getattr(args, opt) is not None:
            raise CaseError(f"--{opt} needs --case N")
    for flag, given in (("--json", args.json), ("--no-figures", args.no_figures)):
        if given:
            raise CaseError(f"{flag} needs --case N")
    integrator, n_sub = _integration(args)
    plant = load_plant(args.plant)
    duration = 0.5 if args.duration is None else args.duration
    check_duration(duration)
    check_out_file(args.csv, "--csv")
    traj = simulate_open_loop(plant, _open_loop_voltage(args, plant), duration, n_sub=n_sub, integrator=integrator)
    if args.csv is not None:
        traj.write_csv(args.csv)
    x = traj.x[-1]
    print(f"{traj.message}; plant {plant.source}; {len(traj.t) - 1} samples")
    print(f"final state: x_e = {x[0]:.6g} m, v_e = {x[1]:.6g} m/s, P_e = {x[2]:.6g} Pa, "
          f"w_e = {x[3]:.6g} rad/s, i_e = {x[4]:.6g} A")
    if args.csv is not None:
        print(f"wrote {args.csv}")
    if traj.diverged:
        print(f"diverged: {traj.message}", file=sys.stderr)
        return 1
    return 0


def _n_sub(value: int | None, default: int) -> int:
    from ..errors import CaseError

    if value is None:
        return default
    if not 1 <= value <= MAX_N_SUB:
        raise CaseError(f"--n-sub = {value} must be an integer in 1..{MAX_N_SUB}")
    return value


def _integration(args: argparse.Namespace) -> tuple[str, int]:
    """``(integrator, n_sub)`` of ``--integrator`` and ``--n-sub``, checked (CaseError, exit 2)."""
    from ..errors import CaseError
    from ..sim.simulation import INTEGRATOR_DEFAULT, INTEGRATORS, N_SUB_DEFAULT

    integrator = INTEGRATOR_DEFAULT if args.integrator is None else args.integrator
    if integrator not in INTEGRATORS:
        raise CaseError(f"--integrator {integrator!r} is not known (known: {', '.join(INTEGRATORS)})")
    return integrator, _n_sub(args.n_sub, N_SUB_DEFAULT)


def _figures(traj, case, name: str, plant, profile_name: str, groups=None, true_values=None) -> dict:
    """The run's figures by file name (:data:`FIGURES`; estimates only when it logged some,
    over ``true_values``), each as a recipe: a call without arguments that draws it (so that
    either process of :func:`_run_case` can draw it, importing matplotlib where it runs).
    Every argument is plain data whose modules import no CasADi: the figures' process then
    needs none (measured: its import was 0.2 s of the command's critical path)."""
    def plots():
        from ..report import plots as module

        return module

    from ..sim.metrics import estimate_names

    figures = {
        "error.png": lambda: plots().tracking_error_figure(
            traj, case.window_start, f"case {case.number}, {name}: tracking error"),
        "voltage_current.png": lambda: plots().voltage_current_figure(
            traj, plant.u_max, plant.i_max, f"case {case.number}, {name}, sensors {profile_name}",
            window_start=case.window_start),
        "pressure.png": lambda: plots().pressure_figure(traj, plant.P_max, f"case {case.number}, {name}"),
    }
    if estimate_names(traj):
        figures["estimates.png"] = lambda: plots().estimates_figure(
            traj, true_values, groups=groups, title=f"case {case.number}, {name}: estimates over their true values")
    return figures


def _true_values(case, name: str, plant, options: dict) -> dict:
    """The true values of what the controller estimates (the estimates figure's references)."""
    true = case.true_plant(plant)
    if name == "vdc":  # the design's theta are expressions of the plant's parameters
        from ..controllers.vdc import true_parameter_values

        return true_parameter_values(true, options.get("design"))
    return true.as_dict()


def _import_plots() -> None:
    """What the figures' process does while this one builds and runs the loop (~0.6 s each)."""
    from ..report import plots  # noqa: F401  (matplotlib)


def _draw_figures(out: Path, *figure_args) -> None:
    """Write each of :func:`_figures` (of ``figure_args``) in ``out``, each atomically, shared
    between this process and a forked one by :data:`FIGURE_COST` (:func:`eha_design.io.shared`)."""
    from ..io import shared

    def job(fname: str, draw):
        return FIGURE_COST.get(fname, 0.3), lambda: write_png(out / fname, draw())

    shared([job(fname, draw) for fname, draw in _figures(*figure_args).items()])


def _run_case(args: argparse.Namespace) -> int:
    import contextlib

    import numpy  # noqa: F401  (both processes need it: imported once, before the fork)

    from ..io import Alongside, atomic_write_text, commit_staged, discard_staged, remove_folders

    # The figures are drawn by a second process, forked now so that its import of matplotlib
    # overlaps this one's imports (CasADi), build and run of the loop; meanwhile this one
    # writes the CSV (~0.5 s of formatting). Nothing is written before every input is checked:
    # the second process only draws what it is handed after the run.
    drawer = None if args.no_figures else Alongside(prepare=_import_plots)
    created: list[Path] = []  # the folders this run makes for --out (_case_files)
    staged: list[Path] = []  # where it writes its files before they replace an earlier run's
    try:
        with drawer or contextlib.nullcontext():
            out, report, metrics, elapsed = _case_files(args, drawer, created, staged)
        atomic_write_text(staged[0] / "metrics.json", json.dumps(report, indent=2) + "\n")
        # Into place together, metrics last (its presence says the run's files are complete):
        # interrupted before, --out holds the earlier run whole (it held the new CSV beside the
        # old metrics); a figure this run does not make goes with the earlier run.
        commit_staged(staged[0], out, [f for f in report["files"] if f != "metrics.json"] + ["metrics.json"],
                      remove=[f for f in FIGURES if f not in report["files"]])
    except BaseException:
        discard_staged(staged[0] if staged else None)
        remove_folders(created)  # a folder this run made holds nothing of the user's
        raise
    report["out"] = str(out)

    if args.json:
        print(json.dumps(report))
    else:
        print(_table(report, elapsed))
    if metrics.diverged:
        print(f"diverged: {metrics.message}", file=sys.stderr)
        return 1
    if metrics.flags:  # (each flag's own words: prefixed by the status, a saturation read "chattering: ...")
        print(f"warning: rated {metrics.status}, not a controller to deploy: " + "; ".join(metrics.flags),
              file=sys.stderr)
    for words in report["limit_notes"]:
        print(f"note: {words}", file=sys.stderr)
    from ..sim.simulation import INTEGRATOR_DEFAULT, N_SUB_DEFAULT

    integrator, n_sub = _integration(args)
    if (integrator, n_sub) != (INTEGRATOR_DEFAULT, N_SUB_DEFAULT):
        # (seen: ros2 at 1 step, Case 1's VDC 0.537 um "ok" against 2.892 um by RK4 x 10)
        print(f"note: the plant was integrated by {integrator} x {n_sub}, not the default {INTEGRATOR_DEFAULT} x "
              f"{N_SUB_DEFAULT}, the one shown to meet the accuracy target; its figures can differ several-fold "
              "(tests/measure_integrators.py measures them)", file=sys.stderr)
    if metrics.flags and "starting-gain rule" in str(report.get("gains_origin")):
        print(f"note: the gains are {report['gains_origin']}, a start, not tuned: eha-design tune --controller "
              f"{args.controller} --plant FILE --out GAINS tunes them for it", file=sys.stderr)
    if report.get("outside_projection_bounds"):
        from ..controllers.vdc import bounds_warning

        items = [(d["parameter"], d["true_value"], d["a"], d["b"]) for d in report["outside_projection_bounds"]]
        print(f"warning: {bounds_warning(items, report['true_plant'], bounds_remedy(report.get('gains_origin')))}",
              file=sys.stderr)
    return 0


def _limit_notes(traj, plant, metrics) -> list[str]:
    """What went past the actuator's limits, in words: the current above ``i_max`` (the drive's
    limit bounds the command, not the current), the pressure above ``P_max``, and a load beyond
    the force the cylinder can make (``P_max A_e``: no controller can hold it). These runs were
    rated without a word (measured on a user's plant: 86.3 A against i_max 80 A, rated ok)."""
    import numpy as np

    if metrics.diverged:
        return []
    out = []
    if metrics.peak_current_A > plant.i_max:
        out.append(f"the current peaked at {metrics.peak_current_A:.4g} A, above i_max = {plant.i_max:g} A")
    if metrics.peak_pressure_Pa > plant.P_max:
        out.append(f"the pressure peaked at {metrics.peak_pressure_Pa / 1e6:.4g} MPa, above P_max = "
                   f"{plant.P_max / 1e6:g} MPa")
    force = plant.P_max * plant.A_e
    load = float(np.max(np.abs(traj.F_load)))
    if load > force:
        out.append(f"the case's load peaks at {load / 1e3:.3g} kN, beyond the force P_max A_e = {force / 1e3:.3g} kN "
                   "this cylinder can make: no controller holds it")
    return out


def _outside_bounds(name: str, gains, case, plant, options: dict) -> list[dict]:
    """The VDC's estimated parameters whose true value on the case's plant lies outside the
    gains' projection bounds (:func:`eha_design.controllers.vdc.outside_bounds`), for
    metrics.json: the run is data either way, but its adaptation runs outside its proof."""
    if name != "vdc":
        return []
    from ..controllers.vdc import outside_bounds

    return [{"parameter": n, "true_value": v, "a": a, "b": b}
            for n, v, a, b in outside_bounds(gains, case.true_plant(plant), options.get("design"))]


def _case_files(args: argparse.Namespace, drawer, created: list, staged: list):
    """Check the inputs, run the case, hand the figures to ``drawer`` and write the CSV:
    ``(out, report, metrics, elapsed)``; ``created`` receives the folders it makes for them,
    ``staged`` the staging folder in ``out`` the files are written to (:func:`eha_design.io.staging_folder`)."""
    from ..sim.cases import get_case
    from ..controllers.open_loop import open_loop_controller
    from ..errors import CaseError, GainsError
    from ..controllers.gains import GainSet
    from ..sim.metrics import compute_metrics
    from ..plant.params import load_plant
    from ..controllers.sensors import load_sensors
    from ..sim.simulation import INTEGRATOR_DEFAULT, simulate_closed_loop

    # --- every input first: nothing is written before all of them are good ---------------
    case = get_case(args.case)
    if args.duration is not None:
        case = case.truncated(args.duration)
    if args.csv is not None:
        raise CaseError("--csv is for open loop without --case; with --case the trajectory "
                        "goes to --out DIR/trajectory.csv")
    integrator, n_sub = _integration(args)
    plant = load_plant(args.plant)
    profile = load_sensors(args.sensors)
    name = args.controller
    if name == "open-loop":
        if args.gains is not None:
            raise GainsError(f"{args.gains}: the open-loop controller takes no gains")
        ctrl = open_loop_controller(_open_loop_voltage(args, plant), case.Ts)
        gains = None
        gvec: list[float] = []
    else:
        ctrl, gains, _ = controller_and_gains(name, args.gains, plant, args.derivatives, profile, args.observer)
        gvec = gains.vector(ctrl.gain_names)
    out = args.out if args.out is not None else Path("out") / f"case{case.number}_{name}"
    check_out_folder(out, command="simulate")

    # --- run --------------------------------------------------------------------------------
    t0 = time.perf_counter()
    traj = simulate_closed_loop(ctrl, plant, case, gvec, n_sub=n_sub, sensors=profile,
                                seed=args.noise_seed, jit=None, integrator=integrator)
    elapsed = time.perf_counter() - t0
    metrics = compute_metrics(traj, case, name, case.true_plant(plant))
    outside = _outside_bounds(name, gains, case, plant, ctrl.options)
    report = {
        **metrics.to_dict(),
        "limit_notes": _limit_notes(traj, case.true_plant(plant), metrics),
        **({"outside_projection_bounds": outside} if name == "vdc" else {}),
        "plant": plant.source,
        "true_plant": case.true_plant(plant).source,
        "true_plant_factors": dict(case.true_plant_factors),
        "duration_s": case.duration,
        "Ts_s": case.Ts,
        "n_sub": n_sub,
        **({} if integrator == INTEGRATOR_DEFAULT else {"integrator": integrator}),
        "sensor_profile": profile.to_dict(),
        "controller_options": dict(ctrl.options),
        "gains": dict(gains.values) if isinstance(gains, GainSet) else {},
        "gains_origin": gains.origin if isinstance(gains, GainSet) else None,
        **({} if args.reproducible else {TIMING_FIELD: round(elapsed, 3)}),
    }

    # --- outputs (each atomically) ----------------------------------------------------------
    from ..io import make_folders, staging_folder

    created.extend(make_folders(out))
    staged.append(staging_folder(out, "simulate"))
    files = ("metrics.json", "trajectory.csv")
    figure_args = (traj, case, name, plant, profile.name, ctrl.aux.get("estimate_groups"))
    figures = () if drawer is None else tuple(_figures(*figure_args))
    if "estimates.png" in figures:
        figure_args += (_true_values(case, name, plant, ctrl.options),)
    if drawer is not None:
        drawer.submit(_draw_figures, staged[0], *figure_args)
    traj.write_csv(staged[0] / "trajectory.csv")
    report["files"] = sorted(list(files) + list(figures))
    return out, report, metrics, elapsed


def _fmt(v: float | None, scale: float, unit: str, digits: int = 4) -> str:
    return "-" if v is None else f"{v * scale:.{digits}g} {unit}"


def _table(r: dict, elapsed: float) -> str:
    lines = [f"case {r['case']}, controller {r['controller']}, plant {r['plant']}, sensors {r['sensors']} "
             f"(noise seed {r['seed']}): {r['status']} ({r['message']}; {elapsed:.2f} s)"]
    win = f"t >= {r['window_start_s']:g} s"
    rows = [
        ("rms error", _fmt(r["rms_error_m"], 1e6, "um"), win),
        ("max |error|", _fmt(r["max_abs_error_m"], 1e6, "um"), win),
        ("error hf", _fmt(r["error_hf_share"], 100, "%"),
         f"{win}, share of the error's power above {r['hf_cutoff_hz']:g} Hz (the piston mode, not the reference)"),
        ("at limit", _fmt(r["at_limit_fraction"], 100, "%"), f"{win}, share of samples at +-u_max"),
        ("rms du", _fmt(r["du_rms_V"], 1, "V"), f"{win}, sample-to-sample voltage change"),
        ("rms i_e", _fmt(r["i_rms_A"], 1, "A"), f"{win}, copper loss"),
        ("hf power", _fmt(r["hf_share"], 100, "%"), f"{win}, share of the voltage's power above {r['hf_cutoff_hz']:g} Hz"),
        ("hf rms", _fmt(r["hf_rms_V"], 1, "V"), f"{win}, RMS of the voltage above {r['hf_cutoff_hz']:g} Hz"),
        ("peak |u|", _fmt(r["peak_voltage_V"], 1, "V"), "whole run"),
        ("peak |i_e|", _fmt(r["peak_current_A"], 1, "A"), "whole run"),
        ("peak |P_e|", _fmt(r["peak_pressure_Pa"], 1e-6, "MPa"), "whole run"),
    ]
    lines += [f"  {a:<12} {b:>12}   ({c})" for a, b, c in rows]
    if (r.get("error_hf_share") or 0.0) > 0.5:  # say what the number means: where the error is
        lines.append(f"  (most of the error is above {r['hf_cutoff_hz']:g} Hz: the piston mode ringing, not the "
                     f"tracking of the reference; `eha-design piston-mode` says where it grows)")
    for k, v in r.get("estimates", {}).items():
        lines.append(f"  {k:<12} {v:>12.6g}   (final estimate)")
    lines.append(f"wrote {r['out']}/: {', '.join(r['files'])}")
    return "\n".join(lines)

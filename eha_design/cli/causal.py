"""``eha-design causal``: what a causal LQ (or MPC) controller that knows the plant (and the
load's spectrum) reaches on a case, beside a controller of the toolkit.

Runs :func:`eha_design.analysis.causal.causal_reference` (a sweep of the LQ weights) and the
controller on the same case; prints each setting and both RMS errors over the window.
With ``--out DIR`` writes ``causal.json``, ``trajectory.csv`` (the best setting's run) and
``error.png``/``voltage_current.png`` overlaying the controller and the LQ reference.
Every input is checked before anything runs or is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys

from ..limits import MPC_HORIZON_MAX
from .common import (
    COMPARISON_FILES,
    add_comparison_arguments,
    check_out_folder,
    controller_and_gains,
    nonneg_float_list,
    path_arg,
    positive_float_list,
    write_comparison,
)


#: eha_design.analysis.causal.LOAD_MODELS, spelled here so that building the parser imports no
#: CasADi (a test holds the two equal).
LOAD_MODELS = ("spectrum", "persistent")


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "causal",
        help="the tracking of a causal LQ controller that knows the plant and the load's spectrum",
        description="Run a discrete LQ tracker (flat feedforward plus state and load-cell feedback, "
        "designed on the linearised plant with a model of the load) on a case within the bus "
        "voltage and the drive's current protection, over a sweep of its weights, and compare "
        "the best RMS error over the case's window with a controller's: the best among the settings "
        "rated ok, those a user could deploy (at most 2 % of the window at the bus voltage, no chatter), "
        "else, said so, the least error of all. It knows more than the "
        "VDC (every state, the exact nominal plant and, with --load-model spectrum, how the random "
        "load is generated); LQ is optimal only without limits, so the figure is a reference, "
        "not a bound (the preview bound is `eha-design bound`). The default sweep of the LQ "
        "(36 settings) takes about 3-4 s on the 2 s of case 3 on 2 cores.",
    )
    add_comparison_arguments(p, "compared")
    p.add_argument("--load-model", choices=LOAD_MODELS, default="spectrum",
                   help="what the LQ knows of the load: its generating spectrum, or only that its "
                   "rate persists (what the VDC's exact rates assume); default spectrum")
    p.add_argument("--rho", type=positive_float_list, default=None, metavar="LIST",
                   help="voltage weights swept, comma-separated (default: eha_design.analysis.causal.RHO_DEFAULT, "
                   "printed when the command runs)")
    p.add_argument("--q-v", type=nonneg_float_list, default=None, metavar="LIST",
                   help="velocity weights swept, comma-separated (default: eha_design.analysis.causal.Q_V_DEFAULT)")
    p.add_argument("--horizon", type=int, default=0, metavar="N",
                   help=f"0: the LQ controller clipped at the limits (default); N >= 1 (at most {MPC_HORIZON_MAX}): "
                   "its MPC, an N-sample prediction within the bus voltage and the current limit, LQ cost-to-go at "
                   "the end (N = 50: about 13 s per setting on the 2 s of case 3)")
    p.add_argument("--schedule", action="store_true",
                   help="the scheduled LQG in place of the LQ: the same cost with the gain scheduled on the piston "
                   "speed (it sees where the friction's falling branch makes the piston mode grow) and an extended "
                   "Kalman filter for what the sensors do not give, the share of the scheduled gain swept too, 0 and "
                   "0.5 (eha_design.analysis.scheduled; case 1, typical: 0.11 um at 3 V RMS increments, rated ok; "
                   "its feedforward must be feasible, which case 4's is not; the first run compiles for ~10 s; "
                   "not with --horizon)")
    p.add_argument("--out", type=path_arg, default=None, help="folder for causal.json, trajectory.csv, figures")
    from .common import add_cache_argument, add_reproducible_argument

    add_cache_argument(p)
    add_reproducible_argument(p)
    p.set_defaults(func=_run)


def _csv(v: tuple[float, ...]) -> str:
    return ",".join(f"{x:g}" for x in v)


def _um(v: float | None) -> str:
    return f"{v * 1e6:10.4g}" if v is not None else f"{'diverged':>10s}"


def _run(args: argparse.Namespace) -> int:
    from ..analysis.causal import Q_V_DEFAULT, RHO_DEFAULT, causal_reference, check_sweep
    from ..sim.cases import get_case
    from ..io import write_files
    from ..sim.metrics import compute_metrics
    from ..plant.params import load_plant
    from ..controllers.sensors import load_sensors
    from ..sim.simulation import simulate_closed_loop
    from ..errors import CaseError

    # --- every input first ----------------------------------------------------------------
    case = get_case(args.case)
    if args.duration is not None:
        case = case.truncated(args.duration)
    plant = load_plant(args.plant)
    rhos = RHO_DEFAULT if args.rho is None else args.rho
    q_vs = Q_V_DEFAULT if args.q_v is None else args.q_v
    check_sweep(rhos, q_vs, args.load_model, args.horizon)  # before the first run
    if args.schedule and args.horizon:
        raise CaseError(f"--schedule is the LQ's scheduled form: it takes no --horizon (got {args.horizon})")
    profile = load_sensors(args.sensors)
    ctrl, gains, options = controller_and_gains(args.controller, args.gains, plant, args.derivatives, profile)
    check_out_folder(args.out, command="causal")
    # The MPC form reads ideal sensors only (eha_design.analysis.causal.causal_reference).
    ref_sensors = profile if args.horizon == 0 else load_sensors("ideal")

    # --- run --------------------------------------------------------------------------------
    label = f"{args.controller}" + (f" ({options['derivatives']})" if options else "")
    if args.schedule:
        from ..analysis.scheduled import infeasible_feedforward

        why = infeasible_feedforward(plant, case)
        if why:
            print(f"eha-design: warning: {why}", file=sys.stderr)
    run = simulate_closed_loop(ctrl, plant, case, gains.vector(ctrl.gain_names), seed=args.noise_seed, jit=None)
    m = compute_metrics(run, case, args.controller, case.true_plant(plant))
    kind = "scheduled LQG" if args.schedule else "LQ" if args.horizon == 0 else f"MPC N={args.horizon}"
    print(f"case {case.number}, {case.duration:g} s, window from {case.window_start:g} s; plant "
          f"{plant.source}; {kind} load model: {args.load_model}; sweep rho {_csv(rhos)} x q_v {_csv(q_vs)}; "
          f"sensors: controller {profile.name}, reference {ref_sensors.name}")
    print(f"  {'rho':>8s} {'q_v':>6s} {'RMS [um]':>10s} {'at u_max':>9s} {'RMS du [V]':>11s} {'RMS i [A]':>10s}"
          f" {'hf [V]':>7s} {'max|i| [A]':>11s} {'max|P| [MPa]':>13s}  status")

    def progress(r) -> None:
        lim = f"{100 * r.at_limit_fraction:8.1f}%" if r.at_limit_fraction is not None else f"{'':9s}"
        effort = (f"{r.du_rms_V:11.3g} {r.i_rms_A:10.1f} {r.hf_rms_V:7.3g}" if r.i_rms_A is not None
                  else f"{'':30s}")
        peaks = (f"{r.peak_current_A:11.1f} {r.peak_pressure_Pa / 1e6:13.3f}" if r.peak_current_A is not None
                 else f"{'':25s}")
        variant = f" ({r.variant})" if r.variant else ""
        print(f"  {r.rho:8g} {r.q_v:6g} {_um(r.rms_m)} {lim} {effort} {peaks}  {r.status}{variant}", flush=True)

    if args.schedule:
        from ..analysis.scheduled import scheduled_reference

        ref = scheduled_reference(plant, case, rhos, q_vs, args.load_model, progress=progress, sensors=ref_sensors,
                                  seed=args.noise_seed)
    else:
        ref = causal_reference(plant, case, rhos, q_vs, args.load_model, args.horizon, progress=progress,
                               sensors=ref_sensors, seed=args.noise_seed)
    print(f"\n{'':36s}{'RMS error [um]':>16s}{'RMS du [V]':>12s}{'RMS i [A]':>11s}")

    def row(name: str, rms, du, i) -> str:
        effort = f"{du:12.3g}{i:11.1f}" if i is not None else ""
        return f"{name:36s}{_um(rms):>16s}{effort}"

    print(row(label, m.rms_error_m, m.du_rms_V, m.i_rms_A))
    best = ref.best
    if best is not None:
        print(row(f"{kind} reference ({args.load_model})", best.rms_m, best.du_rms_V, best.i_rms_A))
        advice = "" if args.schedule else "; try larger --rho"  # the scheduled one chatters at the largest
        which = ("best setting rated ok" if ref.deployable else
                 f"no setting rated ok (each saturates, chatters or oscillates{advice}); the least error")
        print(f"{which}: rho = {best.rho:g}, q_v = {best.q_v:g}{', ' + best.variant if best.variant else ''}; "
              f"at the bus limit in "
              f"{100 * best.at_limit_fraction:.1f} % of the window ({best.status}); sweep {ref.wall_s:.1f} s")
    matched = ref.within_current(m.i_rms_A) if m.i_rms_A is not None else None
    if m.i_rms_A is not None:
        print(f"within {label}'s RMS current ({m.i_rms_A:.1f} A): " + (
            f"rho = {matched.rho:g}, q_v = {matched.q_v:g}{', ' + matched.variant if matched.variant else ''}, "
            f"{matched.rms_m * 1e6:.4g} um at {matched.i_rms_A:.1f} A"
            if matched is not None else
            "no setting rated ok draws that little" + (f" (the least: {ref.least_current:.1f} A)"
                                                       if ref.least_current is not None else "")))

    if args.out is not None:
        result = {
            "case": case.number, "duration_s": case.duration, "window_start_s": case.window_start,
            "plant": plant.source, "load_model": args.load_model, "horizon": args.horizon,
            "scheduled": args.schedule,
            "controller": args.controller, "controller_options": options, "gains_origin": gains.origin,
            "controller_rms_error_m": m.rms_error_m, "sensors": profile.to_dict(),
            "reference_sensors": ref_sensors.name, "noise_seed": args.noise_seed,
            "best": dataclasses.asdict(best) if best is not None else None,
            "best_deployable": ref.deployable,
            # the effort-matched reference: the best setting rated ok within the controller's RMS current
            "controller_i_rms_A": m.i_rms_A,
            "within_controller_current": dataclasses.asdict(matched) if matched is not None else None,
            "runs": [dataclasses.asdict(r) for r in ref.runs],
            **({} if args.reproducible else {"wall_s": round(ref.wall_s, 3)}),
        }
        if best is not None:
            pair = [(label, run), (f"{kind}, {args.load_model} (rho {best.rho:g}, q_v {best.q_v:g})", ref.trajectory)]
            written = write_comparison(args.out, "causal.json", result, pair, case, plant,
                                       f"case {case.number}: {label} vs causal {kind}")
        else:  # nothing to draw: the sweep's table alone (an earlier run's figures go)
            write_files(args.out, {"causal.json": json.dumps(result, indent=2) + "\n"}, remove=COMPARISON_FILES)
            written = ["causal.json"]
        print(f"wrote {args.out}/" + ", ".join(written))
    if best is None:
        print("eha-design: every LQ setting diverged; try larger --rho", file=sys.stderr)
        return 1
    return 0

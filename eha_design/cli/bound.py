"""``eha-design bound``: the best tracking any controller could reach on a case.

Runs a controller on the case (the start, and the figure the bound is compared with),
then :func:`eha_design.analysis.bound.tracking_bound`. Prints both RMS errors over the window;
with ``--out DIR`` writes ``bound.json``, ``trajectory.csv`` (the optimal command
replayed on the exact plant) and ``error.png``/``voltage_current.png`` overlaying the
controller and the optimum. Every input is checked before anything is written.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys

from ..limits import MAX_BOUND_ITER
from .common import (
    add_comparison_arguments,
    check_out_folder,
    controller_and_gains,
    path_arg,
    positive_float,
    write_comparison,
)


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bound",
        help="the preview-optimal tracking of a case within the drive's limits",
        description="Optimise the voltage sequence of a case with IPOPT (multiple shooting on the "
        "simulator's discretisation), knowing the plant, the reference and the load in advance, "
        "within |u_e| <= u_max, |i_e| <= i_max, |P_e| <= P_max; compare its RMS error over the "
        "case's window with a controller's. No causal controller can beat the global optimum; "
        "IPOPT's is local. Long cases are slow (the first 0.4 s of case 3, from the shipped VDC: 292 "
        "iterations, 13 minutes on 2 cores): cut them with --duration.",
    )
    add_comparison_arguments(p, "compared and started from")
    p.add_argument("--window-start", type=positive_float, default=None, metavar="S",
                   help="start of the metric window [s] (default: the case's; 0 when the cut case "
                   "ends before it)")
    p.add_argument("--max-iter", type=int, default=300,
                   help=f"IPOPT iterations (default 300, at most {MAX_BOUND_ITER})")
    p.add_argument("--out", type=path_arg, default=None, help="folder for bound.json, trajectory.csv, figures")
    from .common import add_cache_argument, add_reproducible_argument

    add_cache_argument(p)
    add_reproducible_argument(p)
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from ..analysis.bound import check_max_iter, tracking_bound
    from ..sim.cases import get_case
    from ..errors import CaseError
    from ..plant.params import load_plant
    from ..controllers.sensors import load_sensors
    from ..sim.simulation import simulate_closed_loop

    # --- every input first ----------------------------------------------------------------
    case = get_case(args.case)
    if args.duration is not None:
        case = case.truncated(args.duration)
    if args.window_start is not None:
        if args.window_start >= case.duration:
            raise CaseError(f"--window-start {args.window_start} must be before the case's end "
                            f"({case.duration} s)")
        case = dataclasses.replace(case, window_start=args.window_start)
    check_max_iter(args.max_iter)
    plant = load_plant(args.plant)
    profile = load_sensors(args.sensors)
    ctrl, gains, options = controller_and_gains(args.controller, args.gains, plant, args.derivatives, profile)
    check_out_folder(args.out, command="bound")

    # --- run --------------------------------------------------------------------------------
    # The controller runs under the sensors; the preview optimum knows the plant exactly.
    run = simulate_closed_loop(ctrl, plant, case, gains.vector(ctrl.gain_names), seed=args.noise_seed, jit=None)
    if run.diverged:
        print(f"eha-design: the {args.controller} run diverged ({run.message}); the bound needs a "
              "finite start: try other --gains", file=sys.stderr)
        return 1
    label = f"{args.controller}" + (f" ({options['derivatives']})" if options else "")
    print(f"case {case.number}, {case.duration:g} s, window from {case.window_start:g} s; plant "
          f"{plant.source}; start: {label} under sensors {profile.name} (noise seed {args.noise_seed})")

    def progress(i: int, rms: float, defect: float, elapsed: float) -> None:
        print(f"  iter {i:4d}  RMS {rms * 1e6:10.4g} um  defect {defect:8.2g}  {elapsed:7.1f} s", flush=True)

    b = tracking_bound(plant, case, run, max_iter=args.max_iter, progress=progress)
    print(f"\n{'':28s}{'RMS error [um]':>16s}")
    print(f"{label:28s}{b.guess_rms_m * 1e6:16.4g}")
    print(f"{'preview optimum':28s}{b.rms_m * 1e6:16.4g}")
    print(f"ratio {b.ratio:.3g}; optimum at the bus limit in {100 * b.at_limit_fraction:.1f} % of the "
          f"window; replay deviation {b.replay_deviation_m:.2g} m; {b.message}; {b.wall_s:.1f} s")

    if args.out is not None:
        result = {
            "case": b.case, "duration_s": b.duration, "window_start_s": b.window_start,
            "plant": plant.source, "controller": args.controller, "controller_options": options,
            "gains_origin": gains.origin, "sensors": profile.to_dict(), "noise_seed": args.noise_seed,
            "status": b.status, "message": b.message,
            "rms_error_m": b.rms_m, "controller_rms_error_m": b.guess_rms_m,
            "replay_deviation_m": b.replay_deviation_m, "at_limit_fraction": b.at_limit_fraction,
            "iterations": b.iterations, **({} if args.reproducible else {"wall_s": round(b.wall_s, 3)}),
        }
        written = write_comparison(args.out, "bound.json", result, [(label, run), ("preview optimum", b.trajectory)],
                                   case, plant, f"case {case.number}: {label} vs preview optimum")
        print(f"wrote {args.out}/" + ", ".join(written))
    if b.status != "optimal":
        print(f"eha-design: IPOPT did not converge ({b.message}); the optimum is not reached, "
              "the figure is only what the last iterate reaches", file=sys.stderr)
        return 1
    return 0

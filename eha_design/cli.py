"""The ``eha-design`` command line. It drives the pipeline and computes nothing itself.

Exit status: 0 success, 1 a result that failed (a proof that does not hold, a diverged
run), 2 bad input (one-line message, no traceback).
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path
from typing import Callable, Sequence

from .errors import EHAInputError


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def _positive_float(text: str) -> float:
    value = _finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return value


# --- simulate ------------------------------------------------------------------------------
def _add_simulate(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate the EHA (open loop for now)",
        description="Simulate the EHA plant. With --controller open-loop a voltage step "
        "--voltage is applied at t = 0 to the plant at rest.",
    )
    p.add_argument("--controller", choices=["open-loop"], default="open-loop",
                   help="controller (default: open-loop)")
    p.add_argument("--voltage", type=_finite_float, default=20.0,
                   help="open-loop voltage step [V] (default 20)")
    p.add_argument("--duration", type=_positive_float, default=0.5,
                   help="simulated time [s] (default 0.5)")
    p.add_argument("--plant", default=None,
                   help="plant TOML file or built-in name (default li2018)")
    p.add_argument("--csv", type=Path, default=None,
                   help="write the trajectory here (t,x,v,P,w,i,u,x_ref,F_load; SI units)")
    p.set_defaults(func=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    from .params import load_plant
    from .simulation import simulate_open_loop

    plant = load_plant(args.plant)
    traj = simulate_open_loop(plant, args.voltage, args.duration)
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


_COMMANDS: tuple[Callable[[argparse._SubParsersAction], None], ...] = (_add_simulate,)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``eha-design`` with all subcommands."""
    parser = argparse.ArgumentParser(
        prog="eha-design",
        description="Adaptive Virtual Decomposition Control of electro-hydrostatic actuators: "
        "symbolic model, machine-checked stability proof, simulation, tuning, code export.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _COMMANDS:
        add(sub)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args))
    except EHAInputError as exc:
        print(f"eha-design: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("eha-design: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

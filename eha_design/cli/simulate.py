"""``eha-design simulate``: run the plant (and controllers) and write trajectories."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import finite_float, positive_float


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "simulate",
        help="simulate the EHA (open loop for now)",
        description="Simulate the EHA plant. With --controller open-loop a voltage step "
        "--voltage is applied at t = 0 to the plant at rest.",
    )
    p.add_argument("--controller", choices=["open-loop"], default="open-loop",
                   help="controller (default: open-loop)")
    p.add_argument("--voltage", type=finite_float, default=20.0,
                   help="open-loop voltage step [V] (default 20)")
    p.add_argument("--duration", type=positive_float, default=0.5,
                   help="simulated time [s] (default 0.5)")
    p.add_argument("--plant", default=None,
                   help="plant TOML file or built-in name (default li2018)")
    p.add_argument("--csv", type=Path, default=None,
                   help="write the trajectory here (t,x,v,P,w,i,u,x_ref,F_load; SI units)")
    p.set_defaults(func=_run_simulate)


def _run_simulate(args: argparse.Namespace) -> int:
    from ..params import load_plant
    from ..simulation import simulate_open_loop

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

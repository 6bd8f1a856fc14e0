"""``eha-design piston-mode``: where an actuator's friction undamps its piston mode."""

from __future__ import annotations

import argparse

#: Piston speeds of the printed table [m/s] (the sweep itself is finer).
TABLE_VELOCITIES = (0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.03, 0.05, 0.1, 0.2)


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "piston-mode",
        help="where the friction's Stribeck branch undamps the piston mode, and what damping it costs",
        description="Linearise the plant at a sweep of piston speeds and report the fastest mode's "
        "growth rate and frequency, the band of speeds where it grows (the friction law's falling "
        "Stribeck branch), and the pressure and command voltage that damp 1 um of it "
        "(eha_design.analysis.piston_mode). A growing mode bursts after every velocity reversal "
        "unless the controller acts on it while it is small (the cost is linear in the amplitude). "
        "Exit 0; 2 on bad input.",
    )
    p.add_argument("--plant", default=None, metavar="FILE", help="plant TOML (default: li2018)")
    p.add_argument("--json", action="store_true",
                   help="print the sweep as JSON (grows: whether any mode grows; a quantity with no "
                   "value, such as damped_at_most_m when damping costs nothing, is null)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    import json

    from ..analysis.piston_mode import piston_mode_sweep
    from ..plant.params import load_plant

    plant = load_plant(args.plant)
    s = piston_mode_sweep(plant)
    if args.json:
        print(json.dumps(s.to_dict(), indent=2, allow_nan=False))
        return 0
    table = piston_mode_sweep(plant, TABLE_VELOCITIES)
    print(f"plant {s.plant}: the fastest mode of the plant linearised at each piston speed")
    print(f"  {'v [mm/s]':>9}  {'dF_f/dv [N s/m]':>15}  {'growth [1/s]':>12}  {'f [Hz]':>7}")
    for q in table.points:
        print(f"  {q.v * 1e3:9.3g}  {q.friction_slope:15.4g}  {q.growth_rate:12.4g}  {q.frequency_hz:7.1f}")
    print(s.summary())
    return 0

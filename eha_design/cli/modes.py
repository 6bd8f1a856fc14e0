"""``eha-design modes``: the closed loop's poles, their damping and what takes part in each.

Runs :func:`eha_design.analysis.modes.closed_loop_modes` for each controller and prints its
modes and the least damped one of the loop (not the plant's own). With ``--out DIR`` writes
``modes.csv``, ``modes.png`` and ``modes.json`` as one set (:func:`eha_design.io.write_files`).
Every input is checked before anything runs or is written.
"""

from __future__ import annotations

import argparse

from .common import add_sensor_arguments, check_out_folder, finite_float, path_arg
from .stiffness import add_controller_arguments, built_controllers


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "modes",
        help="closed-loop modes: each controller's poles, their damping and the states in each",
        description="Linearise each controller's sampled closed loop (plant, sensors' filters, delay, "
        "estimators, controller; quantisation and noise left out, adaptation frozen) on a ramp at a "
        "constant piston speed, and list its modes: frequency, damping ratio, |lambda| and the states "
        "that take part (eha_design.analysis.modes). A lightly damped mode of the loop (not one of "
        "the plant's own, which the loop leaves where they are) is where a load makes it ring "
        "(eha-design stiffness measures the ring). About 1 s. Exit 0; 1 when a loop is unstable there, or settles at the drive's limits (no small-signal operating "
        "point); 2 on bad input.",
    )
    add_controller_arguments(p)
    p.add_argument("--velocity", type=finite_float, default=None, metavar="V",
                   help="piston speed of the ramp it is linearised on [m/s] (default 0.05, past the "
                   "friction's Stribeck branch)")
    add_sensor_arguments(p, seed=False)
    p.add_argument("--out", type=path_arg, default=None, help="folder for modes.json, .csv and .png")
    p.add_argument("--json", action="store_true",
                   help="print the modes as JSON (strict: a number with no finite value, such as the "
                   "ripple_V and ripple_A of a loop that diverged while settling, is null)")
    p.set_defaults(func=run)


def _csv(analyses) -> str:
    lines = ["controller,f_hz,damping,magnitude,controller_share,plant_own,states"]
    for a in analyses:
        for m in a.modes:
            states = " ".join(f"{n}:{p:.3g}" for n, p in m.states)
            lines.append(f"{a.controller},{m.f_hz:.10g},{m.damping:.10g},{m.magnitude:.10g},"
                         f"{m.controller_share:.10g},{int(m.plant_own)},{states}")
    return "\n".join(lines) + "\n"


#: The gains named in the printed sensitivity line: the largest, at most this many.
TOP_GAINS = 4


def _per_log_gain(ctrl, gains, grad) -> dict[str, float]:
    """The least damped loop mode's ``d zeta / d ln g`` for each gain that moves it, the largest
    first (``{}`` when the loop has no such mode): which gain to turn to damp the ring, and
    which way (:func:`eha_design.analysis.modes.damping_sensitivity`)."""
    import numpy as np

    from ..sim.simulation import gain_vector

    if grad is None:
        return {}
    g = np.asarray(gain_vector(ctrl, gains), dtype=float)
    d = grad * g  # per unit change of ln g: a relative step of the gain
    scale = float(np.max(np.abs(d))) if d.size else 0.0
    order = np.argsort(-np.abs(d))
    return {ctrl.gain_names[k]: float(d[k]) for k in order if scale > 0 and abs(d[k]) > 1e-6 * scale}


def run(args: argparse.Namespace) -> int:
    import json
    import sys

    from ..analysis.modes import LIGHT_DAMPING, OWN_TOL, check_ramp, damping_sensitivity
    from ..analysis.stiffness import VELOCITY_M_PER_S
    from ..io import strict_json_data
    from ..controllers.sensors import load_sensors
    from ..plant.params import load_plant

    # --- every input first ------------------------------------------------------------------
    plant = load_plant(args.plant)
    profile = load_sensors(args.sensors)
    velocity = VELOCITY_M_PER_S if args.velocity is None else args.velocity
    check_ramp(plant, velocity)
    built = built_controllers(args, plant, profile)
    check_out_folder(args.out)

    # --- run --------------------------------------------------------------------------------
    runs = [damping_sensitivity(ctrl, gains, plant, profile, velocity) for _, ctrl, gains in built]
    analyses = [a for a, _ in runs]
    steers = [_per_log_gain(ctrl, gains, grad) for (_, ctrl, gains), (_, grad) in zip(built, runs)]
    result = {"plant": plant.source, "sensors": profile.to_dict(), "velocity_m_per_s": velocity,
              "light_damping": LIGHT_DAMPING, "plant_own_tolerance": OWN_TOL,
              "controllers": {a.controller: {"gains_origin": g.origin, "summary": a.summary(), **a.to_dict(),
                                             "damping_per_log_gain": steer}
                              for a, (_, _, g), steer in zip(analyses, built, steers)}}
    result = strict_json_data(result)  # a diverged loop's ripples are infinite: null
    # (the writer of modes.json below dumps the same dict: allow_nan=False here proves it strict)
    text = json.dumps(result, indent=2, allow_nan=False)
    if args.json:
        print(text)
    else:
        print(f"plant {plant.source}, sensors {profile.name} (quantisation and noise left out, adaptation "
              f"frozen): the closed loop linearised on a ramp at {velocity:g} m/s")
        for a in analyses:
            print(f"{a.controller} ({a.operating_point}; {len(a.frozen)} adaptation states frozen, "
                  f"{a.deadbeat} pure delays not listed):")
            for m in a.modes:
                print("  " + m.line())
        for a, steer in zip(analyses, steers):
            print(a.summary())
            if steer:
                top = list(steer.items())[:TOP_GAINS]
                print(f"  its damping per +10 % of a gain (d zeta / d ln g x 0.1): "
                      + ", ".join(f"{n} {0.1 * v:+.3g}" for n, v in top))

    # --- outputs ----------------------------------------------------------------------------
    if args.out is not None:
        from ..report.plots import modes_figure
        from .stiffness import write_sweep

        write_sweep(args, "modes", _csv(analyses), lambda: modes_figure(
            analyses, LIGHT_DAMPING, f"{plant.source}, sensors {profile.name}"), result)
    bad = [a.controller for a in analyses if not a.stable]
    if bad:
        print(f"not stable at a small-signal operating point: {', '.join(bad)}", file=sys.stderr)
        return 1
    return 0

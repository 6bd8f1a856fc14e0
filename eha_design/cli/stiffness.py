"""``eha-design stiffness``: the closed loop's dynamic stiffness against a sinusoidal load.

Runs :func:`eha_design.analysis.stiffness.dynamic_stiffness` for each controller and prints
the compliance, its phase and the current per kN of load at each frequency. With ``--out
DIR`` writes ``stiffness.csv``, ``stiffness.png`` and, last, ``stiffness.json``, each
atomically. Every input is checked before anything runs or is written.
"""

from __future__ import annotations

import argparse
from pathlib import Path

from ..numeric.vdc_stored import DERIVATIVE_MODES
from .common import CONTROLLER_NAMES as CONTROLLERS  # the controllers compared by default: all
from .common import (add_sensor_arguments, bounds_remedy, check_out_folder, controller_and_gains, finite_float,
                     float_list, path_arg)


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "stiffness",
        help="dynamic stiffness: how far a sinusoidal load moves the piston under each controller",
        description="Simulate each controller tracking a ramp at a constant piston speed, with and "
        "without a sinusoidal load force, at each frequency, and report the piston's displacement "
        "per kN of load (the compliance, the inverse of the dynamic stiffness), its phase, and the "
        "motor current per kN (eha_design.analysis.stiffness). Where a controller's compliance "
        "exceeds the oil column's (the controllers' common value above their bandwidth), its loop "
        "amplifies the load there. About 3 s for the three controllers on 2 cores. Exit 0; 1 when "
        "a run diverged; 2 on bad input.",
    )
    add_sweep_arguments(p, "load", "eha_design.analysis.stiffness.FREQUENCIES_HZ, 2 to 500 Hz",
                        "load amplitude [N] (default 1000)", "stiffness")
    p.set_defaults(func=run)


def add_controller_arguments(p: argparse.ArgumentParser) -> None:
    """``--controller``, ``--gains``, ``--derivatives`` and ``--plant``: the controllers an analysis
    on the ramp compares (:func:`built_controllers` reads them)."""
    p.add_argument("--controller", default=",".join(CONTROLLERS), metavar="LIST",
                   help=f"controllers, comma-separated, of {', '.join(CONTROLLERS)} (default all)")
    p.add_argument("--gains", type=path_arg, default=None,
                   help="gains file of the one controller given (default: the shipped tuned gains)")
    p.add_argument("--derivatives", choices=DERIVATIVE_MODES, default=None,
                   help="VDC: how the required values' rates are formed (default: the gains file's)")
    p.add_argument("--plant", default=None, help="plant TOML file or built-in name (default li2018)")


def built_controllers(args: argparse.Namespace, plant, profile) -> list:
    """``[(name, controller, gains)]`` of :func:`add_controller_arguments`' options, checked."""
    import sys

    from ..controllers.vdc import bounds_warning, outside_bounds
    from ..errors import CaseError

    names = _controllers(args.controller)
    if args.gains is not None and len(names) != 1:
        raise CaseError(f"--gains {args.gains} needs exactly one --controller (given: {', '.join(names)})")
    built = [(n, *controller_and_gains(n, args.gains, plant, args.derivatives, profile)[:2]) for n in names]
    for n, _, gains in built:  # (simulate and export said so; these three did not)
        items = outside_bounds(gains, plant) if n == "vdc" else []
        if items:
            print(f"warning: {bounds_warning(items, plant.source, bounds_remedy(gains.origin))}", file=sys.stderr)
    return built


def add_sweep_arguments(p: argparse.ArgumentParser, what: str, frequencies: str, amplitude: str, stem: str) -> None:
    """The arguments of a frequency sweep on the ramp (:mod:`eha_design.analysis.stiffness`):
    controllers, gains, plant, ``what``'s frequencies and amplitude, speed, sensors, output."""
    add_controller_arguments(p)
    p.add_argument("--frequencies", type=float_list, default=None, metavar="LIST",
                   help=f"{what} frequencies [Hz], comma-separated (default: {frequencies})")
    p.add_argument("--amplitude", type=finite_float, default=None, metavar="A", help=amplitude)
    p.add_argument("--velocity", type=finite_float, default=None, metavar="V",
                   help="piston speed of the ramp reference [m/s] (default 0.05, past the friction's "
                   "Stribeck branch)")
    add_sensor_arguments(p)
    p.add_argument("--out", type=path_arg, default=None, help=f"folder for {stem}.json, .csv and .png")
    p.add_argument("--json", action="store_true", help="print the sweeps as JSON")


def sweep_inputs(args: argparse.Namespace, frequencies, amplitude: float, unit: str):
    """Every input of a sweep checked, before anything runs: ``(plant, profile, frequencies,
    amplitude, velocity, [(name, controller, gains)])``."""
    from ..analysis import stiffness as st
    from ..controllers.sensors import load_sensors
    from ..errors import CaseError
    from ..plant.params import load_plant

    plant = load_plant(args.plant)
    profile = load_sensors(args.sensors)
    freqs = frequencies if args.frequencies is None else args.frequencies
    amplitude = amplitude if args.amplitude is None else args.amplitude
    velocity = st.VELOCITY_M_PER_S if args.velocity is None else args.velocity
    if args.frequencies is None and st.available_s(plant, velocity) > 0:
        # The default grid is li2018's: on a shorter stroke its lowest frequencies do not fit one
        # period (seen: the default bandwidth sweep refused the small EHA outright). Left out, said.
        fit = tuple(f for f in freqs if st.periods_at(f, plant, velocity) >= 1)
        if fit and len(fit) < len(freqs):
            import sys

            print(f"note: {', '.join(f'{f:g}' for f in freqs if f not in fit)} Hz left out of the default sweep: one "
                  f"period does not fit the stroke of plant {plant.source} at {velocity:g} m/s (--velocity, "
                  "--frequencies)", file=sys.stderr)
            freqs = fit
    st.check_sweep(freqs, amplitude, velocity, plant=plant, unit=unit)
    built = built_controllers(args, plant, profile)
    check_out_folder(args.out)
    return plant, profile, freqs, amplitude, velocity, built


def _controllers(text: str) -> tuple[str, ...]:
    from ..errors import CaseError

    names = tuple(n.strip() for n in text.split(","))
    if len(names) > 1 and not all(names):
        raise CaseError(f"--controller {text!r} has an empty item")
    names = tuple(n for n in names if n)
    for n in names:
        if n not in CONTROLLERS:
            raise CaseError(f"--controller {n!r} is not known (known: {', '.join(CONTROLLERS)})")
    if not names:
        raise CaseError("--controller: no controller given")
    if len(set(names)) != len(names):
        raise CaseError(f"--controller {text!r} names a controller twice")
    return names


def _table(sweeps) -> list[str]:
    head = f"  {'f [Hz]':>7} {'locked':>7}" + "".join(
        f"  {s.controller + ' [um/kN]':>14} {'phase':>7} {'[A/kN]':>7}" for s in sweeps)
    lines = [head]
    for k, f in enumerate(p.f_hz for p in sweeps[0].points):
        row = f"  {f:7g} {sweeps[0].points[k].locked_pump_m_per_N * 1e9:7.3f}"
        for s in sweeps:
            q = s.points[k]
            row += ("  " + f"{'diverged':>30}" if q.compliance_m_per_N is None else
                    f"  {q.compliance_m_per_N * 1e9:14.3f} {q.phase_deg:7.1f} {q.current_A_per_N * 1e3:7.2f}")
        lines.append(row)
    return lines


def _csv(sweeps) -> str:
    cols = ["f_hz", "locked_pump_m_per_N"] + [f"{s.controller}_{k}" for s in sweeps
                       for k in ("compliance_m_per_N", "phase_deg", "current_A_per_N")]
    lines = [",".join(cols)]
    for k, f in enumerate(p.f_hz for p in sweeps[0].points):
        vals = [f"{f:.10g}", f"{sweeps[0].points[k].locked_pump_m_per_N:.10g}"]
        for s in sweeps:
            q = s.points[k]
            vals += ["" if v is None else f"{v:.10g}" for v in (q.compliance_m_per_N, q.phase_deg, q.current_A_per_N)]
        lines.append(",".join(vals))
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from ..analysis import stiffness as st

    # --- every input first ------------------------------------------------------------------
    plant, profile, freqs, amplitude, velocity, built = sweep_inputs(args, st.FREQUENCIES_HZ, st.AMPLITUDE_N, "N")

    # --- run --------------------------------------------------------------------------------
    if not args.json:
        print(f"plant {plant.source}, sensors {profile.name} (noise seed {args.noise_seed}): a ramp at "
              f"{velocity:g} m/s under {amplitude:g} N sin(2 pi f t); per kN of load: the piston's "
              "displacement [um/kN] (locked: with the motor held still), its phase against the load [deg] and the "
              "motor current [A/kN]", flush=True)
    sweeps = run_each(args, built, st.dynamic_stiffness, plant, freqs, amplitude, velocity, profile)
    result = sweep_result(args, plant, profile, velocity, {"amplitude_N": amplitude}, sweeps, built,
                          lambda s: {"unresolved_hz": list(s.unresolved), "limited_hz": list(s.limited)})
    if print_sweep(args, result, _table(sweeps), sweeps):
        for s in sweeps:
            if s.limited:
                print(f"warning: {s.controller} reaches the bus voltage or the current limit under the load at "
                      f"{', '.join(f'{f:g}' for f in s.limited)} Hz: there the figure is not the loop's small-signal "
                      "stiffness (a smaller --amplitude reads it)")
            if s.unresolved:
                print(f"note: {s.controller} moves the piston less than the position sensor's "
                      f"{s.position_quantum_m * 1e6:g} um step at {', '.join(f'{f:g}' for f in s.unresolved)} Hz: "
                      "there the figure reads the sensor's resolution more than the loop (a larger --amplitude "
                      "reads it better)")

    # --- outputs ----------------------------------------------------------------------------
    if args.out is not None:
        from ..report.plots import stiffness_figure

        write_sweep(args, "stiffness", _csv(sweeps), lambda: stiffness_figure(
            sweeps, f"{plant.source}, sensors {profile.name}"), result)
    return finish([s.controller for s in sweeps if any(p.compliance_m_per_N is None for p in s.points)])


def run_each(args: argparse.Namespace, built, sweep, plant, freqs, amplitude, velocity, profile) -> list:
    """``sweep`` (:func:`eha_design.analysis.stiffness.dynamic_stiffness` or its kin) of each
    built controller, saying which one runs."""
    out = []
    for name, ctrl, gains in built:
        if not args.json:
            print(f"  {name} ...", flush=True)
        out.append(sweep(ctrl, gains.vector(ctrl.gain_names), plant, freqs, amplitude, velocity,
                         sensors=profile, seed=args.noise_seed))
    return out


def sweep_result(args: argparse.Namespace, plant, profile, velocity: float, amplitude: dict, sweeps, built,
                 extra) -> dict:
    """The JSON of a sweep: its inputs, and per controller its gains' origin, summary,
    ``extra(sweep)`` and points."""
    from dataclasses import asdict

    return {"plant": plant.source, "sensors": profile.to_dict(), "noise_seed": args.noise_seed,
            "velocity_m_per_s": velocity, **amplitude,
            "controllers": {s.controller: {"gains_origin": g.origin, "summary": s.summary(), **extra(s),
                                           "points": [asdict(p) for p in s.points]}
                            for s, (_, _, g) in zip(sweeps, built)}}


def print_sweep(args: argparse.Namespace, result: dict, table: list[str], sweeps) -> bool:
    """Print the sweep: its JSON with ``--json``, else the table and each controller's
    summary (then True: the command may add its notes)."""
    import json

    if args.json:
        print(json.dumps(result, indent=2))
        return False
    print("\n".join(table))
    for s in sweeps:
        print(s.summary())
    return True


def write_sweep(args: argparse.Namespace, stem: str, csv_text: str, figure, result: dict) -> None:
    """``stem.csv``, ``stem.png`` (``figure()``) and, last, ``stem.json`` in ``--out``, made in
    memory first and then written as one set (:func:`eha_design.io.write_files`): an interrupt
    leaves the folder as it was, and the JSON's presence says the set is whole."""
    import json

    from ..io import write_files
    from .common import png_bytes

    out = Path(args.out)
    write_files(out, {f"{stem}.csv": csv_text, f"{stem}.png": png_bytes(figure()),
                      f"{stem}.json": json.dumps(result, indent=2) + "\n"})
    if not args.json:
        print(f"wrote {out}/: {stem}.json, {stem}.csv, {stem}.png")


def finish(diverged: list[str]) -> int:
    """The command's exit status: 1 (said on stderr) when a controller's run diverged."""
    import sys

    if diverged:
        print(f"diverged: {', '.join(diverged)} at some frequencies", file=sys.stderr)
        return 1
    return 0

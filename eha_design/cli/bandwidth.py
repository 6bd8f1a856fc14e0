"""``eha-design bandwidth``: the closed loop's tracking frequency response.

Runs :func:`eha_design.analysis.bandwidth.tracking_response` for each controller and prints
the gain and phase of ``x/x_d`` and the current per mm at each frequency, with each
controller's -3 dB bandwidth. With ``--out DIR`` writes ``bandwidth.csv``, ``bandwidth.png``
and, last, ``bandwidth.json``, each atomically. Every input is checked before anything runs
or is written.
"""

from __future__ import annotations

import argparse

from .stiffness import (add_sweep_arguments, finish, print_sweep, run_each, sweep_inputs, sweep_result,
                        write_sweep)


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "bandwidth",
        help="tracking frequency response: gain, phase and -3 dB bandwidth of each controller",
        description="Simulate each controller tracking a ramp at a constant piston speed, with and "
        "without a small sinusoid added to the reference, at each frequency, and report x/x_d (gain, "
        "phase), the motor current per mm and each controller's -3 dB bandwidth "
        "(eha_design.analysis.bandwidth). Points where the run reaches the drive's limits are flagged: "
        "there the figure is the drive's authority at that amplitude. About 3 s for the three "
        "controllers on 2 cores. Exit 0; 1 when a run diverged; 2 on bad input.",
    )
    add_sweep_arguments(p, "reference", "eha_design.analysis.bandwidth.FREQUENCIES_HZ, 1 to 200 Hz",
                        "largest amplitude of the reference's sinusoid [m] (default 1e-4; less where its "
                        "velocity would pass half the ramp's speed or its current 0.3 i_max)", "bandwidth")
    p.set_defaults(func=run)


def _table(sweeps) -> list[str]:
    lines = [f"  {'f [Hz]':>7} {'A [um]':>7}" + "".join(
        f"  {s.controller + ' gain [dB]':>16} {'phase':>7} {'[A/mm]':>8}" for s in sweeps)]
    for k, p0 in enumerate(sweeps[0].points):
        row = f"  {p0.f_hz:7g} {p0.amplitude_m * 1e6:7.1f}"
        for s in sweeps:
            q = s.points[k]
            row += ("  " + f"{'diverged':>33}" if q.gain is None else
                    f"  {q.gain_db:16.2f} {q.phase_deg:7.1f} {q.current_A_per_mm:8.1f}" + ("*" if q.limited else ""))
        lines.append(row)
    return lines


def _csv(sweeps) -> str:
    cols = ["f_hz", "amplitude_m"] + [f"{s.controller}_{k}" for s in sweeps
                                      for k in ("gain", "phase_deg", "current_A_per_mm", "limited")]
    lines = [",".join(cols)]
    for k, p0 in enumerate(sweeps[0].points):
        vals = [f"{p0.f_hz:.10g}", f"{p0.amplitude_m:.10g}"]
        for s in sweeps:
            q = s.points[k]
            vals += ["" if v is None else f"{v:.10g}" for v in (q.gain, q.phase_deg, q.current_A_per_mm)]
            vals.append(str(int(q.limited)))
        lines.append(",".join(vals))
    return "\n".join(lines) + "\n"


def run(args: argparse.Namespace) -> int:
    from ..analysis import bandwidth as bw

    # --- every input first ------------------------------------------------------------------
    plant, profile, freqs, amplitude, velocity, built = sweep_inputs(args, bw.FREQUENCIES_HZ, bw.AMPLITUDE_M, "m")
    bw.check_amplitude(amplitude, plant)

    # --- run --------------------------------------------------------------------------------
    if not args.json:
        print(f"plant {plant.source}, sensors {profile.name} (noise seed {args.noise_seed}): a ramp at "
              f"{velocity:g} m/s plus A sin(2 pi f t); x/x_d in dB, its phase [deg] and the motor current "
              "per mm of the sinusoid; * at the drive's limits", flush=True)
    sweeps = run_each(args, built, bw.tracking_response, plant, freqs, amplitude, velocity, profile)
    result = sweep_result(args, plant, profile, velocity, {"amplitude_m": amplitude}, sweeps, built,
                          lambda s: {"bandwidth_hz": s.bandwidth_hz, "lag90_hz": s.lag90_hz,
                                     "unresolved_hz": list(s.unresolved)})
    if print_sweep(args, result, _table(sweeps), sweeps) and sweeps[0].unresolved:
        print(f"note: the sinusoid is smaller than the position sensor's {sweeps[0].position_quantum_m * 1e6:g} um "
              f"step at {', '.join(f'{f:g}' for f in sweeps[0].unresolved)} Hz (kept so to stay within the drive's "
              "current): there the figure reads the sensor's resolution as much as the loop")

    # --- outputs ----------------------------------------------------------------------------
    if args.out is not None:
        from ..report.plots import bandwidth_figure

        write_sweep(args, "bandwidth", _csv(sweeps), lambda: bandwidth_figure(
            sweeps, f"{plant.source}, sensors {profile.name}"), result)
    return finish([s.controller for s in sweeps if any(p.gain is None for p in s.points)])

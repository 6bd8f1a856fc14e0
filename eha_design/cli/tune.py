"""``eha-design tune``: tune a controller's gains by optimisation (IPOPT through CasADi)."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from .common import case_list


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="tune a controller's gains over the simulated cases",
        description="Optimise log10 of the gains with IPOPT, exact gradients by CasADi AD through the "
        "sampled-data simulation (smooth surrogate plant), subject to the current and pressure limits; "
        "validate on the exact plant and write the gains file atomically. Exit 0 on success, 1 when "
        "no valid gains were found, 2 on bad input.",
    )
    p.add_argument("--controller", choices=("vdc", "pid", "rsmc"), default="vdc")
    p.add_argument("--cases", type=case_list, default=(1, 2, 3, 4), help="cases in the objective (default 1,2,3,4)")
    p.add_argument("--plant", default=None, help="plant TOML file or built-in name (default li2018)")
    p.add_argument("--robust", type=int, default=0, help="extra plant samples around the nominal (default 0)")
    p.add_argument("--seed", type=int, default=0, help="seed of the robust samples (default 0)")
    p.add_argument("--max-iter", type=int, default=30, help="IPOPT iterations in all (default 30)")
    p.add_argument("--horizon", type=float, default=0.6,
                   help="optimisation horizon: each case cut to its first HORIZON s (default 0.6; 0 = full cases)")
    p.add_argument("--short-horizon", type=float, default=0.0,
                   help="a first stage on shorter horizons [s] (default 0: none)")
    p.add_argument("--derivatives", choices=("filter", "exact"), default="exact",
                   help="VDC: how the required values' rates are formed (default exact)")
    p.add_argument("--tune-filter", action="store_true", help="VDC: also tune the command-filter bandwidth")
    p.add_argument("--tune-adaptation", action="store_true", help="VDC: also tune a common scale of the adaptation gains")
    p.add_argument("--start", type=Path, default=None, help="starting gains file (default: the starting gains)")
    p.add_argument("--no-jit", action="store_true", help="do not compile the loop (slower)")
    p.add_argument("--out", type=Path, required=True, help="gains JSON file to write")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..errors import GainsError
    from ..gains import load_gains
    from ..params import load_plant
    from ..tuning import TuningConfig, tune

    plant = load_plant(args.plant)
    cfg = TuningConfig(controller=args.controller, cases=args.cases, robust=args.robust, seed=args.seed,
                       max_iter=args.max_iter, horizon=None if args.horizon == 0 else args.horizon,
                       short_horizon=args.short_horizon, derivatives=args.derivatives,
                       tune_filter=args.tune_filter, tune_adaptation=args.tune_adaptation, jit=not args.no_jit)
    start = load_gains(args.start) if args.start is not None else None
    if start is not None and start.controller != args.controller:
        raise GainsError(f"{args.start}: gains are for controller {start.controller!r}, not {args.controller!r}")
    if args.out.exists() and args.out.is_dir():
        raise GainsError(f"--out {args.out} is a folder; give a file name")
    result = tune(cfg, plant, start, progress=lambda s: print(s, flush=True))
    print()
    print(f"{'case':>4}  {'cost before':>12}  {'cost after':>12}  {'RMS before [um]':>16}  {'RMS after [um]':>15}")
    for c in result.cases:
        rb = "diverged" if c.rms_before_m is None else f"{c.rms_before_m * 1e6:.4g}"
        ra = "diverged" if c.rms_after_m is None else f"{c.rms_after_m * 1e6:.4g}"
        print(f"{c.case:>4}  {c.cost_before:>12.4f}  {c.cost_after:>12.4f}  {rb:>16}  {ra:>15}")
    for line in validation_notes(result, cfg):
        print(line)
    print(f"status: {result.status} ({result.message}); {result.iterations} iterations, "
          f"{result.wall_time_s:.1f} s")
    if result.gains is None:
        print(f"eha-design: no gains written: {result.message}", file=sys.stderr)
        return 1
    result.gains.write(args.out)
    print(f"wrote {args.out}")
    return 0


def validation_notes(result, cfg) -> list[str]:
    """A note per case the tuned gains track worse than the start on the whole case.

    The optimiser sees short horizons of a smoothed plant, the validation the whole case
    on the exact one; they can disagree (measured: exact-mode VDC on
    ``tests/data/small_eha.toml``, case 4 0.189 -> 4.59 um, a saturated start-up; with
    ``--derivatives filter`` 1.01 -> 0.383 um).
    """
    hint = ("try --derivatives filter" if cfg.controller == "vdc" and cfg.derivatives == "exact"
            else "try a longer --horizon (0: whole cases)")
    return [f"note: case {c.case}: the tuned gains track it worse than the start on the whole case "
            f"({c.rms_after_m * 1e6:.4g} um against {c.rms_before_m * 1e6:.4g} um): the tuning horizons "
            f"or the smoothed plant miss it; {hint}"
            for c in result.cases
            if c.rms_before_m is not None and c.rms_after_m is not None and c.rms_after_m > c.rms_before_m]

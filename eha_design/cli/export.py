"""``eha-design export``: the VDC controller as a C99 library or a standalone Python module."""

from __future__ import annotations

import argparse
import sys

from .common import add_sensor_arguments, case_list, path_arg, positive_float


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "export",
        help="export the VDC controller as C or Python code, with test vectors",
        description="Generate the adaptive VDC controller with the given gains as a C99 library "
        "(--target c: CasADi-generated step function, wrapper eha_vdc.h/.c, check.c, Makefile) or "
        "as one standalone NumPy module (--target python), together with test vectors recorded from "
        "the simulated closed loops of Cases 1 and 3 that prove the code equal to the simulated "
        "controller. The directory is written completely or not at all. Exit 0 success, 1 a failed "
        "result (a diverged loop, a failed --check), 2 bad input.",
    )
    p.add_argument("--gains", default=None, type=path_arg,
                   help="gains file (JSON) of the vdc controller (default: the shipped deployable gains for "
                   "li2018, the starting-gain rule for another --plant)")
    p.add_argument("--plant", default=None, help="nominal plant TOML file or built-in name (default li2018)")
    p.add_argument("--derivatives", default=None, metavar="filter|exact",
                   help="how the required values' rates are formed (default: the gains file's "
                   "options.derivatives, else filter)")
    p.add_argument("--target", required=True, metavar="c|python", help="what to generate")
    p.add_argument("--out", required=True, type=path_arg, help="output directory (must not exist or be empty)")
    p.add_argument("--cases", type=case_list, default=None, metavar="N,M",
                   help="cases recorded as test vectors (default 1,3)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="record only the first DURATION seconds of each case (default: the full case)")
    p.add_argument("--check", action="store_true",
                   help="also build the export (C: strict flags) and replay the vectors")
    add_sensor_arguments(p)
    p.set_defaults(func=run)


#: What to do about gains whose projection bounds miss the plant (the warning's last words).
EXPORT_REMEDY = "export gains made for this plant: eha-design tune --plant FILE --out GAINS"


def run(args: argparse.Namespace) -> int:
    from ..export import DEFAULT_CASES, ExportSpec, export
    from ..controllers import shipped_gains
    from ..controllers.gains import load_gains
    from ..plant.params import load_plant
    from ..controllers.vdc import bounds_warning, outside_bounds

    # Every input is read and checked before any work starts, so bad input writes nothing.
    plant = load_plant(args.plant)
    gains = shipped_gains("vdc", plant) if args.gains is None else load_gains(args.gains)
    spec = ExportSpec(gains, plant, target=args.target,
                      derivatives=args.derivatives, cases=args.cases or DEFAULT_CASES, duration=args.duration,
                      sensors=args.sensors, seed=args.noise_seed)
    # A controller for hardware whose bounds miss the plant it is made for: said before the work.
    items = outside_bounds(spec.gains, spec.plant) if spec.gains.controller == "vdc" else []
    if items:
        print(f"warning: {bounds_warning(items, spec.plant.source, EXPORT_REMEDY)}", file=sys.stderr)
    result = export(spec, args.out, check=args.check,
                    progress=lambda text: print(f"export: {text}", file=sys.stderr, flush=True))
    if not result.ok:
        print(f"export failed: {result.message}", file=sys.stderr)
        return 1
    print(result.message)
    return 0

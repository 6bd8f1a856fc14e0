"""``eha-design report``: the main job in one command."""

from __future__ import annotations

import argparse
from pathlib import Path

from .common import add_reproducible_argument, add_sensor_arguments, check_out_folder, path_arg, positive_float


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "report",
        help="run the main job: proof, all cases for vdc/pid/rsmc, figures, C export -> report.md",
        description="Verify the stability proof, simulate cases 1-5 with vdc, pid and rsmc (shipped tuned "
        "gains), compare them in a table (Markdown and CSV) and figures, export the VDC controller to C "
        "and run its replay check; everything linked from DIR/report.md. Exit 0 when the proof holds and "
        "the export check passes, 1 otherwise.",
    )
    p.add_argument("--out", type=path_arg, default=Path("report"), help="report folder (default ./report)")
    p.add_argument("--retune", action="store_true", help="tune the three controllers first (minutes)")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="cut every case to its first DURATION seconds (a quick look)")
    p.add_argument("--no-export", action="store_true", help="skip the C export and its check")
    add_sensor_arguments(p, seed=False)
    add_reproducible_argument(p)
    from .common import add_cache_argument

    add_cache_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..report.writer import write_report
    from ..controllers.sensors import load_sensors

    check_out_folder(args.out)
    load_sensors(args.sensors)  # a bad profile is refused before anything runs
    r = write_report(args.out, retune=args.retune, duration=args.duration, export_c=not args.no_export,
                     progress=lambda s: print(s, flush=True), sensors=args.sensors,
                     timings=not args.reproducible)
    print(r.message)
    return 0 if r.proof_holds and r.export_passed in (True, None) else 1

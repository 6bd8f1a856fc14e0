"""``eha-design verify``: machine-check the stability proof of a VDC design."""

from __future__ import annotations

import argparse
import json


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "verify",
        help="machine-check the VDC stability proof of a design",
        description="Derive regressors, control and adaptation laws from the plant model and a "
        "design file, check the stability proof symbolically, and list the errata against the "
        "seed. Exit 0 when the proof holds, 1 when it fails, 2 on bad input.",
    )
    p.add_argument("--design", default=None,
                   help="design TOML file or built-in name (eha5 default, eha3)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..design import load_design
    from ..errata import compute_errata
    from ..report_verify import verification_dict, verification_text
    from ..verification import verify

    design = load_design(args.design)
    result = verify(design)
    errata = compute_errata(result)
    if args.json:
        print(json.dumps(verification_dict(result, errata), indent=2))
    else:
        print(verification_text(result, errata), end="")
    return 0 if result.holds else 1

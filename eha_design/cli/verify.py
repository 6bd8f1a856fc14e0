"""``eha-design verify``: machine-check the stability proof of a VDC design."""

from __future__ import annotations

import argparse
import json
import sys

from ..limits import MAX_VERIFY_BUDGET_S
from .common import positive_float

#: eha_design.vdc.deciding.DEFAULT_BUDGET (not imported here: the parser is built without SymPy;
#: tests/test_verification.py holds the two equal).
_DEFAULT_BUDGET_TEXT = "120"


def _budget(text: str) -> float:
    """A ``--budget`` in (0, a day]: the alarm timer overflows on 1e10 s (a traceback)."""
    value = positive_float(text)
    if value > MAX_VERIFY_BUDGET_S:
        raise argparse.ArgumentTypeError(f"{text!r} must be at most {MAX_VERIFY_BUDGET_S:g} s (a day)")
    return value


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "verify",
        help="machine-check the VDC stability proof of a design",
        description="Derive regressors, control and adaptation laws from the plant model and a "
        "design file, check the stability proof symbolically, and list the errata against the "
        "seed. Exit 0 when the proof holds, 1 when it fails or a step could not be decided within "
        "its time budget, 2 on bad input.",
    )
    p.add_argument("--design", default=None,
                   help="design TOML file or built-in name (eha5 default, eha3)")
    p.add_argument("--json", action="store_true", help="print one JSON object instead of the report")
    p.add_argument("--budget", type=_budget, default=None, metavar="SECONDS",
                   help="time each step of the proof may take before it fails as 'could not decide' "
                   f"(default {_DEFAULT_BUDGET_TEXT} s, at most {MAX_VERIFY_BUDGET_S:g} s; a good design "
                   "takes a few seconds in all)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..vdc.deciding import DEFAULT_BUDGET, Undecided, time_budget
    from ..vdc.design import load_design
    from ..vdc.errata import compute_errata
    from ..vdc.proof_report import verification_dict, verification_text
    from ..vdc.verification import verify

    budget = DEFAULT_BUDGET if args.budget is None else args.budget
    design = load_design(args.design)
    result = verify(design, budget=budget)
    # The errata compare the seed with the derivation (none when the laws could not be
    # derived); they simplify too, so they get a budget of their own.
    errata = []
    if result.derivation is not None:
        try:
            with time_budget(budget, "errata"):
                errata = compute_errata(result)
        except Undecided as exc:
            print(f"eha-design: note: {exc}; the errata are left out", file=sys.stderr)
    if args.json:
        print(json.dumps(verification_dict(result, errata), indent=2))
    else:
        print(verification_text(result, errata), end="")
    return 0 if result.holds else 1

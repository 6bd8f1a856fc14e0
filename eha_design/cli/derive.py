"""``eha-design derive``: write the derivation documents (Markdown + LaTeX) of a design."""

from __future__ import annotations

import argparse
from pathlib import Path


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "derive",
        help="write the model, decomposition, laws, proof and errata as Markdown with LaTeX",
        description="Derive the laws of a design, verify its proof and write the results as "
        "Markdown with LaTeX (index.md, model.md, decomposition.md, laws.md, proof.md, "
        "errata.md), generated from the engine. Exit 0 when the documents are written and the "
        "proof holds, 1 when they are written but the proof fails, 2 on bad input.",
    )
    p.add_argument("--out", default="derivations", metavar="DIR",
                   help="output folder (created if needed; default: derivations)")
    p.add_argument("--design", default=None,
                   help="design TOML file or built-in name (eha5 default, eha3)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..vdc.documents import render_derivations
    from ..vdc.design import load_design
    from .common import check_out_folder

    design = load_design(args.design)
    check_out_folder(Path(args.out))
    docs = render_derivations(design)
    for path in docs.write(args.out):
        print(path)
    if not docs.holds:
        print(f"eha-design derive: the stability proof of {docs.design!r} fails (see proof.md)")
    return 0 if docs.holds else 1

"""``eha-design bench``: print timings of the pipeline's long steps (asserts nothing)."""

from __future__ import annotations

import argparse
import os
import sys


def add(sub: argparse._SubParsersAction) -> None:
    from ..bench import BENCHMARKS, DEFAULT_BENCHMARKS

    p = sub.add_parser("bench", help="print benchmark timings",
                       description="Time the pipeline's steps (median of several runs) and print them.")
    p.add_argument("which", nargs="*", default=[], metavar="NAME",
                   help=f"benchmarks to run: {', '.join(BENCHMARKS)} (default: {' '.join(DEFAULT_BENCHMARKS)}; "
                   "the others take minutes: name them)")
    p.add_argument("--repeat", type=int, default=5, help="runs per benchmark (default 5)")
    from .common import add_cache_argument

    add_cache_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..bench import BENCHMARKS, DEFAULT_BENCHMARKS
    from ..errors import CaseError

    from ..limits import MAX_BENCH_REPEAT

    if not 1 <= args.repeat <= MAX_BENCH_REPEAT:
        raise CaseError(f"--repeat = {args.repeat} must be in [1, {MAX_BENCH_REPEAT}] (eha_design.limits.MAX_BENCH_REPEAT)")
    unknown = [w for w in args.which if w not in BENCHMARKS]
    if unknown:
        raise CaseError(f"unknown benchmark {unknown[0]!r} (known: {', '.join(BENCHMARKS)})")
    twice = next((w for k, w in enumerate(args.which) if w in args.which[:k]), None)
    if twice is not None:  # ("bench verify verify" ran it twice)
        raise CaseError(f"benchmark {twice!r} is named twice")
    print(f"machine: {os.cpu_count()} cores")
    failed = 0
    for name in args.which or list(DEFAULT_BENCHMARKS):
        try:
            print(BENCHMARKS[name](repeat=args.repeat).line(), flush=True)
        except RuntimeError as exc:  # a benchmarked command that failed: said, the others still run
            print(f"eha-design: {exc}", file=sys.stderr, flush=True)
            failed = 1
    return failed

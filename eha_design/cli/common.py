"""Argument types shared by the subcommands."""

from __future__ import annotations

import argparse
import math


def finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not math.isfinite(value):
        raise argparse.ArgumentTypeError(f"{text!r} is not a finite number")
    return value


def positive_float(text: str) -> float:
    value = finite_float(text)
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be positive")
    return value


def case_list(text: str) -> tuple[int, ...]:
    """``"1,3,4"`` -> ``(1, 3, 4)``; the case numbers themselves are checked by the cases module."""
    try:
        out = tuple(int(c) for c in text.split(",") if c.strip())
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of case numbers") from None
    if not out:
        raise argparse.ArgumentTypeError("no case given")
    return out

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


def controller_and_gains(name: str, gains_path, plant, derivatives: str | None):
    """The controller ``name`` and its gains: from ``gains_path`` (checked to be for ``name``)
    or the shipped ones for ``plant``. Gains tuned for one way of forming the VDC's
    derivatives run that way unless ``derivatives`` says otherwise.

    Returns ``(controller, gains, options)``, ``options`` the controller options used.
    """
    from ..controllers import get_controller, shipped_gains
    from ..errors import GainsError
    from ..gains import load_gains

    if gains_path is not None:
        gains = load_gains(gains_path)
        if gains.controller != name:
            raise GainsError(f"{gains_path}: gains are for controller {gains.controller!r}, not {name!r}")
    else:
        gains = shipped_gains(name, plant)
    derivatives = derivatives or gains.metadata.get("options", {}).get("derivatives")
    options = {"derivatives": derivatives} if derivatives is not None and name == "vdc" else {}
    return get_controller(name, **options), gains, options


def write_png(path, fig) -> None:
    """Save a matplotlib figure as PNG atomically and close it."""
    import io

    import matplotlib.pyplot as plt

    from ..io import atomic_write_bytes

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=110)
    plt.close(fig)
    atomic_write_bytes(path, buf.getvalue())

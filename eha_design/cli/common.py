"""Argument types shared by the subcommands."""

from __future__ import annotations

import argparse
import math
from pathlib import Path

from ..numeric.vdc_stored import DERIVATIVE_MODES


#: The controllers a command runs: :data:`eha_design.controllers.registry.KNOWN_NAMES`, spelled
#: here so that building the parser imports no NumPy (a test holds the two equal).
CONTROLLER_NAMES = ("vdc", "pid", "rsmc")
#: The observers a controller may read through: :data:`eha_design.controllers.gains.OBSERVERS`,
#: spelled here for the same reason (a test holds the two equal).
OBSERVER_NAMES = ("model",)


#: What to do about gains whose projection bounds miss the plant (a warning's last words).
BOUNDS_REMEDY = ("without --gains a plant file gets the starting-gain rule's, which bracket it; "
                 "eha-design tune --plant FILE tunes from those")
#: ... and when the gains are that rule's already: it scales li2018's bounds by each nominal
#: value's ratio to li2018's, which cannot reach a value of the other sign or zero (a plant
#: with F_s < F_c has F_sc < 0; seen: the warning pointed to the rule it came from).
RULE_BOUNDS_REMEDY = ("these are the starting-gain rule's, which scales li2018's bounds by each nominal value and "
                      "so cannot bracket one of the other sign or zero: give --gains FILE with a_*, b_* around it")


def bounds_remedy(origin) -> str:
    """What to do about projection bounds that miss the plant, for gains of ``origin``."""
    return RULE_BOUNDS_REMEDY if "starting-gain rule" in str(origin) else BOUNDS_REMEDY


def path_arg(text: str) -> Path:
    """A path option's value, refused when empty: ``--out ''`` (an unset shell variable) was
    the current folder, and a message then named ``.``, which the user never gave."""
    if not text.strip():
        raise argparse.ArgumentTypeError("is empty; give a path")
    return Path(text)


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


def _integer_from(text: str, lowest: int) -> int:
    """An integer >= ``lowest``, refused by the parser otherwise (its message names the option)."""
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
    if value < lowest:
        raise argparse.ArgumentTypeError(f"{text!r} must be an integer >= {lowest}")
    return value


def nonneg_int(text: str) -> int:
    """An integer >= 0 (a seed)."""
    return _integer_from(text, 0)


def positive_int(text: str) -> int:
    """An integer >= 1 (an iteration count)."""
    return _integer_from(text, 1)


def nonneg_float(text: str) -> float:
    value = finite_float(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be >= 0")
    return value


def share_float(text: str) -> float:
    """A number in [0, 1] (a share)."""
    value = finite_float(text)
    if not 0 <= value <= 1:
        raise argparse.ArgumentTypeError(f"{text!r} must be a number in [0, 1]")
    return value


def _number_list(text: str, convert, what: str) -> tuple:
    from ..limits import MAX_LIST_ITEMS

    words = [v.strip() for v in text.split(",")]
    if len(words) > 1 and not all(words):  # ("1,,2" ran 1 and 2: a value left out, most likely)
        raise argparse.ArgumentTypeError(f"{text!r} has an empty item")
    words = [w for w in words if w]
    if len(words) > MAX_LIST_ITEMS:
        raise argparse.ArgumentTypeError(f"{len(words)} values, more than {MAX_LIST_ITEMS} "
                                         "(eha_design.limits.MAX_LIST_ITEMS)")
    try:
        out = tuple(convert(v) for v in words)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a comma-separated list of {what}") from None
    if not out:
        raise argparse.ArgumentTypeError(f"no {what[:-1]} given")
    # A repeat is a typo, not a request: "--cases 1,1" tuned case 1 twice, at twice the cost.
    for j, v in enumerate(out):
        if v in out[:j]:
            first = words[out.index(v)]
            raise argparse.ArgumentTypeError(f"{words[j]} is given twice" if words[j] == first
                                             else f"{words[j]} repeats {first}")
    return out


def case_list(text: str) -> tuple[int, ...]:
    """``"1,3,4"`` -> ``(1, 3, 4)``; the case numbers themselves are checked by the cases module."""
    return _number_list(text, int, "case numbers")


def float_list(text: str) -> tuple[float, ...]:
    """``"10,20,30"`` -> ``(10.0, 20.0, 30.0)``; the values themselves are checked where used."""
    return _number_list(text, float, "numbers")


def positive_float_list(text: str) -> tuple[float, ...]:
    """A :func:`float_list` of finite numbers > 0 (weights)."""
    out = float_list(text)
    if not all(math.isfinite(v) and v > 0 for v in out):
        raise argparse.ArgumentTypeError(f"{text!r}: every value must be a finite number > 0")
    return out


def nonneg_float_list(text: str) -> tuple[float, ...]:
    """A :func:`float_list` of finite numbers >= 0."""
    out = float_list(text)
    if not all(math.isfinite(v) and v >= 0 for v in out):
        raise argparse.ArgumentTypeError(f"{text!r}: every value must be a finite number >= 0")
    return out


def add_comparison_arguments(p: argparse.ArgumentParser, compared: str) -> None:
    """The arguments of a command that holds a reference against a controller on a case:
    ``--case --duration --plant --controller --gains --derivatives``."""
    p.add_argument("--case", required=True, metavar="N", help="simulation case 1-5")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="cut the case to its first DURATION seconds (default: the whole case)")
    p.add_argument("--plant", default=None, help="plant TOML file or built-in name (default li2018)")
    p.add_argument("--controller", choices=CONTROLLER_NAMES, default="vdc",
                   help=f"the controller {compared} (default vdc)")
    p.add_argument("--gains", type=path_arg, default=None,
                   help="its gains file (default: the shipped tuned gains, or the starting-gain rule)")
    p.add_argument("--derivatives", choices=DERIVATIVE_MODES, default=None,
                   help="VDC: how the required values' rates are formed (default: the gains file's)")
    add_sensor_arguments(p)


def add_sensor_arguments(p: argparse.ArgumentParser, seed: bool = True) -> None:
    """``--sensors NAME|FILE`` (default ``typical``) and, with ``seed``, ``--noise-seed``."""
    from ..profiles import BUILTIN_PROFILES, DEFAULT_PROFILE

    p.add_argument("--sensors", default=DEFAULT_PROFILE, metavar="NAME|FILE",
                   help=f"sensor profile: {', '.join(BUILTIN_PROFILES)} or a TOML file (default "
                   f"{DEFAULT_PROFILE}: what a real EHA reads; ideal = every state exact, the proof's loop)")
    if seed:
        p.add_argument("--noise-seed", type=nonneg_int, default=0, metavar="S",
                       help="seed of the sensor noise (default 0; recorded in the outputs)")


def add_cache_argument(p: argparse.ArgumentParser) -> None:
    """``--no-cache``: compile and build without the on-disk cache (:mod:`eha_design.numeric.cache`;
    also ``EHA_DESIGN_NO_CACHE=1``). Read by :func:`eha_design.cli.main`."""
    p.add_argument("--no-cache", action="store_true",
                   help="do not read or write the cache of compiled code and built controllers "
                   "(compile into a temporary folder, removed at once)")


def add_reproducible_argument(p: argparse.ArgumentParser) -> None:
    """``--reproducible``: the files written carry no timing, so identical commands write
    byte-identical files (the timings are still printed)."""
    p.add_argument("--reproducible", action="store_true",
                   help="leave the timings out of the files written (identical commands then "
                   "write byte-identical files; the timings are still printed)")


#: The record each command that writes ``trajectory.csv`` and its figures leaves in its folder.
RUN_RECORDS = {"simulate": "metrics.json", "bound": "bound.json", "causal": "causal.json"}


def check_out_folder(out, option: str = "--out", command: str | None = None) -> None:
    """The folder ``option`` = ``out`` can take the outputs (a writable folder, or a path whose
    nearest existing parent is one): :func:`eha_design.io.check_output_folder`, checked
    before anything runs. ``None`` (no output asked for) passes. With ``command`` (one of
    :data:`RUN_RECORDS`), a folder that holds another of those commands' run is refused: they
    share file names, and a ``causal`` run replaced a 13-minute ``bound``'s trajectory and
    figures beside its ``bound.json``."""
    from pathlib import Path

    from ..errors import OutputError
    from ..io import check_output_folder

    if out is None:
        return
    check_output_folder(out, f"{option} {out}")
    for other, record in RUN_RECORDS.items():
        if command is not None and other != command and (Path(out) / record).is_file():
            raise OutputError(f"{option} {out}: holds a {other} run ({record}), whose trajectory.csv and figures "
                              f"this {command} would replace; give another folder")


def check_out_file(out, option: str = "--out") -> None:
    """The file ``option`` = ``out`` can be written (not a folder, its folder writable or
    creatable): :func:`eha_design.io.check_output_file`, checked before anything runs."""
    from ..io import check_output_file

    if out is not None:
        check_output_file(out, f"{option} {out}")


#: The files of :func:`write_comparison` besides its JSON.
COMPARISON_FILES = ("trajectory.csv", "error.png", "voltage_current.png")


def write_comparison(out, json_name: str, result: dict, pair, case, plant, title: str) -> list[str]:
    """Write a controller's run beside a reference run into ``out``: ``trajectory.csv`` (the
    reference, the last of ``pair``), ``error.png``, ``voltage_current.png`` and, last,
    ``json_name`` holding ``result``; as one set (:func:`eha_design.io.write_files`: an
    interrupted run into an earlier one's folder left a mix of both). Returns the names written."""
    import json

    from ..report import plots
    from ..io import write_files

    files = {
        "trajectory.csv": pair[-1][1].to_csv_text(),
        "error.png": png_bytes(plots.tracking_error_figure(pair, case.window_start, title)),
        "voltage_current.png": png_bytes(plots.voltage_current_figure(pair, plant.u_max, plant.i_max,
                                                                      f"case {case.number}")),
        json_name: json.dumps(result, indent=2) + "\n",
    }
    write_files(out, files)
    return [json_name, *COMPARISON_FILES]


def controller_and_gains(name: str, gains_path, plant, derivatives: str | None, sensors=None,
                         observer: str | None = None):
    """The controller ``name`` and its gains: from ``gains_path`` (checked to be for ``name``)
    or the shipped ones for ``plant``. Gains tuned for one way of forming the VDC's
    derivatives run that way unless ``derivatives`` says otherwise.

    ``sensors``: the profile the controller is built for (adds the estimators it needs).
    ``observer``: ``"model"`` reads the model observer's estimates
    (:mod:`eha_design.controllers.model_observer`); default: the gains file's ``options.observer``.

    Returns ``(controller, gains, options)``, ``options`` the controller options used.
    """
    from ..controllers import get_controller, shipped_gains
    from ..errors import GainsError
    from ..controllers.gains import build_options, load_gains

    if gains_path is not None:
        gains = load_gains(gains_path)
        if gains.controller != name:
            raise GainsError(f"{gains_path}: gains are for controller {gains.controller!r}, not {name!r}")
        other = made_for_another_plant(gains, plant)
        if other:
            import sys

            print(f"warning: {gains_path}: the gains were made for plant {other}, not {plant.source}: their tuning "
                  f"and margins are that plant's (eha-design tune --plant FILE makes gains for this one)",
                  file=sys.stderr)
    else:
        gains = shipped_gains(name, plant)
    options = build_options(gains, derivatives)
    observer = observer or gains.metadata.get("options", {}).get("observer")
    if observer is not None:
        options["observer"] = observer
    ctrl = get_controller(name, sensors=sensors, **options)
    if observer is not None:
        from ..controllers.model_observer import with_designed_gain

        gains = with_designed_gain(gains, plant, ctrl)
    return ctrl, gains, options


def made_for_another_plant(gains, plant) -> str | None:
    """The plant the gains file records (``plant``: a built-in name or a TOML file) when it
    differs from ``plant`` in its values; ``None`` when they agree or the file says nothing
    that can be read (a path that is gone is not a difference that can be shown)."""
    from ..errors import EHAInputError
    from ..plant.params import load_plant

    recorded = gains.metadata.get("plant")
    if not recorded:
        return None
    try:
        theirs = load_plant(recorded)
    except EHAInputError:
        return None
    return None if theirs == plant else str(recorded)


def png_bytes(fig) -> bytes:
    """A matplotlib figure as PNG, in memory; a pyplot figure is closed."""
    import io

    from ..report.plots import PNG_DPI

    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=PNG_DPI)
    if getattr(fig.canvas, "manager", None) is not None:  # a pyplot figure: release it
        import matplotlib.pyplot as plt

        plt.close(fig)
    return buf.getvalue()


def write_png(path, fig) -> None:
    """Save a matplotlib figure as PNG atomically and close it."""
    from ..io import atomic_write_bytes

    atomic_write_bytes(path, png_bytes(fig))

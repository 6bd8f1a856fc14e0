"""Exception types of eha_design.

Every error a user can provoke with bad input subclasses a built-in exception, so
that callers can catch ``ValueError`` without knowing this package, and the CLI can
turn any :class:`EHAInputError` into a one-line message and exit status 2.
"""

from __future__ import annotations

import os
import sys
import threading
from pathlib import Path

#: Set when the user interrupted the run (Ctrl-C, SIGTERM). Long work that calls into C++
#: (IPOPT), where the KeyboardInterrupt may be swallowed, checks it when control returns.
_INTERRUPTED = threading.Event()


def note_interrupt() -> None:
    """Record that the run was interrupted (the CLI's signal handlers call it)."""
    _INTERRUPTED.set()


def clear_interrupt() -> None:
    """Forget an earlier interrupt (a command starts uninterrupted, also in-process)."""
    _INTERRUPTED.clear()


def interrupted() -> bool:
    """Whether the run was interrupted (:func:`note_interrupt`)."""
    return _INTERRUPTED.is_set()


def unraisable_hook(info) -> None:
    """``sys.unraisablehook`` while a command runs. A signal that arrives while Python runs a
    finalizer (a weakref callback as matplotlib frees a figure) raises KeyboardInterrupt
    where it cannot propagate, and Python would print it with a traceback; it is noted
    (:func:`raise_interrupt`) and the CLI honours it when the command returns. Anything else
    is reported as Python reports it."""
    if isinstance(info.exc_value, KeyboardInterrupt):
        return
    sys.__unraisablehook__(info)


#: How long a signal that landed inside :func:`unraisable_hook` waits to be sent again [s].
REDELIVER_S = 0.01


def raise_interrupt(signum, frame) -> None:
    """The signal handler that stops a command (SIGINT, SIGTERM; in the CLI and in its forked
    children): the interrupt is noted and raised as KeyboardInterrupt where it lands.

    Except inside :func:`unraisable_hook`: raised there, Python prints "Exception ignored in
    sys.unraisablehook" and a traceback (seen in CI: a process group's Ctrl-C swallowed in a
    child's finalizer, then the parent's SIGTERM landing as the child's hook reported it).
    The signal is then sent again :data:`REDELIVER_S` later, once the hook has returned."""
    note_interrupt()
    f = frame
    while f is not None:
        if f.f_code is unraisable_hook.__code__:
            timer = threading.Timer(REDELIVER_S, os.kill, (os.getpid(), signum))
            timer.daemon = True
            timer.start()
            return
        f = f.f_back
    raise KeyboardInterrupt


class EHAInputError(Exception):
    """Base class of errors caused by the user's input (files, options, values)."""


class ParameterError(EHAInputError, ValueError):
    """A plant parameter (or parameter file) is missing, unknown or out of range."""


class GainsError(EHAInputError, ValueError):
    """A gains file or a gain value is malformed or out of range."""


class DesignError(EHAInputError, ValueError):
    """A VDC design file is malformed (unknown symbol, bad bounds, ...)."""


class CaseError(EHAInputError, ValueError):
    """An unknown simulation case or a bad case option."""


class ControllerError(EHAInputError, ValueError):
    """An unknown or unavailable controller, or a bad controller option."""


class OutputError(EHAInputError, ValueError):
    """An output path that cannot be written (a file where a folder is needed, a folder
    where a file is needed, a parent that is a file, a read-only folder)."""


def read_input_text(path: str | Path, what: str, error: type[EHAInputError]) -> str:
    """The text of a user's input file (``what``: "plant file", ...), or ``error`` with a
    one-line message naming the file: unreadable, or not UTF-8 text."""
    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"{path}: cannot read {what} ({exc.strerror})") from None
    except UnicodeDecodeError:
        raise error(f"{path}: not a text file (the {what} must be UTF-8)") from None


def parse_input_text(text: str, source: str | Path, what: str, error: type[EHAInputError],
                     fmt: str = "toml"):
    """``text`` of ``source`` parsed as ``fmt`` (``"toml"`` or ``"json"``), or ``error`` with a
    one-line message naming the file: not valid (with the key of the offending line, when it
    has one: tomllib's "Cannot overwrite a value" names only a line), or nested too deeply
    to parse (Python's recursion limit; no input of this package nests more than a few
    levels)."""
    import json
    import re
    import tomllib

    class _Twice(Exception):
        pass

    def _once(pairs):  # (JSON keeps the last of a key given twice, silently; TOML refuses it)
        seen = {}
        for k, v in pairs:
            if k in seen:
                raise _Twice(k)
            seen[k] = v
        return seen

    if text.startswith("\ufeff"):  # (an editor's "UTF-8 with BOM": "Invalid statement at line 1, column 1")
        raise error(f"{source}: starts with a byte-order mark (saved as UTF-8 with BOM); save it as plain UTF-8")
    try:
        return tomllib.loads(text) if fmt == "toml" else json.loads(text, object_pairs_hook=_once)
    except _Twice as exc:
        raise error(f"{source}: key {exc.args[0]!r} is given twice") from None
    except RecursionError:
        raise error(f"{source}: nested too deeply to be a {what}") from None
    except json.JSONDecodeError as exc:
        raise error(f"{source}: not valid JSON ({exc.msg} at line {exc.lineno}, column {exc.colno})") from None
    except tomllib.TOMLDecodeError as exc:
        where = re.search(r"at line (\d+)", str(exc))
        lines = text.splitlines()
        key = None
        if where and 0 < int(where.group(1)) <= len(lines):
            found = re.match(r"\s*([^=\[\]#\s][^=#]*?)\s*=", lines[int(where.group(1)) - 1])
            key = found.group(1) if found else None
        raise error(f"{source}: not valid TOML ({exc}" + (f"; key {key!r})" if key else ")")) from None

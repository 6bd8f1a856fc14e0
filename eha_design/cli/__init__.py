"""The ``eha-design`` command line. It drives the pipeline and computes nothing itself.

Exit status: 0 success, 1 a result that failed (a proof that does not hold, a diverged
run), 2 bad input (one-line message, no traceback).
"""

from __future__ import annotations

import sys
from typing import TYPE_CHECKING

from ..errors import EHAInputError, clear_interrupt, interrupted, raise_interrupt, unraisable_hook

if TYPE_CHECKING:
    import argparse
    from typing import Callable, Sequence


#: One module per subcommand (``eha_design.cli.<name>``), each exposing ``add(subparsers)``;
#: the modules import the heavy packages (SymPy, CasADi) only when their command runs.
SUBCOMMANDS = ("report", "verify", "derive", "simulate", "bench", "export", "tune", "bound", "causal",
               "montecarlo", "piston-mode", "stiffness", "bandwidth", "modes")


def _commands() -> list[Callable[[argparse._SubParsersAction], None]]:
    import importlib

    return [importlib.import_module(f"{__name__}.{name.replace('-', '_')}").add for name in SUBCOMMANDS]


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``eha-design`` with all subcommands."""
    # argparse (and re) only now: until main() runs, an interrupt is Python's traceback
    import argparse

    class OneLineParser(argparse.ArgumentParser):
        """Bad arguments are one line, like every other bad input (argparse prints the whole
        usage first), and point to the command's help."""

        def error(self, message: str):
            self.exit(2, f"{self.prog}: error: {message} (see {self.prog} --help)\n")

        def parse_args(self, args=None, namespace=None):
            # Arguments the command does not take are the command's error, pointing to its own
            # --help (argparse reports them from the top-level parser: "see eha-design --help").
            ns, extra = self.parse_known_args(args, namespace)
            if extra:
                commands = getattr(self, "commands", {})
                commands.get(getattr(ns, "command", None), self).error(f"unrecognized arguments: {' '.join(extra)}")
            return ns

    parser = OneLineParser(
        prog="eha-design",
        description="Adaptive Virtual Decomposition Control of electro-hydrostatic actuators: "
        "symbolic model, machine-checked stability proof, simulation, tuning, code export.",
    )
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for add in _commands():
        add(sub)
    parser.commands = sub.choices
    return parser


#: The exit status of an interrupted command (128 + SIGINT, as shells report it).
INTERRUPTED = 130
#: The exit status when the output's reader has gone (128 + SIGPIPE, as shells report it).
BROKEN_PIPE = 141


def _silence_stdout() -> None:
    import os

    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError):  # (a stdout without a file descriptor: a test's capture)
        pass


def run() -> None:
    """The ``eha-design`` command: :func:`main`'s status as the process's.

    After an interrupt the process ends at once (``os._exit``) once its output is flushed:
    what the command started is stopped by then and its files are whole, while the
    interpreter's shutdown runs the extensions' C++ destructors, which (seen once in the
    full suite, not reproduced in 80 tries) can call into Python after it is gone:
    "Fatal Python error: PyThreadState_Get ... finalizing", status -6 instead of 130, after
    "eha-design: interrupted" (only the main thread was running: no Python thread did it)."""
    import os

    rc = main()
    if rc == INTERRUPTED:
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(rc)
    sys.exit(rc)


def main(argv: Sequence[str] | None = None) -> int:
    """Run the CLI; returns the exit status."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        # SIGTERM ends the command like Ctrl-C: cleanups (temporary folders, atomic writes)
        # run. Noted as well: inside IPOPT's C++ the KeyboardInterrupt may be swallowed.
        # (SIGINT too, also where a parent started us with SIGINT ignored, as a background job)
        signal.signal(signal.SIGTERM, raise_interrupt)
        signal.signal(signal.SIGINT, raise_interrupt)
    clear_interrupt()
    previous_hook, sys.unraisablehook = sys.unraisablehook, unraisable_hook
    try:
        # the parser imports CasADi (~0.25 s): an interrupt then is an interrupt too
        args = build_parser().parse_args(argv)
        if getattr(args, "no_cache", False):
            from ..numeric.cache import disable

            disable()
        rc = int(args.func(args))
        if interrupted():  # an interrupt that landed in a finalizer (unraisable_hook): honoured now
            raise KeyboardInterrupt
        return rc
    except EHAInputError as exc:
        print(f"eha-design: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("eha-design: interrupted", file=sys.stderr)
        return INTERRUPTED
    except BrokenPipeError:
        # The reader of the output has gone (``| head``, a pager quit): nothing is left to
        # say to it. Further output goes nowhere, so that the interpreter's last flush at
        # exit does not fail again with a traceback; the status is the shell's for SIGPIPE.
        _silence_stdout()
        return BROKEN_PIPE
    except Exception:
        # CasADi turns a KeyboardInterrupt raised inside its C++ (a callback's construction,
        # a JIT compile) into a RuntimeError; after a noted interrupt it is the interrupt.
        if interrupted():
            print("eha-design: interrupted", file=sys.stderr)
            return INTERRUPTED
        raise
    finally:
        sys.unraisablehook = previous_hook


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())

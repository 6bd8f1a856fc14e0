"""The exported C library from Python, through ctypes (for closed-loop tests and benchmarks).

The struct layouts below mirror ``eha_vdc.h`` (sizes from the export's JSON description);
:class:`CController` checks them against the library's ``eha_vdc_sizeof_*`` on load, so a
drifted template cannot go unnoticed.
"""

from __future__ import annotations

import ctypes
import json
from pathlib import Path

import numpy as np

from .spec import PREFIX, ExportError


def _structs(sizes: dict) -> tuple[type, type]:
    class Params(ctypes.Structure):
        _fields_ = [("g", ctypes.c_double * sizes["ng"]), ("q", ctypes.c_double * sizes["nq"]),
                    ("Ts", ctypes.c_double)]

    class State(ctypes.Structure):
        _fields_ = [("c", ctypes.c_double * sizes["nc"]), ("c_init", ctypes.c_double * sizes["nc"]),
                    ("log", ctypes.c_double * sizes["nlog"]), ("u", ctypes.c_double),
                    ("fault", ctypes.c_uint), ("fault_latched", ctypes.c_uint),
                    ("n_steps", ctypes.c_ulong), ("n_faults", ctypes.c_ulong), ("initialized", ctypes.c_int),
                    ("prepared", ctypes.c_double * sizes["nprep"]), ("prepared_g", ctypes.c_double * sizes["ng"]),
                    ("prepared_q", ctypes.c_double * sizes["nq"])]

    return Params, State


class CController:
    """One controller instance of an exported C library (``lib<prefix>.so``).

    Parameters
    ----------
    directory : path
        The export (holds ``<prefix>_interface.json``).
    library : path
        The built shared library (:func:`eha_design.export.c.compile_program` with ``shared=True``).
    """

    def __init__(self, directory: str | Path, library: str | Path):
        directory = Path(directory)
        try:
            desc = json.loads((directory / f"{PREFIX}_interface.json").read_text())
        except (OSError, ValueError) as exc:
            raise ExportError(f"{directory}: no readable {PREFIX}_interface.json ({exc})") from None
        self.sizes = desc["sizes"]
        self.names = desc["signals"]
        Params, State = _structs(self.sizes)
        lib = ctypes.CDLL(str(Path(library).resolve()))
        dbl = ctypes.POINTER(ctypes.c_double)
        self._init = lib[f"{PREFIX}_init"]
        self._init.argtypes = [ctypes.POINTER(State), ctypes.POINTER(Params), dbl, dbl]
        self._step = lib[f"{PREFIX}_step"]
        self._step.argtypes = [ctypes.POINTER(State), ctypes.POINTER(Params), dbl, dbl, dbl]
        self._reset = lib[f"{PREFIX}_reset"]
        self._reset.argtypes = [ctypes.POINTER(State)]
        defaults = lib[f"{PREFIX}_params_default"]
        defaults.argtypes = [ctypes.POINTER(Params)]
        defaults.restype = None
        for name, struct in (("state", State), ("params", Params)):
            f = lib[f"{PREFIX}_sizeof_{name}"]
            f.restype = ctypes.c_ulong
            if f() != ctypes.sizeof(struct):
                raise ExportError(f"{library}: sizeof({PREFIX}_{name}) = {f()}, ctypes mirror has "
                                  f"{ctypes.sizeof(struct)}; the layouts disagree")
        self.params = Params()
        defaults(ctypes.byref(self.params))
        self.state = State()
        self._u = ctypes.c_double()
        self._lib = lib  # keep the library loaded while this object lives

    @staticmethod
    def _vec(x, n: int):
        a = np.ascontiguousarray(x, dtype=float)
        if a.shape != (n,):
            raise ValueError(f"expected {n} values, got shape {a.shape}")
        return a, a.ctypes.data_as(ctypes.POINTER(ctypes.c_double))

    def set_params(self, g=None, q=None) -> None:
        """Replace the gain and/or plant vectors."""
        for field, v, n in (("g", g, self.sizes["ng"]), ("q", q, self.sizes["nq"])):
            if v is not None:
                a, _ = self._vec(v, n)
                getattr(self.params, field)[:] = a.tolist()

    def init(self, y0, r0) -> int:
        """``eha_vdc_init``; returns its status."""
        y, py = self._vec(y0, self.sizes["ny"])
        r, pr = self._vec(r0, self.sizes["nr"])
        return self._init(ctypes.byref(self.state), ctypes.byref(self.params), py, pr)

    def step(self, y, r) -> tuple[int, float]:
        """``eha_vdc_step``: ``(status, u)``."""
        ya, py = self._vec(y, self.sizes["ny"])
        ra, pr = self._vec(r, self.sizes["nr"])
        status = self._step(ctypes.byref(self.state), ctypes.byref(self.params), py, pr, ctypes.byref(self._u))
        return status, self._u.value

    def reset(self) -> int:
        """``eha_vdc_reset``."""
        return self._reset(ctypes.byref(self.state))

    @property
    def c(self) -> np.ndarray:
        """The controller state (a copy)."""
        return np.array(self.state.c[:])

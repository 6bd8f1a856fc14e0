#!/usr/bin/env python3
"""The bad-input battery of issue 15: the ``eha-design`` command line tried as a new user
would, case by case, against the README's promises.

Standalone (stdlib only); not part of the package. Each case runs ``python3 -m eha_design
ARGV`` in a fresh temporary working directory, with ``PYTHONPATH`` = the tree under test
(``--tree``), a private cache folder and a private ``TMPDIR``, and checks:

* the exit status (2 bad input, 1 a result that failed, 0 success; a signalled run stops);
* bad input (exit 2): stderr is the one-line message ``eha-design: error: ...`` holding the
  case's words (the file, the key, the value); argparse's own refusals print their usage
  block first and then exactly one ``eha-design CMD: error: ...`` line, which counts as the
  one line (the usage block is argparse's convention, not a second message);
* no ``Traceback`` anywhere, no warning line on stderr;
* the working directory afterwards: every file that was there byte-identical, nothing new
  (except what a succeeding case may create), the private ``TMPDIR`` empty, no process of
  the run's session still alive;
* where ``quiet``: nothing on stdout (the input is refused before any work starts);
* a per-case timeout: a run that does not end in time has not held.

A case whose command or option does not exist in the tree is "n/a" there (the
``--help`` texts of the tree decide).

    python3 tools/battery.py --tree . --jobs 2 --out-dir /tmp/battery-results --label after
    python3 tools/battery.py --compare before.json after.json   # the before/after table
"""

from __future__ import annotations

import argparse
import dataclasses
import fnmatch
import hashlib
import itertools
import json
import os
import re
import shutil
import signal as _signal
import subprocess
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Callable

ROOT = Path(__file__).resolve().parents[1]
AS_ROOT = hasattr(os, "geteuid") and os.geteuid() == 0
#: As root a chmod-read-only folder does not stop a write; /sys (sysfs) takes no new file
#: or folder even from root, so it stands in for "a folder nothing can be written in".
UNWRITABLE_AS_ROOT = "/sys"
DIR = object()  #: a ``files`` value: an (empty) folder
READ_ONLY = object()  #: a ``files`` value: an empty folder made read-only (chmod 555) for the run


class NotApplicable(Exception):
    """The case cannot be staged on this tree (a mutation's target is not in its file)."""


@dataclasses.dataclass
class Interrupt:
    """Send ``sig`` once any of ``when`` holds: ``stdout:TEXT`` (a line of stdout holds
    TEXT; ``stderr:TEXT`` likewise), ``cwd:GLOB`` / ``tmp:GLOB`` (a path in the working directory / TMPDIR matches),
    ``child:NAME`` (a process of the run's session is named NAME), ``delay:S``."""
    sig: int
    when: tuple[str, ...]
    grace_s: float = 0.3


@dataclasses.dataclass
class Case:
    cls: str
    name: str
    argv: list[str]
    files: dict = dataclasses.field(default_factory=dict)
    expect: tuple[int, ...] = (2,)
    words: tuple[str, ...] = ()
    requires: tuple[str, ...] = ()
    creates: tuple[str, ...] = ()   #: fnmatch patterns of paths that may be new afterwards
    changes: tuple[str, ...] = ()   #: fnmatch patterns of files that may change
    quiet: bool = False
    timeout: float = 120.0
    interrupt: Interrupt | None = None
    setup: tuple[tuple[str, ...], ...] = ()  #: commands run before the case
    setup_ok: tuple[int, ...] = (0,)  #: the exit statuses a setup command may end with
    check: Callable | None = None   #: extra check(cwd, result) -> list of failures
    quick: bool = False
    fresh_cache: bool = False

    @property
    def id(self) -> str:
        return f"{self.cls}/{self.name}"


# --- contents built from the tree under test ---------------------------------------------------
def data(tree: Path, name: str) -> str:
    return (tree / "eha_design" / "data" / name).read_text()


def toml_set(text: str, key: str, value: str) -> str:
    new, n = re.subn(rf"^{re.escape(key)}\s*=[^#\n]*", f"{key} = {value} ", text, count=1, flags=re.M)
    if n != 1:
        raise NotApplicable(f"no key {key!r}")
    return new


def plant(key: str | None = None, value: str | None = None, extra: str = "", drop: str | None = None):
    def make(tree):
        text = data(tree, "li2018.toml")
        if key is not None:
            text = toml_set(text, key, value)
        if drop is not None:
            text = re.sub(rf"^{re.escape(drop)}\s*=.*\n", "", text, count=1, flags=re.M)
        return text + extra
    return make


_REMOVE = object()


def gains(name: str = "vdc_default.json", top: dict | None = None, raw: Callable | None = None, **changes):
    """A shipped gains file with ``changes`` to its gains (``_REMOVE`` drops one), ``top`` to its
    top-level keys; ``raw`` post-processes the JSON text."""
    def make(tree):
        d = json.loads(data(tree, name))
        for k, v in changes.items():
            if v is _REMOVE:
                d["gains"].pop(k, None)
            else:
                d["gains"][k] = v
        for k, v in (top or {}).items():
            if v is _REMOVE:
                d.pop(k, None)
            else:
                d[k] = v
        text = json.dumps(d, indent=2)
        return raw(text) if raw else text
    return make


def design(old: str, new: str, name: str = "design_eha5.toml"):
    def make(tree):
        text = data(tree, name)
        if old not in text:
            raise NotApplicable(f"{old!r} not in {name}")
        return text.replace(old, new, 1)
    return make


def sensors(old: str | None = None, new: str | None = None, extra: str = ""):
    def make(tree):
        path = tree / "eha_design" / "data" / "sensors_typical.toml"
        if not path.exists():
            raise NotApplicable("no sensors_typical.toml")
        text = path.read_text()
        if old is not None:
            if old.startswith("re:"):  # a regular expression (comments lie between a table's lines)
                text, n = re.subn(old[3:], new, text, count=1)
                if n != 1:
                    raise NotApplicable(f"{old!r} not in sensors_typical.toml")
            elif old not in text:
                raise NotApplicable(f"{old!r} not in sensors_typical.toml")
            else:
                text = text.replace(old, new, 1)
        return text + extra
    return make


RV = 'definition = "dx_ed + lambda*(x_ed - x_e)"'
SIM = ["simulate", "--case", "1", "--controller", "pid", "--duration", "0.05", "--out", "o"]
SIM_VDC = ["simulate", "--case", "1", "--controller", "vdc", "--duration", "0.05", "--out", "o"]
TUNE = ["tune", "--controller", "pid", "--cases", "1", "--horizon", "0.2", "--max-iter", "1", "--out", "g.json"]
MC = ["montecarlo", "--case", "1", "--controller", "pid", "--duration", "0.05", "--samples", "2", "--workers", "1",
      "--out", "mc"]
BOUND = ["bound", "--case", "1", "--controller", "pid", "--duration", "0.05", "--out", "b"]
CAUSAL = ["causal", "--case", "1", "--controller", "pid", "--duration", "0.05", "--out", "c"]
EXPORT = ["export", "--gains", "{data}/vdc_tuned.json", "--target", "c", "--duration", "0.01", "--out", "ex"]
BINARY = bytes([0x8a, 0xff, 0x00, 0xfe]) * 50
DEEP_TOML = "x = " + "[" * 100_000
DEEP_JSON = "[" * 100_000


# --- the classes --------------------------------------------------------------------------------
def _readers():
    """(label, argv with {f}, file name, the reader's kind, requires) of every input-file reader."""
    return [
        ("plant", SIM + ["--plant", "{f}"], "p.toml", "toml", ()),
        ("design", ["verify", "--design", "{f}"], "d.toml", "toml", ()),
        ("derive design", ["derive", "--design", "{f}", "--out", "dv"], "d.toml", "toml", ()),
        ("gains", SIM + ["--gains", "{f}"], "g.json", "json", ()),
        ("tune start", TUNE[:-2] + ["--start", "{f}", "--out", "new.json"], "s.json", "json", ()),
        ("export gains", ["export", "--gains", "{f}", "--target", "c", "--out", "ex"], "g.json", "json", ()),
        ("sensors", SIM + ["--sensors", "{f}"], "s.toml", "toml", ("simulate --sensors",)),
        ("spread", MC + ["--spread", "{f}"], "sp.toml", "toml", ("montecarlo --spread",)),
    ]


def malformed_files() -> list[Case]:
    cases = []
    for label, argv, fname, kind, req in _readers():
        bodies = {
            "binary": BINARY,
            "empty": "",  # (not for sensors: an empty profile is the ideal one, every table defaulted)
            "truncated": ("m_e = " if kind == "toml" else '{"controller": "pid", "gains": {'),
            "deep nesting": DEEP_TOML if kind == "toml" else DEEP_JSON,
            "wrong top-level type": ("x = 1\n" if kind == "toml" else "[1, 2, 3]"),
        }
        if kind == "toml":
            bodies["duplicate key"] = "a = 1\nb = 2\na = 3\n"
        if label == "sensors":
            del bodies["empty"]
        for what, body in bodies.items():
            words = ("{f}", "a") if what == "duplicate key" else ("{f}",)
            cases.append(Case("malformed-files", f"{label}: {what}", [a.replace("{f}", fname) for a in argv],
                              {fname: body}, words=tuple(w.replace("{f}", fname) for w in words), requires=req,
                              quiet=True, quick=what in ("binary", "deep nesting")))
        cases.append(Case("malformed-files", f"{label}: missing file", [a.replace("{f}", "nope" + fname[-5:])
                                                                         for a in argv],
                          words=("nope" + fname[-5:],), requires=req, quiet=True))
        cases.append(Case("malformed-files", f"{label}: a folder", [a.replace("{f}", "fold") for a in argv],
                          {"fold": DIR}, words=("fold",), requires=req, quiet=True))
    # the duplicate key of a real plant file names the key
    cases.append(Case("malformed-files", "plant: duplicate m_e", SIM + ["--plant", "p.toml"],
                      {"p.toml": plant(extra="m_e = 5.0\n")}, words=("p.toml", "m_e"), quiet=True, quick=True))
    return cases


def unknown_keys() -> list[Case]:
    c = "unknown-keys"
    return [
        Case(c, "plant key", SIM + ["--plant", "p.toml"], {"p.toml": plant(extra="m_ee = 30.0\n")},
             words=("p.toml", "m_ee"), quiet=True, quick=True),
        Case(c, "plant table", SIM + ["--plant", "p.toml"], {"p.toml": plant(extra="[extra]\nm_e = 3.0\n")},
             words=("p.toml", "extra"), quiet=True),
        Case(c, "plant key missing", SIM + ["--plant", "p.toml"], {"p.toml": plant(drop="m_e")},
             words=("p.toml", "m_e"), quiet=True),
        Case(c, "gain name", SIM + ["--gains", "g.json"], {"g.json": gains("pid_default.json", k99=1.0)},
             words=("g.json", "k99"), quiet=True, quick=True),
        Case(c, "gains top-level key", SIM + ["--gains", "g.json"],
             {"g.json": gains("pid_default.json", top={"gainz": {}})}, words=("g.json", "gainz"), quiet=True),
        Case(c, "gains unknown controller", SIM + ["--gains", "g.json"],
             {"g.json": gains("pid_default.json", top={"controller": "lqr"})}, words=("g.json", "lqr"), quiet=True),
        Case(c, "gains for another controller", SIM + ["--gains", "g.json"], {"g.json": gains("vdc_default.json")},
             words=("g.json", "vdc"), quiet=True),
        Case(c, "design top-level key", ["verify", "--design", "d.toml"],
             {"d.toml": design('name = "eha5"', 'name = "eha5"\ncolour = "red"')}, words=("d.toml", "colour"),
             quiet=True, quick=True),
        Case(c, "design subsystem field", ["verify", "--design", "d.toml"],
             {"d.toml": design('local_gain = "k1"', 'local_gain = "k1"\nspeed = "fast"')}, words=("d.toml", "speed"),
             quiet=True),
        Case(c, "design unknown built-in", ["verify", "--design", "eha9"], words=("eha9",), quiet=True),
        Case(c, "sensors unknown signal", SIM + ["--sensors", "s.toml"],
             {"s.toml": sensors(extra="\n[z_e]\nmeasured = true\n")}, words=("s.toml", "z_e"),
             requires=("simulate --sensors",), quiet=True, quick=True),
        Case(c, "sensors unknown field", SIM + ["--sensors", "s.toml"],
             {"s.toml": sensors("[w_e]\n", "[w_e]\nnoize = 1.0\n")}, words=("s.toml", "noize"),
             requires=("simulate --sensors",), quiet=True),
        Case(c, "sensors unknown built-in", SIM + ["--sensors", "perfect"], words=("perfect",),
             requires=("simulate --sensors",), quiet=True),
        Case(c, "spread unknown parameter", MC + ["--spread", "sp.toml"],
             {"sp.toml": "[m_q]\ndist = \"uniform\"\nrel = 0.1\n"}, words=("sp.toml", "m_q"),
             requires=("montecarlo --spread",), quiet=True),
        Case(c, "spread unknown distribution", MC + ["--spread", "sp.toml"],
             {"sp.toml": "[m_e]\ndist = \"cauchy\"\nrel = 0.1\n"}, words=("sp.toml", "cauchy"),
             requires=("montecarlo --spread",), quiet=True),
        Case(c, "plant unknown built-in", SIM + ["--plant", "li2019"], words=("li2019",), quiet=True),
    ]


def non_finite() -> list[Case]:
    c = "non-finite"
    cases = []
    for key in ("m_e", "E_e", "b_p"):
        for v in ("nan", "inf", "-inf", '"nan"', '"inf"'):
            cases.append(Case(c, f"plant {key} = {v}", SIM + ["--plant", "p.toml"], {"p.toml": plant(key, v)},
                              words=("p.toml", key), quiet=True, quick=(key, v) == ("m_e", "nan")))
    for raw, label in (("NaN", "NaN"), ("Infinity", "Infinity"), ("-Infinity", "-Infinity"), ('"nan"', "string nan"),
                       ("1e999", "1e999")):
        cases.append(Case(c, f"gains Kp_x = {label}", SIM + ["--gains", "g.json"],
                          {"g.json": gains("pid_default.json", raw=lambda t, r=raw: re.sub(
                              r'("Kp_x": )[^,\n]*', lambda m: m.group(1) + r, t))},
                          words=("g.json", "Kp_x"), quiet=True, quick=label == "NaN"))
    for v in ("nan", "inf"):
        cases.append(Case(c, f"sensors noise = {v}", SIM + ["--sensors", "s.toml"],
                          {"s.toml": sensors("noise = 0.1 ", f"noise = {v} ")}, words=("s.toml", "noise"),
                          requires=("simulate --sensors",), quiet=True))
    cases.append(Case(c, "design bounds nan", ["verify", "--design", "d.toml"],
                      {"d.toml": design("bounds = [10.0, 100.0]", "bounds = [nan, 100.0]")},
                      words=("d.toml", "m_e"), quiet=True))
    cases.append(Case(c, "design k = inf", ["verify", "--design", "d.toml"],
                      {"d.toml": design("k = 3e+00", "k = inf")}, words=("d.toml", "inf"), quiet=True))
    for opt, v, cmd in (("--duration", "nan", ["simulate"]), ("--duration", "inf", ["simulate"]),
                        ("--voltage", "nan", ["simulate"]), ("--voltage", "-inf", ["simulate"]),
                        ("--duration", "nan", SIM[:-2]), ("--horizon", "nan", TUNE),
                        ("--increment-weight", "nan", TUNE), ("--at-limit-max", "inf", TUNE),
                        ("--budget", "nan", ["verify"]), ("--window-start", "nan", BOUND),
                        ("--rho", "nan", CAUSAL)):
        req = (f"{cmd[0]} {opt}",)
        label = cmd[0] + (" --case 1" if "--case" in cmd else "")
        # "--opt=-inf": a separate "-inf" is taken by argparse for an option, not a value
        cases.append(Case(c, f"{label} {opt} {v}", [*cmd, f"{opt}={v}"], words=(opt.lstrip("-").split("-")[0], v),
                          requires=req, quiet=True, quick=opt == "--duration" and v == "nan" and len(cmd) == 1))
    return cases


#: Plant parameters that must be positive, and those that must not be negative.
POSITIVE = ("R_e", "L_e", "K_e", "K_m", "J_m", "V_p", "A_e", "V_e", "E_e", "m_e", "alpha", "beta", "m_p",
            "u_max", "i_max", "P_max", "stroke")
NONNEG = ("B_m", "C_el", "B_e", "F_c", "K_vis")


def nonpositive_physical() -> list[Case]:
    c = "nonpositive-physical"
    cases = []
    for key in POSITIVE:
        for v in ("0.0", "-1.0"):
            cases.append(Case(c, f"plant {key} = {v}", SIM + ["--plant", "p.toml"], {"p.toml": plant(key, v)},
                              words=("p.toml", f"{key} = {v}"), quiet=True, quick=key in ("m_e", "E_e") and v == "0.0"))
    for key in NONNEG:
        cases.append(Case(c, f"plant {key} = -1.0", SIM + ["--plant", "p.toml"], {"p.toml": plant(key, "-1.0")},
                          words=("p.toml", f"{key} = -1.0"), quiet=True))
    cases.append(Case(c, "plant b_n > b_p", SIM + ["--plant", "p.toml"],
                      {"p.toml": lambda t: toml_set(plant("b_n", "1.0")(t), "b_p", "0.5")},
                      words=("p.toml", "b_n"), quiet=True))
    for cmd, extra in (("tune", TUNE + ["--plant", "p.toml"]), ("export", EXPORT + ["--plant", "p.toml"]),
                       ("montecarlo", MC + ["--plant", "p.toml"]), ("bound", BOUND + ["--plant", "p.toml"])):
        cases.append(Case(c, f"{cmd}: plant m_e = -1.0", extra, {"p.toml": plant("m_e", "-1.0")},
                          words=("p.toml", "m_e = -1.0"), requires=(f"{cmd} --plant",), quiet=True))
    cases.append(Case(c, "sensors noise = -1", SIM + ["--sensors", "s.toml"],
                      {"s.toml": sensors("noise = 0.1 ", "noise = -1.0 ")}, words=("s.toml", "noise", "-1.0"),
                      requires=("simulate --sensors",), quiet=True))
    return cases


def absurd_plants() -> list[Case]:
    """Well-formed plants far outside any EHA. The starting-gain rules and the model fail on
    them, or not: either the plant is refused (exit 2, one line naming the plant file and the
    key), or the run ends and reports (0, flagged on stderr when it saturates or chatters; 1
    when it diverged); never a traceback or a Python warning. The issue's own cases
    (PID on m_e = 1e12, VDC on E_e = 1e300) must be refused as bad input."""
    c = "absurd-plants"
    cases = []
    for ctrl, key, v, strict in (("pid", "m_e", "1e12", True), ("vdc", "E_e", "1e300", True),
                                 ("vdc", "E_e", "1e-300", True), ("rsmc", "J_m", "1e300", True),
                                 ("vdc", "m_e", "1e12", False), ("rsmc", "m_e", "1e12", False),
                                 ("pid", "E_e", "1e300", False), ("pid", "R_e", "1e-300", False),
                                 ("vdc", "L_e", "1e300", False), ("pid", "V_e", "1e-300", False),
                                 ("rsmc", "A_e", "1e300", False), ("vdc", "K_m", "1e-300", False)):
        argv = ["simulate", "--case", "1", "--controller", ctrl, "--duration", "0.05", "--plant", "p.toml",
                "--out", "o"]
        cases.append(Case(c, f"simulate {ctrl} {key} = {v}", argv, {"p.toml": plant(key, v)},
                          expect=(2,) if strict else (0, 1, 2), words=("p.toml", key), quick=strict and ctrl == "pid",
                          creates=() if strict else ("o", "o/*")))
    for ctrl, key, v in (("pid", "m_e", "1e12"), ("vdc", "E_e", "1e300"), ("rsmc", "J_m", "1e300")):
        cases.append(Case(c, f"tune {ctrl} {key} = {v}", TUNE[:1] + ["--controller", ctrl] + TUNE[3:] +
                          ["--plant", "p.toml"], {"p.toml": plant(key, v), "g.json": "the previous result\n"},
                          words=("p.toml", key), quiet=True))
    cases.append(Case(c, "open loop E_e = 1e300", ["simulate", "--duration", "0.01", "--plant", "p.toml"],
                      {"p.toml": plant("E_e", "1e300")}, expect=(0, 1, 2), words=("p.toml", "E_e")))
    cases.append(Case(c, "export vdc E_e = 1e300", EXPORT + ["--plant", "p.toml"], {"p.toml": plant("E_e", "1e300")},
                      expect=(1, 2), words=("p.toml", "E_e"), creates=("ex", "ex/*", "ex/**")))
    return cases


PROJ = {"a_m_e": 100.0, "b_m_e": 10.0}


def bad_gains() -> list[Case]:
    c = "bad-gains"
    V = SIM_VDC + ["--gains", "g.json"]
    cases = [
        Case(c, "a_m_e > b_m_e", V, {"g.json": gains("vdc_tuned.json", **PROJ)},
             words=("g.json", "a_m_e = 100.0", "b_m_e = 10.0"), quiet=True, quick=True),
        Case(c, "a_C_h > b_C_h", V, {"g.json": gains("vdc_tuned.json", a_C_h=1e-12, b_C_h=1e-13)},
             words=("g.json", "a_C_h"), quiet=True),
        Case(c, "a_R_e = b_R_e", V, {"g.json": gains("vdc_tuned.json", a_R_e=0.3, b_R_e=0.3)},
             words=("g.json", "a_R_e"), quiet=True),
        Case(c, "export: a_m_e > b_m_e", ["export", "--gains", "g.json", "--target", "c", "--out", "ex"],
             {"g.json": gains("vdc_tuned.json", **PROJ)}, words=("g.json", "a_m_e"), quiet=True),
        Case(c, "tune start: a_m_e > b_m_e", ["tune", "--controller", "vdc", "--cases", "1", "--horizon", "0.2",
                                              "--max-iter", "1", "--start", "g.json", "--out", "new.json"],
             {"g.json": gains("vdc_tuned.json", **PROJ)}, words=("g.json", "a_m_e"), quiet=True),
        Case(c, "missing k1", V, {"g.json": gains("vdc_default.json", k1=_REMOVE)}, words=("g.json", "k1"),
             quiet=True),
        Case(c, "missing Kp_x", SIM + ["--gains", "g.json"], {"g.json": gains("pid_default.json", Kp_x=_REMOVE)},
             words=("g.json", "Kp_x"), quiet=True),
        Case(c, "no gains table", SIM + ["--gains", "g.json"], {"g.json": '{"controller": "pid"}'},
             words=("g.json", "gains"), quiet=True),
        Case(c, "gains a list", SIM + ["--gains", "g.json"], {"g.json": '{"controller": "pid", "gains": [1, 2]}'},
             words=("g.json", "gains"), quiet=True),
        Case(c, "gain a string", SIM + ["--gains", "g.json"], {"g.json": gains("pid_default.json", Kp_x="abc")},
             words=("g.json", "Kp_x"), quiet=True),
        Case(c, "gain a bool", SIM + ["--gains", "g.json"], {"g.json": gains("pid_default.json", Kp_x=True)},
             words=("g.json", "Kp_x"), quiet=True),
        Case(c, "gain negative", SIM + ["--gains", "g.json"], {"g.json": gains("pid_default.json", Kp_x=-1.0)},
             words=("g.json", "Kp_x", "-1.0"), quiet=True),
        Case(c, "lambda zero", V, {"g.json": gains("vdc_default.json", **{"lambda": 0.0})},
             words=("g.json", "lambda"), quiet=True),
        Case(c, "k1 negative", V, {"g.json": gains("vdc_default.json", k1=-3000.0)}, words=("g.json", "k1"),
             quiet=True),
        Case(c, "options.derivatives bogus", V, {"g.json": gains("vdc_tuned.json", top={"options": {
            "derivatives": "bogus"}})}, words=("g.json", "derivatives", "bogus"), quiet=True, quick=True),
        Case(c, "options not a table", V, {"g.json": gains("vdc_tuned.json", top={"options": "filter"})},
             words=("g.json", "options"), quiet=True),
        Case(c, "controller not a string", SIM + ["--gains", "g.json"],
             {"g.json": gains("pid_default.json", top={"controller": 3})}, words=("g.json", "controller"), quiet=True),
        Case(c, "export rsmc gains", ["export", "--gains", "{data}/rsmc_tuned.json", "--target", "c", "--out", "ex"],
             words=("rsmc",), quiet=True),
        Case(c, "export target bogus", ["export", "--gains", "{data}/vdc_tuned.json", "--target", "fortran",
                                        "--out", "ex"], words=("fortran",), quiet=True),
    ]
    for ctrl, name in (("pid", "pid_default.json"), ("vdc", "vdc_default.json"), ("rsmc", "rsmc_default.json")):
        def huge(tree, name=name):
            d = json.loads(data(tree, name))
            d["gains"] = {k: 1e30 for k in d["gains"]}
            return json.dumps(d)
        cases.append(Case(c, f"tune {ctrl} from all gains 1e30", ["tune", "--controller", ctrl, "--cases", "1",
                                                                  "--horizon", "0.2", "--max-iter", "2", "--start",
                                                                  "start.json", "--out", "g.json"],
                          {"start.json": huge, "g.json": "the previous result\n"}, words=("start.json",), quiet=True,
                          quick=ctrl == "pid"))
    return cases


def bad_designs() -> list[Case]:
    """Bad VDC design files: refused at once (exit 2, the file named), never a long run. The
    timeout is tight: a design is checked in seconds; the issue saw 21 min and 94-169 s."""
    c = "bad-designs"
    D = ["verify", "--design", "d.toml"]
    BAL = '"A_e*P_e - B_e*v_e - F_e - F_f"'

    def case(name, old, new, words, quick=False, argv=D, fname="design_eha5.toml"):
        return Case(c, name, argv, {"d.toml": design(old, new, fname)}, words=("d.toml", *words), quiet=True,
                    timeout=60.0, quick=quick)

    def mismatch(name, old, new, subsystem, argv=D, fname="design_eha5.toml", quick=False):
        # well-formed, but not the plant: the proof fails at the balance (exit 1), at once
        return Case(c, name, argv, {"d.toml": design(old, new, fname)}, expect=(1,), timeout=60.0, quick=quick,
                    words=(f"subsystem '{subsystem}' differ from the plant model",) if argv is D else ("fails",),
                    creates=("dv", "dv/*"))

    return [
        case("control_input unknown", 'control_input = "u_e"', 'control_input = "zz"', ("control_input", "zz"),
             quick=True),
        case("control_input a number", 'control_input = "u_e"', "control_input = 3", ("control_input",)),
        case("huge power 0*9**9**9", BAL, '"A_e*P_e - B_e*v_e - F_e - F_f + 0*9**9**9"', ("9**9**9",), quick=True),
        case("huge power 2**2**2**2**2**2", BAL, '"A_e*P_e - B_e*v_e - F_e - F_f + 0*2**2**2**2**2**2"', ("**",)),
        case("symbol to a huge power", BAL, '"A_e*P_e - B_e*v_e - F_e - F_f + 0*v_e**99999999"', ("99999999",)),
        case("huge factorial", BAL, '"A_e*P_e - B_e*v_e - F_e - F_f + 0*factorial(10**9)"', ("factorial",)),
        case("deeply nested expression", BAL, '"' + "(" * 5000 + "A_e*P_e" + ")" * 5000 + ' - B_e*v_e - F_e - F_f"',
             ("dynamics",)),
        case("very long expression", BAL, '"A_e*P_e - B_e*v_e - F_e - F_f' + " + 0*v_e" * 20000 + '"',
             ("dynamics",)),
        case("syntax error", BAL, '"A_e*P_e - B_e*v_e - F_e - F_f -"', ("dynamics",), quick=True),
        case("unknown symbol", BAL, '"A_e*P_e - B_e*v_e - F_e - F_f - Q_zz"', ("Q_zz",)),
        case("python code", BAL, '"__import__(\'os\').getcwd()"', ("dynamics",)),
        case("lambda expression", BAL, '"(lambda: 1)()"', ("dynamics",)),
        case("attribute access", BAL, '"A_e.__class__"', ("dynamics",)),
        mismatch("mismatched balance (friction dropped)", BAL, '"A_e*P_e - B_e*v_e - F_e"', "actuator", quick=True),
        mismatch("mismatched balance (sign)", BAL, '"A_e*P_e + B_e*v_e - F_e - F_f"', "actuator"),
        mismatch("mismatched balance (inertia)", 'inertia = "m_e"', 'inertia = "2*m_e"', "actuator"),
        mismatch("mismatched balance (eha3)", "C_el*P_e", "C_el*P_e*P_e", "cylinder", fname="design_eha3.toml"),
        case("flow unknown", 'flow = "v_e"', 'flow = "v_q"', ("v_q",)),
        case("flow missing", 'flow = "v_e"\n', "", ("flow",)),
        case("bounds a > b", "bounds = [10.0, 100.0]", "bounds = [100.0, 10.0]", ("m_e",)),
        case("bounds not a pair", "bounds = [10.0, 100.0]", "bounds = [10.0]", ("actuator", "bounds", "[10.0]")),
        case("update gain negative", "k = 3e+00", "k = -3e+00", ("m_e",)),
        case("correction gain zero", "c = 9e-02", "c = 0.0", ("m_e",)),
        case("local gain unknown symbol", 'local_gain = "k1"', 'local_gain = "kq"', ("kq",)),
        case("required velocity syntax", RV, 'definition = "dx_ed + lambda*(x_ed - "', ("definition",)),
        case("no subsystem", "[[subsystem]]", "[[subsystemz]]", ("subsystem",)),
        case("derive: huge power", BAL, '"A_e*P_e - B_e*v_e - F_e - F_f + 0*9**9**9"', ("9**9**9",),
             argv=["derive", "--design", "d.toml", "--out", "dv"]),
        mismatch("derive: mismatched balance", BAL, '"A_e*P_e - B_e*v_e - F_e"', "actuator",
                 argv=["derive", "--design", "d.toml", "--out", "dv"]),
    ]


def bad_sensors() -> list[Case]:
    c = "bad-sensors"
    R = ("simulate --sensors",)

    def case(name, old, new, words, extra="", argv=None, req=R, quick=False):
        return Case(c, name, argv or SIM + ["--sensors", "s.toml"], {"s.toml": sensors(old, new, extra)},
                    words=("s.toml", *words), requires=req, quiet=True, quick=quick)

    return [
        case("negative noise", "noise = 0.1 ", "noise = -0.1 ", ("noise", "-0.1"), quick=True),
        case("negative quantum", "quantum = 1e-6", "quantum = -1e-6", ("quantum",)),
        case("bias a string", "[w_e]\n", '[w_e]\nbias = "big"\n', ("bias",)),
        case("lowpass negative", "lowpass_hz = 3000.0", "lowpass_hz = -5.0", ("lowpass_hz",)),
        case("noise a string", "noise = 0.1 ", 'noise = "abc" ', ("noise",)),
        case("measured a string", r"re:(\[v_e\][^\[]*?)measured = false", r'\1measured = "no"', ("measured",)),
        case("unknown signal", None, None, ("q_e",), extra="\n[q_e]\nmeasured = true\n", quick=True),
        case("non-integer delay", "delay = 1", "delay = 1.5", ("delay", "1.5"), quick=True),
        case("negative delay", "delay = 1", "delay = -1", ("delay", "-1")),
        case("huge delay", "delay = 1", "delay = 1000000000", ("delay",)),
        case("delay a string", "delay = 1", 'delay = "one"', ("delay",)),
        Case(c, "signal not a table", SIM + ["--sensors", "s.toml"], {"s.toml": "delay = 1\nw_e = 3\n"},
             words=("s.toml", "w_e"), requires=R, quiet=True),
        case("position not measured", r"re:(\[x_e\][^\[]*?)measured = true", r"\1measured = false", ("x_e",)),
        case("tune: negative noise", "noise = 0.1 ", "noise = -0.1 ", ("noise",),
             argv=TUNE + ["--sensors", "s.toml"], req=("tune --sensors",)),
        case("montecarlo: non-integer delay", "delay = 1", "delay = 1.5", ("delay",),
             argv=MC + ["--sensors", "s.toml"], req=("montecarlo --sensors",)),
        case("report: negative noise", "noise = 0.1 ", "noise = -0.1 ", ("noise",),
             argv=["report", "--duration", "0.05", "--no-export", "--out", "rep", "--sensors", "s.toml"],
             req=("report --sensors",)),
        Case(c, "noise seed negative", SIM + ["--noise-seed", "-1"], words=("seed", "-1"),
             requires=("simulate --noise-seed",), quiet=True),
        Case(c, "noise seed not a number", SIM + ["--noise-seed", "x"], words=("noise-seed",),
             requires=("simulate --noise-seed",), quiet=True),
    ]


def bad_arguments() -> list[Case]:
    """Case numbers and counts beyond what the commands take (the bounds of eha_design.limits)."""
    c = "bad-arguments"
    cases = []
    for cmd, base in (("simulate", ["simulate", "--controller", "pid", "--out", "o", "--case"]),
                      ("bound", ["bound", "--controller", "pid", "--out", "b", "--case"]),
                      ("causal", ["causal", "--controller", "pid", "--out", "c", "--case"]),
                      ("montecarlo", MC[:1] + MC[3:] + ["--case"])):
        for v in ("0", "6", "abc", "-1", "1.5", ""):
            cases.append(Case(c, f"{cmd} --case {v!r}", base + [v], words=("case", v), requires=(cmd,), quiet=True,
                              quick=cmd == "simulate" and v in ("0", "abc")))
    for cmd, v in (("tune", "0"), ("tune", "1,9"), ("tune", ""), ("tune", "a,b"), ("export", "7")):
        base = TUNE if cmd == "tune" else EXPORT
        cases.append(Case(c, f"{cmd} --cases {v!r}", base + ["--cases", v], words=("case",), quiet=True))
    for v in ("-1", "0", "1e9", "61", "abc"):
        shown = "1000000000" if v == "1e9" else v  # named as parsed: 1000000000.0
        cases.append(Case(c, f"open loop --duration {v}", ["simulate", "--duration", v, "--csv", "t.csv"],
                          words=("duration", shown), quiet=True, quick=v == "1e9"))
    for v in ("-1", "0", "1e9", "abc"):
        shown = "1000000000" if v == "1e9" else v
        cases.append(Case(c, f"case --duration {v}", SIM[:-4] + ["--duration", v, "--out", "o"],
                          words=("duration", shown), quiet=True, quick=v == "1e9"))
    cases.append(Case(c, "case --duration beyond the case", SIM[:-4] + ["--duration", "100", "--out", "o"],
                      words=("duration", "100"), quiet=True))
    for opt, v in (("--max-iter", "0"), ("--max-iter", "-1"), ("--max-iter", "1001"), ("--max-iter", "1e3"),
                   ("--robust", "-1"), ("--robust", "17"), ("--noise-seeds", "0"), ("--noise-seeds", "17"),
                   ("--validation-seeds", "0"), ("--validation-seeds", "17"),
                   ("--min-damping", "1.5"), ("--min-damping", "-0.1"), ("--min-damping", "nan"),
                   ("--horizon", "-1"), ("--short-horizon", "-1"), ("--increment-weight", "-1"),
                   ("--at-limit-max", "-0.5"), ("--at-limit-max", "2")):
        i = TUNE.index(opt) if opt in TUNE else None
        argv = TUNE[:i] + TUNE[i + 2:] if i is not None else list(TUNE)
        shown = "1000000000" if v == "1e9" else v
        cases.append(Case(c, f"tune {opt} {v}", argv + [opt, v], words=(opt.lstrip("-").split("-")[0], shown),
                          requires=(f"tune {opt}",), quiet=True, quick=(opt, v) == ("--max-iter", "1001")))
    for opt, v in (("--samples", "0"), ("--samples", "-1"), ("--samples", "100001"), ("--samples", "abc"),
                   ("--workers", "0"), ("--workers", "65"), ("--chunk", "0"), ("--chunk", "257"),
                   ("--seed", "-1")):
        i = MC.index(opt) if opt in MC else None
        argv = MC[:i] + MC[i + 2:] if i is not None else list(MC)
        cases.append(Case(c, f"montecarlo {opt} {v}", argv + [opt, v], words=(opt.lstrip("-"), v),
                          requires=(f"montecarlo {opt}",), quiet=True, quick=(opt, v) == ("--samples", "100001")))
    for argv, words in ((BOUND + ["--max-iter", "0"], ("max", "iter", "0")),  # (max_iter or --max-iter)
                        (BOUND + ["--max-iter", "2001"], ("2001",)),
                        (BOUND + ["--window-start", "-1"], ("window",)),
                        (CAUSAL + ["--horizon", "-1"], ("horizon", "-1")),  # (0 is the LQ, the default)
                        (CAUSAL + ["--horizon", "501"], ("501",)),
                        (CAUSAL + ["--rho", "-1"], ("rho", "-1")),
                        (CAUSAL + ["--q-v", "abc"], ("q-v",)),
                        (CAUSAL + ["--load-model", "psychic"], ("psychic",)),
                        (CAUSAL + ["--schedule", "--horizon", "5"], ("--schedule", "5")),
                        (CAUSAL + ["--schedule", "--rho", "nan"], ("rho", "nan")),
                        (["verify", "--budget", "-1"], ("budget", "-1")),
                        (["verify", "--budget", "0"], ("budget", "0")),
                        (SIM + ["--n-sub", "0"], ("n-sub", "0")), (SIM + ["--n-sub", "-3"], ("-3",)),
                        (["simulate", "--controller", "vdc", "--duration", "0.01"], ("--case",)),
                        (["simulate", "--duration", "0.01", "--gains", "{data}/pid_tuned.json"], ("--gains",)),
                        (SIM + ["--csv", "t.csv"], ("--csv",)),
                        (["simulate", "--case", "1", "--controller", "lqr"], ("lqr",)),
                        (["frobnicate"], ("frobnicate",)),
                        (SIM_VDC + ["--derivatives", "numeric"], ("numeric",)),
                        (SIM_VDC + ["--observer", "kalman"], ("kalman",)),
                        (["simulate", "--duration", "0.01", "--observer", "model"], ("--observer",))):
        cmd, opt = argv[0], next((a for a in reversed(argv) if a.startswith("--")), "")
        cases.append(Case(c, f"{cmd} {' '.join(argv[-2:])}", argv, words=words,
                          requires=(f"{cmd} {opt}",) if cmd != "frobnicate" and opt else (), quiet=True))
    return cases


#: Commands with an output folder (argv without --out) and with an output file.
OUT_FOLDER = {
    "simulate --out": (SIM[:-2], "--out"),
    "derive --out": (["derive"], "--out"),
    "report --out": (["report", "--duration", "0.05", "--no-export"], "--out"),
    "export --out": (EXPORT[:-2], "--out"),
    "bound --out": (BOUND[:-2], "--out"),
    "causal --out": (CAUSAL[:-2], "--out"),
    "montecarlo --out": (MC[:-2], "--out"),
    "stiffness --out": (["stiffness", "--controller", "pid", "--frequencies", "300"], "--out"),
    "bandwidth --out": (["bandwidth", "--controller", "pid", "--frequencies", "10"], "--out"),
    "modes --out": (["modes", "--controller", "pid"], "--out"),
}
OUT_FILE = {
    "simulate --csv": (["simulate", "--duration", "0.01"], "--csv"),
    "tune --out": (TUNE[:-2], "--out"),
}


def output_paths() -> list[Case]:
    """Output paths that cannot be written: refused before any work (nothing on stdout), one
    line naming the option and the path, the file already there untouched."""
    c = "output-paths"
    ro = UNWRITABLE_AS_ROOT if AS_ROOT else "ro"
    cases = []
    kinds_folder = {"existing file": "old.txt", "under a file": "old.txt/sub/x", "unwritable parent": f"{ro}/x"}
    kinds_file = {"existing folder": "fold", "under a file": "old.txt/sub/x.json", "unwritable parent": f"{ro}/x.json"}
    for table, kinds in ((OUT_FOLDER, kinds_folder), (OUT_FILE, kinds_file)):
        for label, (argv, opt) in table.items():
            for kind, path in kinds.items():
                files = {"old.txt": "the previous result\n", "fold": DIR}
                if kind == "unwritable parent" and not AS_ROOT:
                    files["ro"] = READ_ONLY
                cases.append(Case(c, f"{label}: {kind}", argv + [opt, path], files, words=(opt, path), quiet=True,
                                  requires=(label,), quick=kind == "under a file" or label == "tune --out"))
    cases.append(Case(c, "export --out: non-empty folder", EXPORT, {"ex/keep.txt": "mine\n"}, words=("ex",),
                      quiet=True))
    cases.append(Case(c, "montecarlo --out: another campaign", MC + ["--samples", "3"],
                      {"mc/campaign.json": '{"campaign": "another"}\n'}, words=("mc",), requires=("montecarlo",),
                      quiet=True))
    cases.append(Case(c, "tune --out an existing folder: the folder kept", TUNE[:-2] + ["--out", "fold"],
                      {"fold/g.json": "the previous result\n"}, words=("--out", "fold"), quiet=True))
    return cases


def unstable_designs() -> list[Case]:
    """Mutations of the shipped designs that break the proof: verify exits 1 and names the
    step that fails; the unmodified designs hold (exit 0)."""
    c = "unstable-designs"
    D = ["verify", "--design", "d.toml"]
    FILTER = "required-velocity filter"

    def mut(name, old, new, words, fname="design_eha5.toml", quick=False):
        return Case(c, name, D, {"d.toml": design(old, new, fname)}, expect=(1,), words=("FAILS", *words),
                    timeout=300.0, quick=quick,
                    check=lambda cwd, r: [] if "the stability proof holds" not in r["stdout"]
                    else ["stdout says the proof holds"])

    return [
        mut("required velocity sign flipped (positive position feedback)", RV,
            'definition = "dx_ed + lambda*(x_e - x_ed)"', (FILTER,), quick=True),
        mut("required velocity sign flipped, scaled", RV, 'definition = "dx_ed + 2*lambda*(x_e - x_ed)"', (FILTER,)),
        mut("required velocity sign flipped, negated gain", RV, 'definition = "dx_ed - lambda*(x_ed - x_e)"',
            (FILTER,)),
        mut("required velocity without feedback (integrator)", RV, 'definition = "dx_ed"', (FILTER,)),
        mut("required velocity sign flipped (eha3)", RV, 'definition = "dx_ed + lambda*(x_e - x_ed)"', (FILTER,),
            fname="design_eha3.toml"),
        mut("local gain sign", 'local_gain = "k1"', 'local_gain = "-k1"', ("actuator",)),
        mut("stabilizing gain sign", 'stabilizing_gain = "k3"', 'stabilizing_gain = "-k3"', ("weight",)),
        Case(c, "shipped eha5 holds", ["verify", "--design", "eha5"], expect=(0,), words=("holds",), timeout=300.0),
        Case(c, "shipped eha3 holds", ["verify", "--design", "eha3"], expect=(0,), words=("holds",), timeout=300.0),
        Case(c, "filter sign flipped: --json names the check", D + ["--json"],
             {"d.toml": design(RV, 'definition = "dx_ed + lambda*(x_e - x_ed)"')}, expect=(1,),
             words=('"holds": false', "required-velocity filter stable"), timeout=300.0),
    ]


def _tree_of(cwd: Path) -> list[str]:
    return sorted(str(p.relative_to(cwd)) for p in cwd.rglob("*"))


def signals() -> list[Case]:
    """SIGTERM / SIGINT mid-run: the command stops, the previous result is kept byte for byte,
    nothing is left in the working directory or TMPDIR, no child process survives."""
    c = "signals"
    cases = []
    for sig in (_signal.SIGTERM, _signal.SIGINT):
        s = sig.name
        cases += [
            Case(c, f"{s} tune mid-iterations", ["tune", "--controller", "pid", "--cases", "1", "--horizon", "0.2",
                                                 "--max-iter", "200", "--out", "g.json"],
                 {"g.json": "the previous result\n"}, expect=(), timeout=300.0, quick=sig == _signal.SIGTERM,
                 interrupt=Interrupt(sig, ("stdout:iter",))),
            Case(c, f"{s} report while writing", ["report", "--duration", "0.05", "--no-export", "--out", "rep"],
                 {"rep/index.md": "the previous report\n"}, expect=(), timeout=300.0,
                 interrupt=Interrupt(sig, ("cwd:.rep*", "cwd:rep/.*", "delay:20"), grace_s=1.0)),
            Case(c, f"{s} simulate while compiling", ["simulate", "--case", "1", "--controller", "vdc",
                                                     "--duration", "0.05", "--out", "o"],
                 {"o/metrics.json": "the previous metrics\n"}, expect=(), timeout=300.0, fresh_cache=True,
                 interrupt=Interrupt(sig, ("cwd:jit_tmp*", "cwd:tmp_casadi*", "tmp:*", "child:gcc", "child:cc1",
                                           "delay:15"), grace_s=0.5)),
            # a cold cache: the controller's code is compiled (gcc, cc1, as) before anything is written
            Case(c, f"{s} export --check while building", ["export", "--gains", "{data}/vdc_tuned.json", "--target",
                                                          "c", "--duration", "0.05", "--out", "ex", "--check"],
                 expect=(), timeout=300.0, quick=sig == _signal.SIGTERM, fresh_cache=True,
                 interrupt=Interrupt(sig, ("child:make", "child:gcc", "child:cc", "child:cc1", "delay:60"),
                                     grace_s=0.2)),
        ]
    # the export is written whole (atomically) before its check: it may stay, complete, with
    # no temporary or partial build file beside it
    cases.append(Case(c, "SIGTERM export --check while checking", ["export", "--gains", "{data}/vdc_tuned.json",
                                                                   "--target", "c", "--duration", "0.05", "--out",
                                                                   "ex", "--check"],
                      expect=(), timeout=300.0, creates=("ex", "ex/*", "ex/**"),
                      interrupt=Interrupt(_signal.SIGTERM, ("stderr:building and replaying", "delay:90"), grace_s=0.1),
                      check=lambda cwd, r: [f"left {p}" for p in _tree_of(cwd)
                                            if Path(p).name.startswith(".") or p.endswith((".o", ".tmp"))]))
    cases.append(Case(c, "SIGTERM montecarlo mid-campaign", MC[:-2] + ["--samples", "16", "--chunk", "2",
                                                                       "--duration", "0.3", "--out", "mc"],
                      expect=(), timeout=300.0, requires=("montecarlo",),
                      creates=("mc", "mc/*", "mc/chunks", "mc/chunks/*"),
                      interrupt=Interrupt(_signal.SIGTERM, ("cwd:mc/chunks/*", "delay:40"), grace_s=0.5),
                      check=lambda cwd, r: [f"left {p}" for p in _tree_of(cwd)
                                            if fnmatch.fnmatch(p, "*.tmp*") or "/." in "/" + p]))
    return cases


def minor() -> list[Case]:
    c = "minor"

    def same_files(cwd, r):
        # the gains file, or what went beside it (.worse / .rejected): whichever both runs wrote
        pairs = [(cwd / f"a{s}.json", cwd / f"b{s}.json") for s in ("", ".worse", ".rejected")]
        found = [(a, b) for a, b in pairs if a.exists() and b.exists()]
        if len(found) != 1:
            return [f"the two runs did not write one file each: {_tree_of(cwd)}"]
        a, b = found[0]
        da, db = json.loads(a.read_text()), json.loads(b.read_text())
        diff = sorted(k for k in set(da) | set(db) if da.get(k) != db.get(k))
        return [] if a.read_bytes() == b.read_bytes() else [f"two identical tune runs differ in {diff}"]

    def no_stale(cwd, r):
        return ["o/estimates.png of the earlier vdc run left beside the pid run"] if (cwd / "o/estimates.png").exists() \
            else []

    tune = ["tune", "--controller", "pid", "--cases", "1", "--horizon", "0.2", "--max-iter", "2", "--allow-worse"]
    return [
        Case(c, "identical tune runs write identical files", tune + ["--out", "b.json"],
             setup=(tuple(tune + ["--out", "a.json"]),), expect=(0, 1), creates=("b.json", "b.*.json"),
             check=same_files, setup_ok=(0, 1),
             timeout=300.0, requires=("tune --allow-worse",)),
        Case(c, "pid run into a vdc run's folder", SIM, setup=(tuple(SIM_VDC),), expect=(0,), changes=("o/*",),
             creates=("o/*",), check=no_stale, timeout=300.0),
    ]


CLASSES: dict[str, Callable[[], list[Case]]] = {
    "malformed-files": malformed_files,
    "unknown-keys": unknown_keys,
    "non-finite": non_finite,
    "nonpositive-physical": nonpositive_physical,
    "absurd-plants": absurd_plants,
    "bad-gains": bad_gains,
    "bad-designs": bad_designs,
    "bad-sensors": bad_sensors,
    "bad-arguments": bad_arguments,
    "output-paths": output_paths,
    "unstable-designs": unstable_designs,
    "signals": signals,
    "minor": minor,
}


def all_cases(classes=None, quick=False) -> list[Case]:
    out = []
    for name, make in CLASSES.items():
        if classes and name not in classes:
            continue
        out += [c for c in make() if c.quick or not quick]
    ids = [c.id for c in out]
    dup = {i for i in ids if ids.count(i) > 1}
    assert not dup, f"duplicate case names: {dup}"
    return out


# --- the tree's commands and options -------------------------------------------------------------
#: The commands a case may run (a tree without one marks its cases n/a).
COMMANDS = ("report", "verify", "derive", "simulate", "export", "tune", "bound", "causal", "montecarlo", "stiffness",
            "bandwidth", "modes")
_FEATURES: dict[str, dict[str, set[str]]] = {}
_FEATURES_LOCK = threading.Lock()


def features(tree: Path, env: dict) -> dict[str, set[str]]:
    """command -> its options, from the tree's ``--help`` texts."""
    key = str(tree)
    with _FEATURES_LOCK:
        if key in _FEATURES:
            return _FEATURES[key]
        feats = {}
        for cmd in COMMANDS:
            h = subprocess.run([sys.executable, "-m", "eha_design", cmd, "--help"], capture_output=True, text=True,
                               env=env, timeout=120, cwd=env["TMPDIR"])
            if h.returncode == 0:
                feats[cmd] = set(re.findall(r"(--[a-z][a-z0-9-]*)", h.stdout))
        if "verify" not in feats:  # not a tree of eha_design: never report its cases as n/a
            raise RuntimeError(f"{tree}: `python3 -m eha_design verify --help` failed")
        _FEATURES[key] = feats
        return feats


def missing_feature(case: Case, feats: dict[str, set[str]]) -> str | None:
    cmd = case.argv[0]
    needs = list(case.requires) + ([cmd] if cmd != "frobnicate" else [])
    for need in needs:
        parts = need.split()
        if parts[0] not in feats:
            return f"no command {parts[0]}"
        if len(parts) > 1 and parts[1] not in feats[parts[0]]:
            return f"no option {need}"
    return None


# --- running a case ------------------------------------------------------------------------------
def snapshot(root: Path) -> dict[str, str]:
    out = {}
    for p in sorted(root.rglob("*")):
        rel = str(p.relative_to(root))
        if p.is_dir() and not p.is_symlink():
            out[rel] = "<dir>"
        else:
            try:
                out[rel] = hashlib.sha256(p.read_bytes()).hexdigest()
            except OSError as exc:
                out[rel] = f"<unreadable {exc.errno}>"
    return out


def run_processes(marker: str) -> list[tuple[int, str]]:
    """Processes whose environment holds ``EHA_BATTERY_RUN=marker``: the run and everything it
    started, also what moved to a session or process group of its own, or was orphaned."""
    tag = f"EHA_BATTERY_RUN={marker}".encode()
    out = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            if tag not in (d / "environ").read_bytes().split(b"\0"):
                continue
            stat = (d / "stat").read_text()
        except OSError:
            continue
        if stat[stat.rindex(")") + 2:].split()[0] != "Z":
            out.append((int(d.name), stat[stat.index("(") + 1:stat.rindex(")")]))
    return out


def _fill(text: str, data_dir: Path) -> str:
    return text.replace("{data}", str(data_dir))


def _env(tree: Path, cache: Path, tmp: Path) -> dict:
    env = {k: v for k, v in os.environ.items() if not k.startswith("EHA_DESIGN_") and k != "PYTHONPATH"}
    env.update(PYTHONPATH=str(tree), EHA_DESIGN_CACHE_DIR=str(cache), TMPDIR=str(tmp), MPLBACKEND="Agg",
               PYTHONDONTWRITEBYTECODE="1")
    return env


def _interrupt_when(cond: str, p: subprocess.Popen, stdout: list[str], stderr: list[str], cwd: Path, tmp: Path,
                    t0: float, marker: str) -> bool:
    kind, _, arg = cond.partition(":")
    if kind in ("stdout", "stderr"):
        return any(arg in line for line in (stdout if kind == "stdout" else stderr))
    if kind in ("cwd", "tmp"):
        root = cwd if kind == "cwd" else tmp
        return any(fnmatch.fnmatch(str(q.relative_to(root)), arg) for q in root.rglob("*"))
    if kind == "child":
        return any(n == arg for pid, n in run_processes(marker) if pid != p.pid)
    if kind == "delay":
        return time.monotonic() - t0 >= float(arg)
    raise ValueError(cond)


_RUNS = itertools.count()


def _run(argv, cwd, env, timeout, interrupt=None, tmp=None):
    """(returncode or None on timeout, stdout, stderr, leftover processes, note)."""
    marker = f"{os.getpid()}-{next(_RUNS)}"
    env = {**env, "EHA_BATTERY_RUN": marker}
    p = subprocess.Popen([sys.executable, "-u", "-m", "eha_design", *argv], cwd=cwd, env=env, stdout=subprocess.PIPE,
                         stderr=subprocess.PIPE, text=True, errors="replace", start_new_session=True)
    out, err = [], []
    readers = [threading.Thread(target=lambda s=s, b=b: b.extend(iter(s.readline, "")), daemon=True)
               for s, b in ((p.stdout, out), (p.stderr, err))]
    for r in readers:
        r.start()
    t0 = time.monotonic()
    note = ""
    rc = None
    try:
        if interrupt is not None:
            while p.poll() is None and time.monotonic() - t0 < timeout:
                if any(_interrupt_when(c, p, out, err, cwd, tmp, t0, marker) for c in interrupt.when):
                    time.sleep(interrupt.grace_s)
                    if p.poll() is None:
                        p.send_signal(interrupt.sig)
                        note = f"{interrupt.sig.name} sent after {time.monotonic() - t0:.1f} s"
                    break
                time.sleep(0.05)
            if not note:
                note = "ended before the signal" if p.poll() is not None else ""
        left = max(0.0, timeout - (time.monotonic() - t0))
        rc = p.wait(timeout=left if interrupt is None else min(left + 60.0, 120.0))
    except subprocess.TimeoutExpired:
        rc = None
    leftovers = []
    if rc is None:
        for pid, _ in run_processes(marker):  # ours: started by this run
            try:
                os.kill(pid, _signal.SIGKILL)
            except ProcessLookupError:
                pass
        p.wait()
    else:
        time.sleep(0.2)
        leftovers = [(pid, n) for pid, n in run_processes(marker) if pid != p.pid]
        for pid, _ in leftovers:  # ours: started by this run
            try:
                os.kill(pid, _signal.SIGKILL)
            except ProcessLookupError:
                pass
    for r in readers:
        r.join(timeout=5)
    return rc, "".join(out), "".join(err), leftovers, note, time.monotonic() - t0


#: The refusal line: ``eha-design: error: ...``, or ``eha-design COMMAND: error: ...`` from
#: the argument parser (one line too: the CLI's parser does not print its usage block).
ERROR_LINE = re.compile(r"^eha-design( [a-z-]+)?: error: ")


def _one_line(stderr: str) -> tuple[str | None, str | None]:
    """(the error line, or None and why not) of a bad-input stderr."""
    lines = [line for line in stderr.splitlines() if line.strip()]
    if len(lines) == 1 and ERROR_LINE.match(lines[0]):
        return lines[0], None
    return None, f"stderr is not one error line: {lines[:4]!r}{' ...' if len(lines) > 4 else ''}"


def stage(case: Case, tree: Path, cwd: Path) -> list[Path]:
    """Write the case's files into ``cwd``; returns the folders made read-only (to restore).
    :class:`NotApplicable` when the tree lacks what a file is made from."""
    ro_dirs = []
    for rel, content in case.files.items():
        path = cwd / rel
        if content is DIR:
            path.mkdir(parents=True, exist_ok=True)
            continue
        path.parent.mkdir(parents=True, exist_ok=True)
        if content is READ_ONLY:
            path.mkdir()
            ro_dirs.append(path)
            continue
        content = content(tree) if callable(content) else content
        (path.write_bytes if isinstance(content, bytes) else path.write_text)(content)
    for d in ro_dirs:
        d.chmod(0o555)
    return ro_dirs


def judge(case: Case, rc: int | None, stdout: str, stderr: str, cwd: Path, before: dict, tmp: Path,
          data_dir: Path, leftovers=(), note: str = "") -> list[str]:
    """The promises ``case`` broke (empty: it held), from the run's exit status (None: it did
    not end in time), its output, the working directory before it (:func:`snapshot`) and now,
    the private TMPDIR and the processes it left."""
    after = snapshot(cwd)
    failures = []
    if rc is None:
        failures.append(f"no exit within {case.timeout:g} s")
    elif case.interrupt is not None:
        if note == "ended before the signal":
            failures.append("the run ended before the signal was sent (the case did not test it)")
        elif rc not in (130, -case.interrupt.sig, 128 + case.interrupt.sig):
            failures.append(f"exit status {rc} after {case.interrupt.sig.name}")
    elif rc not in case.expect:
        failures.append(f"exit status {rc}, expected {' or '.join(map(str, case.expect))}")
    if "Traceback" in stderr or "Traceback" in stdout:
        failures.append("a traceback")
    # Python's warnings always; on bad input any line saying "warning" (a run that ends may
    # flag itself on stderr, "warning: saturating ...", as the README says it does)
    warn = [line for line in stderr.splitlines() if re.search(r"\b[A-Za-z]*Warning\b", line)
            or (rc == 2 and re.search(r"warning", line, re.I))]
    if warn:
        failures.append(f"warning lines: {warn[:2]!r}")
    words = [_fill(w, data_dir) for w in case.words]
    if rc == 2:
        line, why = _one_line(stderr)
        if why:
            failures.append(why)
        else:
            absent = [w for w in words if w not in line]
            if absent:
                failures.append(f"the error line lacks {absent!r}: {line!r}")
    elif rc is not None and words and rc in case.expect and 2 not in case.expect and case.interrupt is None:
        # (where a refusal is one of the outcomes allowed, the words are the refusal's)
        absent = [w for w in words if w not in stdout + stderr]
        if absent:
            failures.append(f"the output lacks {absent!r}")
    if case.quiet and stdout.strip() and rc == 2:
        failures.append(f"stdout before the refusal: {stdout.strip().splitlines()[0][:120]!r}")
    allowed_new = case.creates if rc in (0, 1) or case.interrupt is not None else ()
    new = [p for p in after if p not in before and not any(fnmatch.fnmatch(p, g) for g in allowed_new)]
    if new:
        failures.append(f"left in the working directory: {new[:5]}")
    changed = [p for p in before if after.get(p) != before[p] and not any(fnmatch.fnmatch(p, g)
                                                                          for g in case.changes)]
    if changed:
        failures.append(f"changed or removed: {changed[:5]}")
    junk = _tree_of(tmp)
    if junk:
        failures.append(f"left in TMPDIR: {junk[:5]}")
    if leftovers:
        failures.append(f"processes left running: {list(leftovers)[:5]}")
    if case.check is not None and rc is not None:
        failures += case.check(cwd, {"stdout": stdout, "stderr": stderr, "returncode": rc})
    return failures


def run_case(case: Case, tree: Path, cache: Path) -> dict:
    """Run ``case`` as a subprocess on ``tree`` in a fresh folder; its result record."""
    tree = tree.resolve()
    data_dir = tree / "eha_design" / "data"
    result = {"id": case.id, "class": case.cls, "name": case.name, "argv": [_fill(a, data_dir) for a in case.argv],
              "expect": list(case.expect)}
    base = Path(tempfile.mkdtemp(prefix="eha_battery_"))
    cwd, tmp = base / "work", base / "tmp"
    cwd.mkdir()
    tmp.mkdir()
    ro_dirs = []
    try:
        env = _env(tree, base / "cache" if case.fresh_cache else cache, tmp)
        missing = missing_feature(case, features(tree, _env(tree, cache, tmp)))  # (cwd: tmp)
        if missing:
            result.update(status="n/a", failures=[], note=missing)
            return result
        try:
            ro_dirs = stage(case, tree, cwd)
        except NotApplicable as exc:
            result.update(status="n/a", failures=[], note=f"cannot stage: {exc}")
            return result
        for argv in case.setup:
            rc, so, se, _, _, _ = _run([_fill(a, data_dir) for a in argv], cwd, env, case.timeout)
            if rc not in case.setup_ok:
                result.update(status="not held", failures=[f"setup {' '.join(argv)} exited {rc}: {se[-300:]}"])
                return result
        before = snapshot(cwd)
        rc, stdout, stderr, leftovers, note, elapsed = _run(result["argv"], cwd, env, case.timeout, case.interrupt, tmp)
        result.update(returncode=rc, stdout=stdout[-4000:], stderr=stderr[-4000:], seconds=round(elapsed, 2),
                      note=note)
        failures = judge(case, rc, stdout, stderr, cwd, before, tmp, data_dir, leftovers, note)
        result.update(status="held" if not failures else "not held", failures=failures)
        return result
    except Exception as exc:  # the battery's own failure: reported, never counted as held
        result.update(status="not held", failures=[f"battery error: {type(exc).__name__}: {exc}"])
        return result
    finally:
        for d in ro_dirs:
            d.chmod(0o755)
        shutil.rmtree(base, ignore_errors=True)


# --- tables --------------------------------------------------------------------------------------
def summary(results: list[dict]) -> dict[str, dict[str, int]]:
    out: dict[str, dict[str, int]] = {}
    for name in CLASSES:
        rows = [r for r in results if r["class"] == name]
        if rows:
            out[name] = {"cases": len(rows), "held": sum(r["status"] == "held" for r in rows),
                         "n/a": sum(r["status"] == "n/a" for r in rows)}
    return out


def table(results: list[dict]) -> str:
    s = summary(results)
    lines = ["| class | cases | held | not held | n/a |", "|---|---:|---:|---:|---:|"]
    for name, v in s.items():
        lines.append(f"| {name} | {v['cases']} | {v['held']} | {v['cases'] - v['held'] - v['n/a']} | {v['n/a']} |")
    tot = {k: sum(v[k] for v in s.values()) for k in ("cases", "held", "n/a")}
    lines.append(f"| **all** | {tot['cases']} | {tot['held']} | {tot['cases'] - tot['held'] - tot['n/a']} | "
                 f"{tot['n/a']} |")
    return "\n".join(lines)


def compare(before: list[dict], after: list[dict]) -> str:
    sb, sa = summary(before), summary(after)
    lines = ["| class | cases | held before | held after |", "|---|---:|---:|---:|"]
    tot = [0, 0, 0, 0, 0]
    for name in CLASSES:
        if name not in sa:
            continue
        b = sb.get(name, {"cases": 0, "held": 0, "n/a": 0})
        a = sa[name]
        na = f" ({b['n/a']} n/a)" if b["n/a"] else ""
        na_a = f" ({a['n/a']} n/a)" if a["n/a"] else ""
        lines.append(f"| {name} | {a['cases']} | {b['held']}{na} | {a['held']}{na_a} |")
        for i, v in enumerate((a["cases"], b["held"], b["n/a"], a["held"], a["n/a"])):
            tot[i] += v
    lines.append(f"| **all** | {tot[0]} | {tot[1]} ({tot[2]} n/a) | {tot[3]}"
                 f"{f' ({tot[4]} n/a)' if tot[4] else ''} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--tree", type=Path, default=ROOT, help="the source tree under test (its PYTHONPATH)")
    ap.add_argument("--classes", default=None, help="comma-separated classes (default all): " + ", ".join(CLASSES))
    ap.add_argument("--cases", default=None, help="only cases whose id contains this text")
    ap.add_argument("--quick", action="store_true", help="a fast subset (a few cases per class)")
    ap.add_argument("--jobs", type=int, default=1)
    ap.add_argument("--out-dir", type=Path, default=None, help="write LABEL.md and LABEL.json here")
    ap.add_argument("--label", default="battery")
    ap.add_argument("--list", action="store_true", help="list the cases and exit")
    ap.add_argument("--compare", nargs=2, type=Path, metavar=("BEFORE_JSON", "AFTER_JSON"),
                    help="print the before/after table of two result files and exit")
    args = ap.parse_args(argv)
    if args.compare:
        b, a = (json.loads(p.read_text())["results"] for p in args.compare)
        print(compare(b, a))
        return 0
    classes = set(args.classes.split(",")) if args.classes else None
    unknown = (classes or set()) - set(CLASSES)
    if unknown:
        ap.error(f"unknown classes {sorted(unknown)}")
    cases = [c for c in all_cases(classes, args.quick) if not args.cases or args.cases in c.id]
    if args.list:
        for c in cases:
            print(c.id)
        print(f"{len(cases)} cases", file=sys.stderr)
        return 0
    cache = Path(tempfile.mkdtemp(prefix="eha_battery_cache_"))
    results = []
    try:
        def one(case):
            r = run_case(case, args.tree, cache)
            mark = {"held": "ok ", "not held": "NOT", "n/a": "n/a"}[r["status"]]
            print(f"{mark} {r['id']}" + (f"  -- {'; '.join(r['failures'])[:300]}" if r["failures"] else "")
                  + (f"  ({r.get('note')})" if r["status"] == "n/a" else ""), flush=True)
            return r
        with ThreadPoolExecutor(max_workers=max(1, args.jobs)) as pool:
            results = list(pool.map(one, cases))
    finally:
        shutil.rmtree(cache, ignore_errors=True)
    md = table(results)
    print(md)
    if args.out_dir:
        args.out_dir.mkdir(parents=True, exist_ok=True)
        (args.out_dir / f"{args.label}.md").write_text(f"tree: {args.tree.resolve()}\n\n{md}\n")
        (args.out_dir / f"{args.label}.json").write_text(json.dumps({"tree": str(args.tree.resolve()),
                                                                    "results": results}, indent=1) + "\n")
    return 0 if all(r["status"] != "not held" for r in results) else 1


if __name__ == "__main__":
    sys.exit(main())

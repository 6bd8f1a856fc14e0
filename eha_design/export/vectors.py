"""Test vectors: the simulated closed loop, recorded so that an exported controller can replay it.

A vector file holds, for one case, every sample's measurement ``y``, reference ``r``, the
simulated controller's command ``u`` (from :func:`eha_design.sim.simulation.simulate_closed_loop`)
and its state ``c`` *before* that sample's step (the first row is the initial state), plus
the gains ``g`` and nominal plant ``q`` of the run. An exported controller, started with
``init(y[0], r[0])`` and stepped with each ``(y[k], r[k])``, must reproduce ``u[k]`` and
``c[k]``.

Format (version 1), chosen to be read by twenty lines of C99 or one ``numpy.frombuffer``:
one ASCII header line::

    EHAVDC-VECTORS 1 case 1 samples 20001 ny 6 nr 6 ng <ng> nq 26 nc <nc>

(``ng``, ``nc``: the exported controller's gain and state counts, which depend on the
design and the sensors it was built for.)

then IEEE-754 binary64 numbers, little-endian, with no padding: ``g[ng]``, ``q[nq]``,
``c_scale[nc]``, then ``samples`` records ``y[ny] r[nr] u c[nc]``. ``c_scale[j]`` is the
largest ``|c[k, j]|`` over the run (1 where that is 0), the scale of the state deviation.

Deviation measures (the pass criterion is both <= :data:`~eha_design.export.spec.TOLERANCE`):

* command: ``|u_target - u_sim| / max(|u_sim|, 1 V)`` - relative where the command is
  large, absolute (in volts) near zero, where a relative error means nothing;
* state: ``|c_target[j] - c_sim[j]| / c_scale[j]`` - relative to the largest value the
  state takes in the run, because several states (filter rates, adaptation) cross zero.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

import numpy as np

from .spec import ExportError

MAGIC = "EHAVDC-VECTORS"
FORMAT_VERSION = 1
#: Floor of the command's scale in the deviation measure [V].
U_FLOOR = 1.0
#: Replaying the recorded measurements through ``controller.step`` must give the simulated
#: commands to rounding; a larger gap means the simulation ran another controller.
REPLAY_RTOL = 1e-12


@dataclass(frozen=True)
class VectorSet:
    """One case's recorded closed loop (see the module docstring).

    Attributes
    ----------
    case : int
        Case number.
    y, r : ndarray, shape (n, 6)
        Measurements and references per sample.
    u : ndarray, shape (n,)
        Commands of the simulated controller [V].
    c : ndarray, shape (n, nc)
        Controller state before each sample's step.
    g, q : ndarray
        Gains and nominal plant of the run.
    """

    case: int
    y: np.ndarray
    r: np.ndarray
    u: np.ndarray
    c: np.ndarray
    g: np.ndarray
    q: np.ndarray

    def __post_init__(self) -> None:
        arrays = {k: np.array(getattr(self, k), dtype=float) for k in ("y", "r", "u", "c", "g", "q")}
        n = arrays["u"].shape[0] if arrays["u"].ndim == 1 else -1
        if n < 1:
            raise ExportError(f"vectors of case {self.case}: u has shape {arrays['u'].shape}, expected (n,)")
        for k, width in (("y", 6), ("r", 6)):
            if arrays[k].shape != (n, width):
                raise ExportError(f"vectors of case {self.case}: {k} has shape {arrays[k].shape}, "
                                  f"expected ({n}, {width})")
        if arrays["c"].ndim != 2 or arrays["c"].shape[0] != n:
            raise ExportError(f"vectors of case {self.case}: c has shape {arrays['c'].shape}, expected ({n}, nc)")
        for k in ("g", "q"):
            if arrays[k].ndim != 1:
                raise ExportError(f"vectors of case {self.case}: {k} must be a vector")
        for k, a in arrays.items():
            if not np.all(np.isfinite(a)):
                raise ExportError(f"vectors of case {self.case}: {k} is not finite")
            a.setflags(write=False)
            object.__setattr__(self, k, a)

    @property
    def n_samples(self) -> int:
        """Number of recorded samples (steps replayed)."""
        return self.u.shape[0]

    @property
    def file_name(self) -> str:
        """``case<N>.bin``."""
        return f"case{self.case}.bin"

    @property
    def c_scale(self) -> np.ndarray:
        """Largest magnitude of each state over the run (1 where it is always 0)."""
        s = np.max(np.abs(self.c), axis=0)
        return np.where(s > 0, s, 1.0)

    def header(self) -> str:
        """The ASCII header line (with its newline)."""
        return (f"{MAGIC} {FORMAT_VERSION} case {self.case} samples {self.n_samples} ny {self.y.shape[1]} "
                f"nr {self.r.shape[1]} ng {self.g.size} nq {self.q.size} nc {self.c.shape[1]}\n")

    def to_bytes(self) -> bytes:
        """The file's content (module docstring)."""
        records = np.column_stack([self.y, self.r, self.u, self.c])
        body = np.concatenate([self.g, self.q, self.c_scale, records.ravel()]).astype("<f8")
        return self.header().encode("ascii") + body.tobytes()

    @classmethod
    def from_bytes(cls, data: bytes, origin: str = "<bytes>") -> "VectorSet":
        """Parse :meth:`to_bytes` output; :class:`ExportError` names what is wrong."""
        end = data.find(b"\n", 0, 512)
        if end < 0:
            raise ExportError(f"{origin}: no header line")
        words = data[:end].decode("ascii", errors="replace").split()
        if len(words) != 16 or words[0] != MAGIC or words[1] != str(FORMAT_VERSION):
            raise ExportError(f"{origin}: not a version-{FORMAT_VERSION} {MAGIC} file")
        kv = dict(zip(words[2::2], words[3::2], strict=True))
        try:
            case, n, ny, nr, ng, nq, nc = (int(kv[k]) for k in ("case", "samples", "ny", "nr", "ng", "nq", "nc"))
        except (KeyError, ValueError):
            raise ExportError(f"{origin}: malformed header {data[:end]!r}") from None
        body = np.frombuffer(data, dtype="<f8", offset=end + 1)
        width = ny + nr + 1 + nc
        if body.size != ng + nq + nc + n * width:
            raise ExportError(f"{origin}: {body.size} numbers, expected {ng + nq + nc + n * width}")
        g, q = body[:ng], body[ng:ng + nq]
        rec = body[ng + nq + nc:].reshape(n, width)
        return cls(case, rec[:, :ny], rec[:, ny:ny + nr], rec[:, ny + nr], rec[:, ny + nr + 1:], g, q)


def u_deviation(u: np.ndarray, u_ref: np.ndarray) -> np.ndarray:
    """``|u - u_ref| / max(|u_ref|, 1 V)`` per sample (module docstring)."""
    u, u_ref = np.asarray(u, dtype=float), np.asarray(u_ref, dtype=float)
    return np.abs(u - u_ref) / np.maximum(np.abs(u_ref), U_FLOOR)


def state_deviation(c: np.ndarray, c_ref: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``|c - c_ref| / scale`` per sample and state (module docstring)."""
    return np.abs(np.asarray(c, dtype=float) - np.asarray(c_ref, dtype=float)) / np.asarray(scale, dtype=float)


@dataclass(frozen=True)
class Recording:
    """The outcome of recording: vectors, or a failed run as data.

    Attributes
    ----------
    status : str
        ``"ok"`` or ``"failed"`` (a simulated loop diverged: nothing to replay).
    message : str
        What happened, per case.
    vectors : tuple of VectorSet
        One per case (empty when failed).
    """

    status: str
    message: str
    vectors: tuple[VectorSet, ...] = ()


def record_vectors(bundle) -> Recording:
    """Simulate the cases of ``bundle.spec`` and record them (module docstring).

    The simulated commands come from :func:`~eha_design.sim.simulation.simulate_closed_loop`;
    the states before each step from replaying the recorded measurements through the same
    ``controller.step`` (the simulation does not return them), which must reproduce the
    simulated commands to :data:`REPLAY_RTOL`.

    Parameters
    ----------
    bundle : ControllerBundle
        From :func:`eha_design.export.consistent.make_consistent`.
    """
    from ..sim.cases import get_case
    from ..sim.simulation import accumulate, simulate_closed_loop

    spec, ctrl = bundle.spec, bundle.controller
    out, notes = [], []
    for number in spec.cases:
        case = get_case(number)
        if spec.duration is not None:
            case = case.truncated(spec.duration)
        traj = simulate_closed_loop(ctrl, spec.plant, case, bundle.g, sensors=spec.sensors, seed=spec.seed)
        if traj.diverged:
            return Recording("failed", f"case {number}: the simulated closed loop diverged ({traj.message}); "
                                       "no test vectors can be recorded")
        # what the controller read (the sensor profile's readings), and its start
        y = np.asarray(traj.readings, dtype=float)
        r = np.asarray(case.reference, dtype=float)
        n = y.shape[0]
        c0 = np.asarray(traj.c0, dtype=float).ravel()
        U, C, _ = accumulate(ctrl.step, c0, [y.T, r.T], [bundle.g, bundle.q], acc_out=1, name="replay")
        U = U.ravel()
        dev = float(np.max(u_deviation(U, traj.u)))
        if not dev <= REPLAY_RTOL:
            raise ExportError(f"case {number}: controller.step replayed along the simulated loop deviates from "
                              f"the simulated commands by {dev:.3g}; the simulation ran another controller")
        c = np.vstack([c0, C[:, :-1].T])
        out.append(VectorSet(number, y, r, np.asarray(traj.u, dtype=float), c, bundle.g, bundle.q))
        notes.append(f"case {number}: {n} samples ({case.title})")
    return Recording("ok", "; ".join(notes), tuple(out))


@dataclass(frozen=True)
class CheckResult:
    """Verdict of a replay check program (C ``check.c`` or Python ``check.py``).

    Attributes
    ----------
    passed : bool
        ``RESULT pass`` and exit status 0.
    max_dev_u, max_dev_c : float
        Largest command and state deviations over every sample of every vector file.
    output : str
        The program's output.
    returncode : int
        Its exit status.
    per_case : dict
        ``case -> (command deviation, state deviation)``.
    """

    passed: bool
    max_dev_u: float
    max_dev_c: float
    output: str
    returncode: int
    per_case: dict = field(default_factory=dict)


_RESULT = re.compile(r"^RESULT (pass|fail) max_dev_u (\S+) max_dev_c (\S+)", re.M)
_CASE = re.compile(r"^\S+: case (\d+), (\d+) samples: command deviation (\S+) .*?state deviation (\S+) ", re.M)


def parse_check_output(stdout: str, stderr: str, returncode: int) -> CheckResult:
    """The :class:`CheckResult` of a check program's output (both check programs print
    ``<file>: case N, n samples: command deviation D ... state deviation D ...`` per file
    and one ``RESULT pass|fail max_dev_u D max_dev_c D`` line)."""
    text = stdout + stderr
    per = {int(m[0]): (float(m[2]), float(m[3])) for m in _CASE.findall(stdout)}
    m = _RESULT.search(stdout)
    if m is None:
        return CheckResult(False, float("nan"), float("nan"), text, returncode, per)
    return CheckResult(m[1] == "pass" and returncode == 0, float(m[2]), float(m[3]), text, returncode, per)

"""The export as explicit stages, acados_template-style, and the one entry point :func:`export`.

    make consistent ─► generate functions ─► describe (JSON) ─► render ─► write ─► (build, check)

* :func:`~eha_design.export.consistent.make_consistent`: the controller the simulation
  runs, its gain and plant vectors, the step and initial-state functions under systematic
  names; the test vectors are recorded from its simulated closed loops
  (:func:`~eha_design.export.vectors.record_vectors`).
* generate: CasADi's C code generator (:func:`eha_design.export.c.generate_functions`) or
  the SX-to-Python printer (:func:`eha_design.export.python.generate_functions`).
* :func:`describe`: every fact the renderers need, as one JSON-able dict, written to the
  output as ``<prefix>_interface.json``; the renderers read nothing else.
* render: text of every file (``{name: bytes}``), nothing written yet.
* :func:`write_tree`: all files into a temporary directory next to the target, then one
  rename, so an interrupted export never leaves half a library.
* build/check (optional): compile with the strict flags and replay the vectors.

Errors in the request are :class:`~eha_design.export.spec.ExportError` (exit 2 in the
CLI), raised before anything is simulated or written; a loop that diverges while recording
or a check that fails is an :class:`ExportResult` with ``status = "failed"``.
"""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Mapping

import casadi as ca

from ..io import atomic_write_bytes, check_parent_chain, make_folders, path_errors, remove_folders
from .spec import PREFIX, TOLERANCE, ExportError, ExportSpec
from .vectors import U_FLOOR, VectorSet

#: Units of the measurement and reference entries (the controller's signal names).
Y_UNITS = {"x_e": "m", "v_e": "m/s", "P_e": "Pa", "w_e": "rad/s", "i_e": "A", "F_e": "N"}
R_UNITS = {"x_ed": "m", "dx_ed": "m/s", "ddx_ed": "m/s^2", "d3x_ed": "m/s^3", "d4x_ed": "m/s^4", "d5x_ed": "m/s^5"}
#: Relations between plant parameters that :class:`~eha_design.plant.params.PlantParams` enforces
#: besides the sign rules (the target checks them too).
PLANT_RELATIONS = (("b_n", "<", "b_p"),)
INTERFACE_FILE = f"{PREFIX}_interface.json"
VECTOR_DIR = "vectors"


def _function_info(f: ca.Function) -> dict:
    return {
        "name": f.name(),
        "inputs": [[f.name_in(k), f.nnz_in(k)] for k in range(f.n_in())],
        "outputs": [[f.name_out(k), f.nnz_out(k)] for k in range(f.n_out())],
        "n_instructions": f.n_instructions(),
        # The virtual machine's work sizes bound what the generated code reports; init checks.
        "sz_arg": f.sz_arg(), "sz_res": f.sz_res(), "sz_iw": f.sz_iw(), "sz_w": f.sz_w(),
    }


def describe(bundle, vectors: tuple[VectorSet, ...], target: str | None = None) -> dict:
    """The JSON description of the export: everything the renderers use.

    Parameters
    ----------
    bundle : ControllerBundle
        From :func:`~eha_design.export.consistent.make_consistent`.
    vectors : tuple of VectorSet
        The recorded closed loops (their files are named here, with SHA-256 digests).
    target : str, optional
        Default ``bundle.spec.target``.
    """
    from .. import __version__
    from ..controllers.base import MEASUREMENT_NAMES, REFERENCE_NAMES
    from ..plant.params import PARAMETER_INFO, PARAMETER_NAMES

    ctrl, spec = bundle.controller, bundle.spec
    target = target or spec.target
    gain_units = spec.gains.spec.units
    return {
        "format": "eha_design-export",
        "format_version": 1,
        "prefix": PREFIX,
        "target": target,
        "generator": {"eha_design": __version__, "casadi": ca.__version__},
        "controller": {"name": ctrl.name, "options": dict(ctrl.options), "Ts": float(ctrl.Ts),
                       "Ts_fixed_at_generation": True},
        "sources": {"gains": str(spec.gains.origin), "gains_note": str(spec.gains.metadata.get("source", "")),
                    "plant": str(spec.plant.source)},
        "sizes": {"ny": len(MEASUREMENT_NAMES), "nr": len(REFERENCE_NAMES), "ng": len(ctrl.gain_names),
                  "nq": len(PARAMETER_NAMES), "nc": len(ctrl.state_names), "nlog": len(ctrl.log_names),
                  # the C step's prepared values (ControllerBundle.split; at least 1: C has no
                  # empty arrays)
                  **({"nprep": max(1, bundle.split.n_prepared)} if target == "c" else {})},
        "signals": {"y": list(MEASUREMENT_NAMES), "r": list(REFERENCE_NAMES), "g": list(ctrl.gain_names),
                    "q": list(PARAMETER_NAMES), "c": list(ctrl.state_names), "log": list(ctrl.log_names)},
        # the blocks of c, log and g (eha_design.numeric.layout), when the controller has them
        "layouts": {k: [[b, lay.slice(b).start, lay.slice(b).stop] for b, _ in lay.blocks]
                    for k, lay in ctrl.aux.get("layouts", {}).items()},
        "units": {"y": dict(Y_UNITS), "r": dict(R_UNITS), "g": {n: gain_units[n] for n in ctrl.gain_names
                                                               if n in gain_units},
                  "q": {n: f"{PARAMETER_INFO[n][2]} [{PARAMETER_INFO[n][1]}]" for n in PARAMETER_NAMES}},
        "defaults": {"g": [float(v) for v in bundle.g], "q": [float(v) for v in bundle.q]},
        "rules": {"g": [bundle.gain_rules[n] for n in ctrl.gain_names],
                  "q": [bundle.plant_rules[n] for n in PARAMETER_NAMES]},
        "relations": [list(r) for r in PLANT_RELATIONS],
        "gain_relations": [[lo, "<", hi] for lo, hi in spec.gains.spec.below
                           if lo in ctrl.gain_names and hi in ctrl.gain_names],
        "functions": {role: _function_info(f) for role, f in bundle.functions(target).items()},
        "vectors": [{"file": f"{VECTOR_DIR}/{v.file_name}", "case": v.case, "samples": v.n_samples,
                     "sha256": hashlib.sha256(v.to_bytes()).hexdigest()} for v in vectors],
        "check": {"tolerance": TOLERANCE, "u_floor": U_FLOOR,
                  "u_deviation": "|u_target - u_sim| / max(|u_sim|, u_floor)",
                  "state_deviation": "|c_target[j] - c_sim[j]| / c_scale[j], c_scale[j] = max_k |c_sim[k, j]|"},
    }


def render_files(bundle, vectors: tuple[VectorSet, ...], target: str | None = None) -> dict[str, bytes]:
    """Stages 2-4 for ``target``: every file of the export as ``{relative path: bytes}``."""
    target = target or bundle.spec.target
    desc = describe(bundle, vectors, target)
    if target == "c":
        from . import c

        files = c.render(desc, c.generate_functions(bundle.functions("c"), PREFIX))
    elif target == "python":
        from . import python

        files = python.render(desc, python.generate_functions(bundle.functions("python")))
    else:  # ExportSpec validated it; a direct caller may not have
        raise ExportError(f"target = {target!r} is not a known target")
    desc["files"] = sorted([*files, INTERFACE_FILE, *(v["file"] for v in desc["vectors"])])
    files[INTERFACE_FILE] = (json.dumps(desc, indent=2) + "\n").encode("utf-8")
    for v in vectors:
        files[f"{VECTOR_DIR}/{v.file_name}"] = v.to_bytes()
    return files


def check_target(out: str | Path) -> Path:
    """``out`` as a Path if an export may be written there (:class:`ExportError` otherwise;
    :class:`~eha_design.errors.OutputError` when its parent is not writable)."""
    out = Path(out)
    with path_errors(f"--out {out}", out):
        if out.exists() and not out.is_dir():
            raise ExportError(f"--out {out}: exists and is not a directory")
        if out.is_dir() and any(out.iterdir()):
            raise ExportError(f"--out {out}: directory exists and is not empty (choose another or remove it)")
    # (missing folders above it are created, as every command's --out does)
    check_parent_chain(out, f"--out {out}")
    return out


def write_tree(files: Mapping[str, bytes], out: str | Path) -> Path:
    """Write ``files`` under ``out`` atomically: a temporary sibling directory, then a rename.

    ``out`` must not exist or be an empty directory (:func:`check_target`).
    """
    out = check_target(out)
    parent = out.resolve().parent
    created = make_folders(parent)
    tmp = None
    try:
        tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", suffix=".tmp", dir=parent))
        for rel, data in files.items():
            path = tmp / rel
            if tmp.resolve() not in path.resolve().parents:
                raise ExportError(f"file name {rel!r} leaves the export directory")
            atomic_write_bytes(path, data)
        _publish_modes(tmp)
        # Another export into the same --out may have got there first: then this one fails
        # and leaves that one as it is (a rename onto a folder that is not empty fails).
        try:
            if out.is_dir():
                try:
                    out.rmdir()  # empty (checked); the rename needs the name free on every platform
                except FileNotFoundError:  # (the other took the empty folder away: the name is free)
                    pass
            os.replace(tmp, out)
        except OSError as exc:
            if exc.errno not in (errno.ENOTEMPTY, errno.EEXIST):
                raise
            raise ExportError(f"--out {out}: another process wrote there meanwhile; its files are left as they are") from exc
    except BaseException:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)
        remove_folders(created)
        raise
    return out


def _publish_modes(root: Path) -> None:
    """Ordinary permissions (0644 files, 0755 directories, less the umask): the temporary
    files and directory are created private (0600, 0700) and an export is meant to be shared."""
    umask = os.umask(0)
    os.umask(umask)
    for dirpath, _dirs, names in os.walk(root):
        os.chmod(dirpath, 0o755 & ~umask)
        for n in names:
            os.chmod(os.path.join(dirpath, n), 0o644 & ~umask)


@dataclass(frozen=True)
class ExportResult:
    """Outcome of :func:`export`.

    Attributes
    ----------
    status : str
        ``"ok"`` or ``"failed"`` (a recorded loop diverged, or the check failed).
    message : str
        One line for the user.
    out : Path or None
        The written directory (None when nothing was written).
    files : tuple of str
        Relative paths written.
    check : object or None
        The :class:`~eha_design.export.vectors.CheckResult` when ``check=True``.
    """

    status: str
    message: str
    out: Path | None = None
    files: tuple[str, ...] = ()
    check: object | None = None

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def export(spec: ExportSpec, out: str | Path, *, check: bool = False, cc: str | None = None,
           progress=None) -> ExportResult:
    """Run every stage of the export of ``spec`` into directory ``out``.

    Parameters
    ----------
    spec : ExportSpec
        What to export.
    out : path
        Output directory; must not exist or be empty.
    check : bool
        Also build (C: with :data:`~eha_design.export.c.STRICT_FLAGS`) and replay the vectors
        in the written directory.
    cc : str, optional
        C compiler for ``check`` (default ``$CC``, ``cc``, ``gcc``, ``clang``).
    progress : callable, optional
        ``progress(text)`` is called as each stage starts.

    Raises
    ------
    ExportError
        Bad request or output directory (before any work).
    """
    from .consistent import make_consistent
    from .vectors import record_vectors

    say = progress or (lambda text: None)
    out = check_target(out)
    say("make consistent: building the controller")
    bundle = make_consistent(spec)
    say(f"recording test vectors (cases {', '.join(map(str, spec.cases))})")
    rec = record_vectors(bundle)
    if rec.status != "ok":
        return ExportResult("failed", rec.message)
    say(f"generating and rendering the {spec.target} target")
    files = render_files(bundle, rec.vectors)
    existed = out.is_dir()  # (then empty: check_target)
    created = make_folders(out.resolve().parent)
    written = False
    try:
        write_tree(files, out)
        written = True
        names = tuple(sorted(files))
        result = ExportResult("ok", f"wrote {len(files)} files to {out} ({rec.message})", out, names)
        return _checked(spec, out, rec, names, result, cc, say) if check else result
    except BaseException:
        # Interrupted before the check's verdict: the export is taken back whole, and the
        # folders made for it (it left the sources without their check, and a re-run was
        # refused because --out was not empty). A verdict, pass or fail, keeps the tree.
        # Only its own tree: when write_tree failed, what is at --out is another process's.
        if written:
            shutil.rmtree(out, ignore_errors=True)
            if existed:
                out.mkdir(exist_ok=True)  # the empty folder it was
        remove_folders(created)
        raise


def _checked(spec: ExportSpec, out: Path, rec, names: tuple, result: "ExportResult", cc, say) -> "ExportResult":
    """The written export built (C: strict flags) and its vectors replayed: ``result`` with the
    replay's figures, or a failed result that says why."""
    say("building and replaying the vectors")
    vec = [f"{VECTOR_DIR}/{v.file_name}" for v in rec.vectors]
    if spec.target == "c":
        from . import c

        built = c.compile_program(out, "check", cc=cc)
        if not built.ok:
            return ExportResult("failed", f"wrote {out}, but it does not compile cleanly: {built.output.strip()}",
                                out, names)
        res = c.run_check(built.executable, vec, cwd=out)
        dev_u, dev_c, ok = res.max_dev_u, res.max_dev_c, res.passed
    else:
        from . import python

        res = python.run_check(out, vec)
        dev_u, dev_c, ok = res.max_dev_u, res.max_dev_c, res.passed
    text = f"replay: command deviation {dev_u:.3e}, state deviation {dev_c:.3e} (tolerance {TOLERANCE:.0e})"
    if not ok:
        return ExportResult("failed", f"wrote {out}; the replay check FAILED: {text}", out, names, res)
    return ExportResult("ok", f"{result.message}; {text}", out, names, res)

"""Speed of the exported controller: nanoseconds per step, C beside Python (asserts nothing)."""

from __future__ import annotations

import statistics
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Mapping

from .timing import Timing


@dataclass(frozen=True)
class StepTiming(Timing):
    """Time per controller step of several implementations.

    ``runs`` (inherited) are the C library's seconds per step, one per run;
    ``per_variant`` maps each implementation to its seconds per step per run.
    """

    per_variant: Mapping[str, tuple[float, ...]] = field(default_factory=dict)

    def line(self) -> str:
        parts = [f"{name} {statistics.median(r) * 1e9:.0f} ns ({len(r)} runs)" for name, r in self.per_variant.items()]
        note = f"; {self.note}" if self.note else ""
        return f"{self.name}: median per step: {', '.join(parts)}{note}"


def _per_step(fn, n_steps: int, repeat: int) -> tuple[float, ...]:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append((time.perf_counter() - t0) / n_steps)
    return tuple(out)


def bench_export(repeat: int = 5, duration: float = 0.2, cc: str | None = None) -> StepTiming:
    """Time one controller step: compiled C (-O2, timed in C), CasADi from Python, exported Python;
    and the C step of the exact-derivative controller and of the shipped gains' controller.

    The C library is exported to a temporary directory with Case 1 cut to ``duration``
    seconds as its vectors; its ``bench.c`` replays them (at least 2e5 steps per run) and
    reports the median of ``repeat`` runs. The Python variants step along the same
    recorded inputs.

    Parameters
    ----------
    repeat : int
        Runs per implementation.
    duration : float
        Length of the replayed Case 1 segment [s].
    cc : str, optional
        C compiler (default ``$CC``, ``cc``, ``gcc``, ``clang``).
    """
    import importlib.util
    import subprocess

    from ..controllers import shipped_gains
    from ..controllers.gains import default_gains
    from ..plant.params import builtin_plant
    from ..export import c
    from ..export.consistent import make_consistent
    from ..export.pipeline import render_files, write_tree
    from ..export.spec import ExportSpec
    from ..export.vectors import record_vectors

    per: dict[str, tuple[float, ...]] = {}
    notes = []

    def c_runs(bundle, vec, folder: Path, label: str) -> None:
        out_c = write_tree(render_files(bundle, (vec,), "c"), folder)
        built = c.compile_program(out_c, "bench", cc=cc)
        if built.ok:
            proc = subprocess.run([str(built.executable), f"vectors/{vec.file_name}", str(repeat)], cwd=out_c,
                                  capture_output=True, text=True, check=True)
            runs_line = next(ln for ln in proc.stdout.splitlines() if ln.startswith("RUNS"))
            per[label] = tuple(float(w) * 1e-9 for w in runs_line.split()[1:])
            if not notes:
                notes.append(f"C: {' '.join(c.STRICT_FLAGS)}, {built.command[0]}")
        else:
            notes.append(f"{label} not built: {built.output.strip().splitlines()[:1]}")

    spec = ExportSpec(default_gains("vdc"), builtin_plant(), "c", cases=(1,), duration=duration)
    bundle = make_consistent(spec)

    def instructions(b) -> str:  # the C step's work a sample, and once (its prepare)
        return (f"{b.split.core.n_instructions()} instructions a sample + {b.split.prep.n_instructions()} "
                f"when the params change (the whole step {b.step.n_instructions()})")

    vec = record_vectors(bundle).vectors[0]
    with tempfile.TemporaryDirectory(prefix="eha_bench_") as tmp:
        c_runs(bundle, vec, Path(tmp, "c"), "C (-O2)")
        # the exact-derivative controller (the seed's method), C only
        exact = make_consistent(ExportSpec(default_gains("vdc"), builtin_plant(), "c", cases=(1,),
                                           duration=duration, derivatives="exact"))
        c_runs(exact, record_vectors(exact).vectors[0], Path(tmp, "c_exact"), "C exact derivatives (-O2)")
        # the shipped controller, whose file may build another loop (its flat rates)
        shipped = make_consistent(ExportSpec(shipped_gains("vdc"), builtin_plant(), "c", cases=(1,), duration=duration))
        c_runs(shipped, record_vectors(shipped).vectors[0], Path(tmp, "c_shipped"), "C shipped gains (-O2)")
        notes.append(f"C step {instructions(bundle)}; exact derivatives {instructions(exact)}; "
                     f"shipped gains {instructions(shipped)}")

        ctrl, g, q = bundle.controller, bundle.g, bundle.q
        n = min(vec.n_samples, 2000)
        Y, R = vec.y[:n], vec.r[:n]

        def casadi_loop() -> None:
            cc_ = vec.c[0]
            for k in range(n):
                _, cc_, _ = ctrl.step(cc_, Y[k], R[k], g, q)

        per["CasADi from Python"] = _per_step(casadi_loop, n, repeat)

        out_py = write_tree(render_files(bundle, (vec,), "python"), Path(tmp, "py"))
        s_ = importlib.util.spec_from_file_location("eha_vdc_bench_module", out_py / "eha_vdc.py")
        mod = importlib.util.module_from_spec(s_)
        s_.loader.exec_module(mod)
        p = mod.default_params()

        def python_loop() -> None:
            st = mod.State()
            mod.init(st, p, Y[0], R[0])
            for k in range(n):
                mod.step(st, p, Y[k], R[k])

        per["exported Python"] = _per_step(python_loop, n, repeat)
    runs = per.get("C (-O2)", (float("nan"),))
    return StepTiming("controller step (export)", runs, "; ".join(notes), dict(per))

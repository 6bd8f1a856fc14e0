"""The main job: verification, every case for every controller, figures, C export, one report.

This module only drives the pipeline (verify, simulate, metrics, plots, linearisation,
export); it computes nothing of its own. :func:`write_report` writes the whole report
into a temporary folder and renames it into place, so an interrupted run leaves the
previous report untouched.
"""

from __future__ import annotations

import csv
import io
import json
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

CONTROLLERS = ("vdc", "pid", "rsmc")
RUNS = CONTROLLERS
CASES = (1, 2, 3, 4, 5)
#: Cases of the short ideal-against-typical comparison.
COMPARED_CASES = (1, 3, 5)
LABELS = {"vdc": "VDC (adaptive)", "pid": "cascade PID", "rsmc": "sliding mode (RSMC)"}


@dataclass(frozen=True)
class ReportResult:
    """Outcome of :func:`write_report`: where it went, the table rows, what held."""

    out: Path
    rows: tuple[dict, ...]
    proof_holds: bool
    export_passed: bool | None
    wall_time_s: float
    message: str


def _fig_save(fig, path: Path) -> str:
    from .plots import PNG_DPI

    fig.savefig(path, dpi=PNG_DPI)
    if getattr(fig.canvas, "manager", None) is not None:  # a pyplot figure: release it
        import matplotlib.pyplot as plt

        plt.close(fig)
    return path.name


def _fmt(v: float | None, scale: float, digits: int = 4) -> str:
    return "diverged" if v is None else f"{v * scale:.{digits}g}"


#: Noise seed of every run of the report (the tuner never tunes on it).
NOISE_SEED = 0


def write_report(out: str | Path, *, retune: bool = False, duration: float | None = None,
                 export_c: bool = True, progress: Callable[[str], None] | None = None,
                 sensors: str = "typical", timings: bool = True) -> ReportResult:
    """Run the main job and write ``out/report.md`` with tables, CSV and figures.

    Parameters
    ----------
    out : path
        Report folder (replaced as a whole when the run completes).
    retune : bool
        Tune vdc, pid and rsmc first (the shipped commands) and report with those gains.
    duration : float, optional
        Cut every case to its first ``duration`` seconds (a quick look; the shipped
        report uses the full cases).
    export_c : bool
        Export the VDC controller to C and run its replay check.
    progress : callable, optional
        Receives a line per step.
    timings : bool
        Write the wall time into ``report.md`` (``False``: identical calls write identical files).
    sensors : str
        Sensor profile of the runs (:func:`eha_design.controllers.sensors.load_sensors`); the ideal
        profile is run beside it on :data:`COMPARED_CASES`.
    """
    from ..controllers.sensors import load_sensors
    from ..io import in_parallel, make_folders, remove_folders
    from ..plant.params import builtin_plant

    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    out = Path(out).resolve()  # the export builds and runs its check inside it
    plant = builtin_plant()
    profile = load_sensors(sensors)
    created = make_folders(out.parent)  # taken back if the report does not finish
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        md: list[str] = ["# eha_design report", ""]
        md.append(f"Plant `{plant.source}`; cases {', '.join(map(str, CASES))}; controllers "
                  f"{', '.join(LABELS[c] for c in RUNS)}. Made by `eha-design report`"
                  + (" --retune" if retune else "") + ".")
        md.append("")
        def simulations():
            gains = _gains(retune, plant, sensors, profile, tmp, say)
            runs = _Runner(plant, gains, profile, say)
            runs.all_cases(duration)
            return gains, runs

        def proof():
            result, text = _proof_section(say)
            return result.holds, text

        # the proof (SymPy, ~4 s) in a second process while this one simulates
        (gains, runs), (holds, text) = in_parallel(simulations, proof)
        md += text
        md += _gains_section(gains, profile, plant)
        _write_csv(tmp / "comparison.csv", runs.rows + runs.ideal_rows + runs.robust_rows)
        md += _comparison_section(runs)
        refs, scheduled = _causal_refs(runs)
        md += _causal_section(runs, refs, scheduled)
        md += _effort_matched_section(runs, refs, tmp)
        md += _piston_mode_section(runs, scheduled)
        stiffness, bandwidth = _frequency_sweeps(runs)
        md += _stiffness_section(runs, stiffness, tmp)
        md += _bandwidth_section(runs, bandwidth, tmp)
        md += _modes_section(runs, tmp)
        md += _figures_section(runs, refs, tmp)
        export_ok = None
        if export_c:
            export_ok, text = _export_section(gains["vdc"], plant, duration, tmp, out, say)
            md += text
        wall = time.perf_counter() - t0
        md += ["---", f"Generated in {wall:.0f} s." if timings else "Generated by `eha-design report`."]
        (tmp / "report.md").write_text("\n".join(md) + "\n")
        (tmp / "metrics.json").write_text(json.dumps(runs.rows + runs.ideal_rows + runs.robust_rows, indent=2) + "\n")
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        remove_folders(created)
        raise
    return ReportResult(out, tuple(runs.rows), holds, export_ok, wall,
                        f"report written to {out / 'report.md'} in {wall:.0f} s")


def _replace_dir(tmp: Path, out: Path) -> None:
    """Put the finished report ``tmp`` at ``out``, replacing the old one only now, as a whole."""
    if out.exists():
        old = out.with_name(f".{out.name}.old")
        if old.exists():
            shutil.rmtree(old)
        out.rename(old)
        tmp.rename(out)
        shutil.rmtree(old)
    else:
        tmp.rename(out)


def _proof_section(say) -> tuple[object, list[str]]:
    """Section 1: the machine-checked proof and the errata against the seed."""
    from ..vdc.design import load_design
    from ..vdc.errata import compute_errata
    from ..vdc.verification import verify

    say("verifying the stability proof ...")
    result = verify(load_design())
    errata = compute_errata(result)
    md = ["## 1. Stability proof (machine-checked)", "",
          f"**{'The proof holds' if result.holds else 'THE PROOF FAILS'}** for the seed's design "
          f"(`eha-design verify`). Weights cancelling the virtual power flows: "
          + ", ".join(f"`w{k + 1} = {w}`" for k, w in enumerate(result.weights)) + "; "
          "dissipation `dv_a/dt <= " + " ".join(f"- ({b}) e{k + 1}^2" for k, b in enumerate(result.dissipation))
          + "`.", "", f"{len(errata)} errata against the seed (full derivation: `derivations/`):", "",
          "| equation | printed | derived | explanation |", "|---|---|---|---|"]
    for e in errata:
        md.append("| " + " | ".join(x.replace("|", "\\|") for x in (e.equation, f"`{e.printed}`",
                                                                f"`{e.derived}`", e.explanation)) + " |")
    md.append("")
    return result, md


def _gains(retune: bool, plant, sensors: str, profile, tmp: Path, say) -> dict:
    """The gains of every controller: tuned now (and written into the report) or shipped."""
    from ..controllers import shipped_gains

    if not retune:
        return {name: shipped_gains(name, plant) for name in CONTROLLERS}
    from ..tuning.tuner import TuningConfig, tune

    gains = {}
    for name in CONTROLLERS:
        cfg = TuningConfig(controller=name, sensors=sensors)
        say(f"tuning {name} (cases {','.join(map(str, cfg.cases))}, sensors {profile.name}, "
            f"{cfg.max_iter} iterations) ...")
        r = tune(cfg, plant, progress=lambda s: say("  " + s))
        if r.gains is None:
            raise RuntimeError(f"tuning {name} found no valid gains: {r.message}")
        r.gains.write(tmp / f"{name}_tuned.json")
        gains[name] = r.gains
    return gains


def _gains_section(gains: dict, profile, plant) -> list[str]:
    """Section 2: where the gains come from, whether the VDC's projection bounds bracket the
    plants it runs, and what the sensors are."""
    from ..controllers.vdc import bounds_listed, outside_bounds
    from ..sim.cases import get_case

    md = ["## 2. Gains and sensors", ""]
    for name in RUNS:
        g = gains[name]
        md.append(f"- {LABELS[name]}: `{g.origin}` — {g.metadata.get('source', '')}")
    # The proof's stated premise (eha-design verify), shown here for the plants the report runs.
    plants = (plant, get_case(5).true_plant(plant))
    missed = [(p.source, items) for p in plants if (items := outside_bounds(gains["vdc"], p))]
    md += [""] + ([f"The VDC's projection bounds (`a_*`, `b_*` of its gains) bracket every true parameter of {plants[0].source} "
                   f"and of {plants[1].source}: its adaptation runs within the stability proof's premise (stated "
                   "by `eha-design verify`, checked here by `eha_design.controllers.vdc.outside_bounds`)."]
                  if not missed else
                  [f"**The VDC's projection bounds (`a_*`, `b_*` of its gains) miss the true parameters of " + "; ".join(
                      f"{src}: {bounds_listed(items)}" for src, items in missed) + "**: its estimates cannot reach them, and the stability "
                   "proof's premise does not hold there."])
    md += ["", f"Every run below reads the sensor profile **{profile.name}** (`--sensors`; noise seed "
           f"{NOISE_SEED}) unless it says otherwise: {profile.summary()}. Measured: "
           f"{', '.join(profile.measured)}; not measured: {', '.join(profile.unmeasured) or 'none'} "
           "(estimated by the observer that is part of each controller reading it, "
           "`eha_design.controllers.estimator`).", ""]
    return md


class _Runner:
    """The report's closed-loop runs and their metric rows: one controller (and one
    compiled loop) per kind, derivative mode and sensor profile."""

    def __init__(self, plant, gains: dict, profile, say):
        self.plant, self.gains, self.profile, self.say = plant, gains, profile, say
        self.built: dict = {}
        self.rows: list[dict] = []  # the profile's runs, then the seed's Table I gains
        self.ideal_rows: list[dict] = []
        self.robust_rows: list[dict] = []
        self.trajs: dict[tuple[str, int], object] = {}
        self.cases: dict = {}
        # robust to the profile, not tuned to it: the same gains, every noise doubled; two
        # samples of delay where the controller was built for the profile's one
        self.variants = {"noise x2": profile.scaled(noise=2.0, name=f"{profile.name}, noise x2"),
                         f"delay {profile.delay + 1}": profile.scaled(
                             delay=profile.delay + 1, name=f"{profile.name}, delay {profile.delay + 1}")}

    def controller(self, name: str, g, prof, derivatives=None):
        """The controller ``name`` built for profile ``prof`` with the options its gains ``g``
        record (:func:`~eha_design.controllers.gains.build_options`; the derivative mode
        ``derivatives`` if given), built once."""
        from ..controllers import get_controller
        from ..controllers.gains import build_options

        opts = build_options(g, derivatives)
        key = (name, tuple(sorted(opts.items())), prof if isinstance(prof, str) else prof.name)
        if key not in self.built:
            self.built[key] = get_controller(name, sensors=prof, **opts)
        return self.built[key]

    def run(self, name: str, case, g, prof, derivatives=None):
        from ..sim.simulation import simulate_closed_loop

        ctrl = self.controller(name, g, prof, derivatives)
        return simulate_closed_loop(ctrl, self.plant, case, g.vector(ctrl.gain_names), seed=NOISE_SEED, jit=None)

    def metrics(self, tr, case, label: str) -> dict:
        from ..sim.metrics import compute_metrics

        return compute_metrics(tr, case, label, case.true_plant(self.plant)).to_dict()

    def all_cases(self, duration: float | None) -> None:
        """Every case under the profile, then the comparisons (ideal, robust, Table I)."""
        from ..sim.cases import get_case

        for cnum in CASES:
            case = get_case(cnum)
            if duration is not None:
                case = case.truncated(min(duration, case.duration))
            self.cases[cnum] = case
            for name in RUNS:
                self.say(f"case {cnum}: {name} ...")
                tr = self.run(name, case, self.gains[name], self.profile)
                self.trajs[(name, cnum)] = tr
                self.rows.append(self.metrics(tr, case, name) | {"gains": self.gains[name].origin})
        self.ideal_runs()
        self.robust_runs()
        self.table1_runs()

    def ideal_runs(self) -> None:
        """The same gains with ideal sensors: what the sensors cost."""
        for cnum in COMPARED_CASES:
            for name in RUNS:
                self.say(f"case {cnum}: {name}, ideal sensors ...")
                tr = self.run(name, self.cases[cnum], self.gains[name], "ideal")
                self.ideal_rows.append(self.metrics(tr, self.cases[cnum], name) | {"gains": self.gains[name].origin})

    def robust_runs(self) -> None:
        """The controllers built for the profile, run under each of :attr:`variants`."""
        from ..sim.simulation import simulate_closed_loop

        for cnum in COMPARED_CASES:
            for name in RUNS:
                g = self.gains[name]
                for label, prof in self.variants.items():
                    self.say(f"case {cnum}: {name}, {label} ...")
                    ctrl = self.controller(name, g, self.profile)
                    tr = simulate_closed_loop(ctrl, self.plant, self.cases[cnum], g.vector(ctrl.gain_names),
                                              sensors=prof, seed=NOISE_SEED, jit=None)
                    self.robust_rows.append(self.metrics(tr, self.cases[cnum], name)
                                            | {"variant": label, "gains": g.origin})

    def table1_runs(self) -> None:
        """The seed's Table I gains on Case 1: its method as printed (ideal sensors), then as deployed."""
        from ..controllers.gains import builtin_gains

        table1 = builtin_gains("paper_table1.json")
        case1 = self.cases[1]
        for prof in ("ideal", self.profile):
            for deriv in ("exact", "filter"):
                tr = self.run("vdc", case1, table1, prof, deriv)
                pname = prof if isinstance(prof, str) else prof.name
                self.rows.append(self.metrics(tr, case1, f"vdc (Table I gains, {deriv}, {pname} sensors)")
                                 | {"gains": table1.origin})

    def row(self, name: str, cnum: int) -> dict:
        """The profile's row of controller ``name`` on case ``cnum``."""
        return next(r for r in self.rows if r["controller"] == name and r["case"] == cnum)


#: The columns of ``comparison.csv``.
CSV_COLUMNS = ("controller", "case", "sensors", "status", "rms_error_m", "max_abs_error_m", "error_hf_share",
               "at_limit_fraction",
               "du_rms_V", "i_rms_A", "hf_share", "peak_voltage_V", "peak_current_A", "peak_pressure_Pa",
               "diverged")


def _write_csv(path: Path, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.writer(buf)
    w.writerow(CSV_COLUMNS)
    for r in rows:
        w.writerow([r.get(c) for c in CSV_COLUMNS])
    path.write_text(buf.getvalue())


def _comparison_section(runs: _Runner) -> list[str]:
    """Section 3's tables: the profile's runs, ideal against the profile, the robustness."""
    from ..sim.metrics import AT_LIMIT_FLAG, HF_CUTOFF_HZ, HF_FLAG

    profile, variants = runs.profile, runs.variants
    md = ["## 3. Controllers compared", "",
          f"Sensors **{profile.name}**. Over each case's metric window (t >= 0.2 s; Case 5: the last 2 s): "
          "RMS and max tracking error, the share of the error's power above "
          f"{HF_CUTOFF_HZ:g} Hz (the piston mode's part of it: the references lie below 50 Hz), the share "
          "of samples with the voltage at its limit, the RMS "
          "sample-to-sample voltage change, the RMS current (copper loss) and the share of the voltage's "
          f"power above {HF_CUTOFF_HZ:g} Hz (and its RMS); peaks over the whole run; the limits are 270 V, 150 A, 28 MPa. "
          "A status other than `ok` says the run is not deployable (`eha_design.sim.metrics`: "
          f"`saturating` above {AT_LIMIT_FLAG * 100:g} % at the limit, `chattering` when the voltage's "
          f"content above the cutoff exceeds {HF_FLAG * 100:g} % of u_max RMS, `oscillating` for a "
          "sustained limit cycle of the current). "
          "[comparison.csv](comparison.csv).", "",
          "| controller | case | status | RMS error [um] | max error [um] | error HF [%] | at limit [%] | "
          "RMS du [V] | RMS i [A] | HF power [%] | peak I [A] | peak P [MPa] |",
          "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs.rows:
        md.append(f"| {r['controller']} | {r['case']} | {r['status']} | {_fmt(r['rms_error_m'], 1e6)} | "
                  f"{_fmt(r['max_abs_error_m'], 1e6)} | {_fmt(r['error_hf_share'], 100, 3)} | "
                  f"{_fmt(r['at_limit_fraction'], 100, 3)} | "
                  f"{_fmt(r['du_rms_V'], 1, 3)} | {_fmt(r['i_rms_A'], 1, 3)} | {_fmt(r['hf_share'], 100, 3)} | "
                  f"{_fmt(r['peak_current_A'], 1, 4)} | {_fmt(r['peak_pressure_Pa'], 1e-6, 3)} |")
    md += ["", "### Ideal against typical sensors", "",
           "The same gains with every state measured exactly and no delay (`--sensors ideal`, the "
           "proof's loop) and under the profile above:", "",
           f"| controller | case | RMS ideal [um] | at limit ideal [%] | RMS {profile.name} [um] | "
           f"at limit {profile.name} [%] | RMS du ideal [V] | RMS du {profile.name} [V] |",
           "|---|---|---|---|---|---|---|---|"]
    for ri in runs.ideal_rows:
        rt = runs.row(ri["controller"], ri["case"])
        md.append(f"| {ri['controller']} | {ri['case']} | {_fmt(ri['rms_error_m'], 1e6)} | "
                  f"{_fmt(ri['at_limit_fraction'], 100, 3)} | {_fmt(rt['rms_error_m'], 1e6)} | "
                  f"{_fmt(rt['at_limit_fraction'], 100, 3)} | {_fmt(ri['du_rms_V'], 1, 3)} | "
                  f"{_fmt(rt['du_rms_V'], 1, 3)} |")
    md += ["", "### Robust to the profile", "",
           f"The same controllers (built for {profile.name}) with every noise level doubled, and with "
           f"{profile.delay + 1} samples of delay where they expect {profile.delay}; RMS error and status, "
           "and the ratio to their own RMS under the profile:", "",
           "| controller | case | " + " | ".join(f"{v} RMS [um] | ratio | status" for v in variants) + " |",
           "|---|---|" + "---|---|---|" * len(variants)]
    for cnum in COMPARED_CASES:
        for name in RUNS:
            base = runs.row(name, cnum)["rms_error_m"]
            cells = []
            for v in variants:
                rr = next(r for r in runs.robust_rows if r["controller"] == name and r["case"] == cnum
                          and r["variant"] == v)
                ratio = rr["rms_error_m"] / base if rr["rms_error_m"] and base else float("nan")
                cells.append(f"{_fmt(rr['rms_error_m'], 1e6)} | {ratio:.2f} | {rr['status']}")
            md.append(f"| {name} | {cnum} | " + " | ".join(cells) + " |")
    md.append("")
    return md


#: The cases on which the VDC is held against the causal LQ reference: all of them; Case 3 with
#: either load model, the others have no load.
CAUSAL_CASES = (1, 2, 3, 4, 5)


def _causal_refs(runs: _Runner) -> tuple[dict, tuple]:
    """The causal LQ references, ``{(case, load model): CausalReference}``, Case 3 with each
    load model, the other cases with the spectrum one (they have no load); and the scheduled
    LQG's run on Case 1 (:func:`_scheduled_run`), in the same two processes."""
    from ..analysis.causal import LOAD_MODELS, causal_reference

    from ..io import shared

    keys = [(c, lm) for c in CAUSAL_CASES for lm in (LOAD_MODELS if c == 3 else LOAD_MODELS[:1])]

    def sweep(cnum: int, lm: str):
        runs.say(f"case {cnum}: causal LQ reference, load model {lm} ...")
        return causal_reference(runs.plant, runs.cases[cnum], load_model=lm, sensors=runs.profile, seed=NOISE_SEED)

    # the sweeps (2-5 s each) in two processes, weighted by the cases' lengths; the scheduled
    # LQG's one run weighs its compile (~10 s with an empty cache, ~1 s from it)
    jobs = [(runs.cases[c].duration, lambda c=c, lm=lm: sweep(c, lm)) for c, lm in keys]
    jobs.append((runs.cases[1].duration, lambda: _scheduled_run(runs)))
    values = shared(jobs)
    return dict(zip(keys, values[:-1])), values[-1]


def _causal_section(runs: _Runner, refs: dict, scheduled: tuple) -> list[str]:
    """Case 3, then the VDC on every case, beside causal references: what a causal controller
    that knows more reaches."""
    pid3 = runs.row("pid", 3)["rms_error_m"]
    md = ["### Beside causal references", "",
          "A discrete LQ tracker on the linearised plant (`eha-design causal`, `eha_design.analysis.causal`) "
          f"reads the same sensors ({runs.profile.name}; the unmeasured velocity from the same observer), "
          "the load cell, knows the exact nominal plant and, with the "
          "*spectrum* load model, how the random load is generated; with *persistent*, only "
          "that the load's rate persists, as the VDC's exact rates assume. Best of a sweep of its "
          "weights among the settings rated ok (at most 2 % of the window at the bus voltage, no "
          "chatter), on the exact plant within the same limits. A reference, not a bound "
          "(`eha-design bound` gives the preview optimum; `eha-design causal --horizon 50` "
          "the constrained MPC form with ideal sensors, slower).", "",
          "| controller | case 3 RMS error [um] | x tuned PID | at the bus [%] |", "|---|---|---|---|"]

    def pct(v) -> str:
        return f"{100 * v:.2g}" if v is not None else ""

    for name in RUNS:
        r = runs.row(name, 3)
        ratio = pid3 / r["rms_error_m"] if r["rms_error_m"] and pid3 else float("nan")
        md.append(f"| {LABELS[name]} | {_fmt(r['rms_error_m'], 1e6)} | {ratio:.2f} | {pct(r['at_limit_fraction'])} |")
    for (cnum, lm), ref in refs.items():
        if cnum != 3:
            continue
        b = ref.best
        if b is None:
            md.append(f"| causal LQ, {lm} load model | every setting diverged | | |")
            continue
        note = "" if ref.deployable else f"; no setting rated ok: the least error, {b.status}"
        md.append(f"| causal LQ, {lm} load model (rho {b.rho:g}, q_v {b.q_v:g}{note}) | {_fmt(b.rms_m, 1e6)} | "
                  f"{(pid3 / b.rms_m) if pid3 else float('nan'):.2f} | {pct(b.at_limit_fraction)} |")
    md += ["", "The VDC beside the same reference on every case (spectrum load model): "
           "the best setting rated ok, and for comparison the least error of the sweep, which "
           "under these sensors chatters or sits at the bus.", "",
           "| case | VDC RMS [um] | VDC RMS current [A] | LQ rated ok [um] (rho) | its RMS current [A] | VDC / LQ "
           "| LQ least error [um] (rho, status, at the bus [%]) |",
           "|---|---|---|---|---|---|---|"]
    for cnum in CAUSAL_CASES:
        ref = refs[(cnum, "spectrum")]
        row = runs.row("vdc", cnum)
        v = row["rms_error_m"]
        finite = [r for r in ref.runs if r.rms_m is not None]
        least = min(finite, key=lambda r: r.rms_m) if finite else None
        ok = ref.best if ref.best is not None and ref.deployable else None
        md.append(f"| {cnum} | {_fmt(v, 1e6)} | {_fmt(row['i_rms_A'], 1, 4)} | "
                  + (f"{_fmt(ok.rms_m, 1e6)} ({ok.rho:g}) | {_fmt(ok.i_rms_A, 1, 4)} | {v / ok.rms_m:.2f}" if ok and v
                     else "none rated ok | | ")
                  + (f" | {_fmt(least.rms_m, 1e6)} ({least.rho:g}, {least.status}, {pct(least.at_limit_fraction)})"
                     if least else " | every setting diverged") + " |")
    md.append("")
    r, _ = scheduled
    if r is not None and r.rms_m is not None:
        v = runs.row("vdc", 1)["rms_error_m"]
        rho, q_v = SCHEDULED_SETTING
        md += [f"This LQ is designed at one piston speed. Scheduled on the speed, with an extended Kalman "
               f"filter (`eha-design causal --schedule`, rho {rho:g}, q_v {q_v:g}), it reaches "
               f"{r.rms_m * 1e6:.3g} um on Case 1, rated {r.status}: the VDC's error is {v / r.rms_m:.3g} "
               f"times that (the section on the burst after a reversal says why).", ""]
    return md


#: The cases of the effort-matched comparison: the issue's "3x smaller error than the tuned PID
#: with no more effort" cases.
MATCHED_CASES = (1, 3, 5)


def _effort_matched_section(runs: _Runner, refs: dict, tmp: Path) -> list[str]:
    """The LQ reference held to the tuned PID's RMS current: what a causal tracker that knows
    more reaches without drawing more current than the PID, beside a third of the PID's error
    (a target of "3x smaller error with no more effort"); and the error-current trade-off of
    the LQ's sweep with the three controllers on it (``tradeoff.png``)."""
    from . import plots

    md = ["### Error against current", "",
          "Each setting of the LQ sweep above (spectrum load model) is a point of an error-current "
          "trade-off. Held to the tuned PID's RMS current, the best setting rated ok says how much "
          "smaller than the PID's an error can be at no more copper loss, with these sensors "
          "(`eha-design causal --controller pid` prints it; `CausalReference.within_current`).", "",
          "| case | PID RMS [um] | PID RMS i [A] | a third of it [um] | LQ within the PID's current [um] "
          "(rho, its RMS i [A]) | PID / LQ | VDC RMS [um] | VDC RMS i [A] |", "|---|---|---|---|---|---|---|---|"]
    panels = []
    for cnum in MATCHED_CASES:
        ref, pid, vdc = refs[(cnum, "spectrum")], runs.row("pid", cnum), runs.row("vdc", cnum)
        if pid["i_rms_A"] is None or pid["rms_error_m"] is None:
            md.append(f"| {cnum} | {pid['status']} | | | | | | |")
            continue
        m = ref.within_current(pid["i_rms_A"])
        cell = (f"{m.rms_m * 1e6:.4g} ({m.rho:g}, {m.i_rms_A:.1f}) | {pid['rms_error_m'] / m.rms_m:.2f}" if m is not None
                else "none rated ok draws that little" + (f" (the least: {ref.least_current:.1f} A)"
                                                          if ref.least_current is not None else "") + " | -")
        md.append(f"| {cnum} | {_fmt(pid['rms_error_m'], 1e6)} | {_fmt(pid['i_rms_A'], 1, 3)} | "
                  f"{_fmt(pid['rms_error_m'] / 3, 1e6)} | {cell} | {_fmt(vdc['rms_error_m'], 1e6)} | "
                  f"{_fmt(vdc['i_rms_A'], 1, 3)} |")
        # the best setting's q_v, in the sweep's order of rho: the trade-off as the voltage weight grows
        lq = ([(r.i_rms_A, r.rms_m) for r in ref.runs if r.status == "ok" and r.q_v == ref.best.q_v]
              if ref.best is not None else [])
        marks = [(LABELS[n], runs.row(n, cnum)["i_rms_A"], runs.row(n, cnum)["rms_error_m"]) for n in RUNS]
        panels.append((f"Case {cnum}", lq, [mk for mk in marks if mk[1] is not None and mk[2] is not None],
                       pid["i_rms_A"], pid["rms_error_m"] / 3))
    _fig_save(plots.tradeoff_figure(panels, f"sensors {runs.profile.name}"), tmp / "tradeoff.png")
    md += ["", "![error against current](tradeoff.png)", ""]
    return md


def _piston_mode_section(runs: _Runner, scheduled: tuple) -> list[str]:
    """Why every controller's error bursts after a reversal: the friction-undamped piston mode."""
    from ..analysis.piston_mode import piston_mode_sweep

    md = ["### Why the error bursts after every velocity reversal", "",
          "Every controller's error shows a burst at the piston mode's frequency after each "
          "reversal. " + _burst_share_sentence(runs), "",
          "The open-loop plant is unstable there: on the friction law's falling Stribeck "
          "branch, the load's damping is negative. The plant linearised at each piston speed "
          "(`eha_design.analysis.piston_mode`) gives:", ""]
    for label, plant in (("nominal plant", runs.plant), ("Case 5 true plant", runs.cases[5].true_plant(runs.plant))):
        s = piston_mode_sweep(plant)
        md.append(f"- {label} (`{plant.source}`): {s.summary()}.")
        if s.band is not None:
            md.append(f"  The pressure sensor's noise ({runs.profile.name}) is "
                      f"{runs.profile.signals['P_e'].noise / 1e3:g} kPa." if "P_e" in runs.profile.measured
                      else "  The pressure is not measured.")
    md += ["", "The cost of damping is linear in the amplitude: the drive cannot damp a burst once it "
           "has grown to micrometres, but it can keep it small by acting early (the cost is an estimate "
           "from the linearised plant). The preview optimum "
           "(`eha-design bound`), which knows the future, tracks through a reversal to nanometres "
           "without chatter; a causal LQ tracker (`eha-design causal`), designed at one piston speed, "
           "gets below the shipped controllers only with a command that chatters, with these sensors "
           "and even with ideal ones (measured in `eha_design.analysis.piston_mode`).", ""]
    md += _scheduled_paragraph(runs, scheduled)
    return md


def _burst_share_sentence(runs: _Runner) -> str:
    """How much of each controller's error the bursts are, from the comparison's runs (the
    share of the error's power above the chatter cutoff, ``error_hf_share``)."""
    from ..sim.metrics import HF_CUTOFF_HZ

    def shares(cnum: int) -> str:
        return ", ".join(f"{name} {_fmt(runs.row(name, cnum)['error_hf_share'], 100, 3)} %" for name in RUNS)

    return (f"How much of the error that is: the share of its power above {HF_CUTOFF_HZ:g} Hz "
            f"(\"error HF\" in the table above; the references lie below 50 Hz) is, on Case 1, "
            f"{shares(1)}; on Case 5, {shares(5)}; on Case 3, whose random load sets the error, {shares(3)}.")


#: The scheduled LQG's one setting in the report (``causal --schedule`` sweeps them all).
SCHEDULED_SETTING = (400.0, 0.1)


def _scheduled_run(runs: _Runner) -> tuple:
    """``(CausalRun or None, why not)``: the scheduled LQG's :data:`SCHEDULED_SETTING` on Case 1."""
    from ..analysis.scheduled import BLEND, infeasible_feedforward, scheduled_reference

    case = runs.cases[1]
    why = infeasible_feedforward(runs.plant, case)
    if why:
        return None, why
    runs.say("  scheduled LQG on case 1 ...")
    rho, q_v = SCHEDULED_SETTING
    return scheduled_reference(runs.plant, case, (rho,), (q_v,), sensors=runs.profile, seed=NOISE_SEED,
                               blends=(BLEND,)).runs[0], ""


def _scheduled_paragraph(runs: _Runner, scheduled: tuple) -> list[str]:
    """What holding the mode costs, measured: the scheduled LQG on Case 1 beside the VDC."""
    from ..sim.metrics import HF_CUTOFF_HZ

    r, why = scheduled
    rho, q_v = SCHEDULED_SETTING
    if r is None:
        return [f"The scheduled LQG (`causal --schedule`) is not run: {why}.", ""]
    if r.rms_m is None:
        return ["The scheduled LQG (`causal --schedule`) diverged on Case 1.", ""]
    v = runs.row("vdc", 1)
    return [f"A tracker that knows where the mode grows, the scheduled LQG (`eha-design causal --schedule`: "
            f"the LQ gain scheduled on the piston speed, an extended Kalman filter; rho {rho:g}, q_v {q_v:g}), "
            f"reaches on Case 1 ({runs.profile.name} sensors) {r.rms_m * 1e6:.3g} um RMS, against the "
            f"VDC's {v['rms_error_m'] * 1e6:.3g} um. Its command: "
            f"{r.du_rms_V:.3g} V RMS increments and {r.hf_rms_V:.3g} V above {HF_CUTOFF_HZ:g} Hz (the VDC: "
            f"{v['du_rms_V']:.3g} V and {v['hf_rms_V']:.3g} V), rated {r.status}. Holding the mode small "
            f"takes a command at its frequency that follows the filter's estimate of it; a filter that "
            f"trusts the exact model keeps that estimate's error, and so the command, small.", ""]


def _each_controller(runs: _Runner, sweep: Callable) -> list:
    """``sweep(controller, gains, plant, sensors=, seed=)`` (a frequency sweep of
    :mod:`eha_design.analysis`) of each of :data:`RUNS` with the report's gains and profile."""
    out = []
    for name in RUNS:
        g = runs.gains[name]
        ctrl = runs.controller(name, g, runs.profile)
        out.append(sweep(ctrl, g.vector(ctrl.gain_names), runs.plant, sensors=runs.profile, seed=NOISE_SEED))
    return out


def _frequency_sweeps(runs: _Runner) -> list[list]:
    """Each controller's dynamic stiffness and tracking frequency response: the two kinds of
    sweep (~3.5 s each) in two processes."""
    from ..analysis.bandwidth import tracking_response
    from ..analysis.stiffness import dynamic_stiffness
    from ..io import shared

    runs.say("dynamic stiffness and tracking frequency response ...")
    return shared([(1.0, lambda sweep=sweep: _each_controller(runs, sweep))
                   for sweep in (dynamic_stiffness, tracking_response)])


def _sweep_title(runs: _Runner) -> str:
    return f"{runs.plant.source}, sensors {runs.profile.name}"


def _stiffness_section(runs: _Runner, sweeps: list, tmp: Path) -> list[str]:
    """Each controller's dynamic stiffness (``sweeps``) against the locked pump's: where its
    loop rejects a load and where it amplifies it (:mod:`eha_design.analysis.stiffness`)."""
    from . import plots
    from ..analysis.stiffness import AMPLITUDE_N, VELOCITY_M_PER_S

    _fig_save(plots.stiffness_figure(sweeps, _sweep_title(runs)), tmp / "stiffness.png")
    md = ["### Dynamic stiffness", "",
          f"How far a load of {AMPLITUDE_N:g} N at one frequency moves the piston while it tracks a ramp at "
          f"{VELOCITY_M_PER_S:g} m/s (`eha-design stiffness`), beside the locked pump's: the cylinder on its "
          "oil column with the motor still, which is what every loop falls back to above its bandwidth. "
          "Where a controller's figure exceeds it, its loop amplifies the load.", "",
          "| f [Hz] | locked pump [um/kN] | "
          + " | ".join(f"{LABELS[s.controller]} [um/kN] | [A/kN]" for s in sweeps) + " |",
          "|---|---|" + "---|---|" * len(sweeps)]
    for k, p0 in enumerate(sweeps[0].points):
        cells = [f"{p0.f_hz:g}", f"{p0.locked_pump_m_per_N * 1e9:.3g}"]
        for s in sweeps:
            q = s.points[k]
            marks = ((" (below the position sensor's step)" if q.f_hz in s.unresolved else "")
                     + (" (at the drive's limits)" if q.limited else ""))
            cells += (["diverged", ""] if q.compliance_m_per_N is None else
                      [f"{q.compliance_m_per_N * 1e9:.3g}{marks}", f"{q.current_A_per_N * 1e3:.3g}"])
        md.append("| " + " | ".join(cells) + " |")
    md += [""] + [f"- {s.summary()}." for s in sweeps] + ["", "![dynamic stiffness](stiffness.png)", ""]
    return md


def _bandwidth_section(runs: _Runner, sweeps: list, tmp: Path) -> list[str]:
    """Each controller's tracking frequency response (``sweeps``,
    :mod:`eha_design.analysis.bandwidth`)."""
    from . import plots
    from ..analysis.bandwidth import AMPLITUDE_M

    _fig_save(plots.bandwidth_figure(sweeps, _sweep_title(runs)), tmp / "bandwidth.png")
    return (["### Tracking frequency response", "",
             f"`x/x_d` for a sinusoid of up to {AMPLITUDE_M * 1e3:g} mm on the same ramp (`eha-design bandwidth`). "
             "The motor must accelerate the pump for every oscillation, so the current grows with the square "
             "of the frequency; the sinusoid shrinks at high frequency to keep that current small and the "
             "piston sliding, so the figures are the loops' small-signal response.", ""]
            + [f"- {s.summary()}." for s in sweeps] + ["", "![tracking frequency response](bandwidth.png)", ""])


def _modes_section(runs: _Runner, tmp: Path) -> list[str]:
    """Each controller's closed-loop modes on the same ramp (:mod:`eha_design.analysis.modes`):
    the least damped one of the loop, where a load makes it ring; and the same with one more
    sample of delay than the controller was built for (the robustness variant: its RMS error
    alone does not show a loop that is close to ringing)."""
    from . import plots
    from ..analysis.modes import LIGHT_DAMPING, closed_loop_modes

    runs.say("closed-loop modes ...")
    late = runs.variants[f"delay {runs.profile.delay + 1}"]
    analyses, delayed = [], []
    for name in RUNS:
        g = runs.gains[name]
        ctrl = runs.controller(name, g, runs.profile)
        for out, prof in ((analyses, runs.profile), (delayed, late)):
            out.append(closed_loop_modes(ctrl, g.vector(ctrl.gain_names), runs.plant, prof))
    _fig_save(plots.modes_figure(analyses, LIGHT_DAMPING, _sweep_title(runs)), tmp / "modes.png")

    def cells(a) -> str:
        m = a.least_damped
        if a.growing is not None:
            return f"unstable ({a.growing.f_hz:.1f}{' Nyquist' if a.growing.nyquist else ''}) | {a.growing.damping:.3f}"
        return "- | -" if m is None else f"{m.f_hz:.1f}{' (Nyquist)' if m.nyquist else ''} | {m.damping:.3f}"

    md = ["### Closed-loop modes", "",
          "Each loop as it runs (plant, the sensors' filters and delay, estimators, controller) linearised on "
          "the same ramp, quantisation and noise left out, adaptation frozen (`eha-design modes`). A lightly "
          f"damped mode of the loop (damping under {LIGHT_DAMPING:g}; not one of the plant's own, which the loop "
          "leaves where they are) is where a load makes the loop ring: its stiffness peaks there, and a random "
          f"load's current with it. The last two columns: the same controllers with {late.delay} samples of "
          f"delay where they expect {runs.profile.delay}.", "",
          "| controller | least damped loop mode [Hz] | damping | states taking most part | "
          f"delay {late.delay}: mode [Hz] | damping |", "|---|---|---|---|---|---|"]
    for a, d in zip(analyses, delayed):
        m = a.least_damped
        states = "-" if m is None else ", ".join(f"{n} {p:.2f}" for n, p in m.states)
        md.append(f"| {LABELS[a.controller]} | {cells(a)} | {states} | {cells(d)} |")
    md += [""] + [f"- {a.summary()}." for a in analyses]
    md += [f"- with {late.delay} samples of delay, {d.summary()}." for d in delayed]
    md += ["", "![closed-loop modes](modes.png)", ""]
    return md


#: Relative drawing cost of the report's figures (an effort figure has four axes per run):
#: the weights by which :func:`_draw` shares them between two processes.
FIGURE_WEIGHT = {"effort": 3.0, "estimates": 1.5}


def _figures_section(runs: _Runner, refs: dict, tmp: Path) -> list[str]:
    """Section 4: per case the tracking error and the effort, the estimates on Case 5, what
    Case 5 excites, the linearised PID loop."""
    from . import plots
    from ..analysis.excitation import (INDEPENDENCE_MIN, SHARE_MIN, excitation_report, excitation_summary,
                                       excitation_table)
    from ..analysis.interop import loop_analysis
    from ..controllers.vdc import true_parameter_values
    from ..sim.cases import get_case

    plant, profile, trajs = runs.plant, runs.profile, runs.trajs
    runs.say("figures ...")
    md = ["## 4. Figures", ""]
    jobs: list[tuple[str, float, Callable]] = []  # (file name, weight, the figure's recipe)

    def figure(name: str, kind: str, recipe: Callable) -> str:
        jobs.append((name, FIGURE_WEIGHT.get(kind, 1.0), recipe))
        return name

    for cnum in CASES:
        case = runs.cases[cnum]
        curves = [(LABELS[n], trajs[(n, cnum)]) for n in RUNS]
        f1 = figure(f"case{cnum}_error.png", "error", lambda case=case, curves=curves: plots.tracking_error_figure(
            curves, case.window_start, title=f"Case {case.number}: {case.title}"))
        f2 = figure(f"case{cnum}_effort.png", "effort", lambda case=case, curves=curves: plots.voltage_current_figure(
            curves, plant.u_max, plant.i_max, title=f"Case {case.number}: control effort, sensors {profile.name}",
            window_start=case.window_start))
        md += [f"### Case {cnum}: {case.title}", "", f"![tracking error]({f1})", "", f"![effort]({f2})", ""]
        if cnum == 3 and refs[(3, "spectrum")].best is not None:
            b = refs[(3, "spectrum")].best
            pair = [(LABELS["vdc"], trajs[("vdc", 3)]),
                    (f"causal LQ, spectrum (rho {b.rho:g}, q_v {b.q_v:g})", refs[(3, "spectrum")].trajectory)]
            f5 = figure("case3_causal.png", "error", lambda case=case, pair=pair: plots.tracking_error_figure(
                pair, case.window_start, title="Case 3: VDC beside the causal LQ reference"))
            md += [f"![causal reference]({f5})", ""]
    true5 = true_parameter_values(get_case(5).true_plant(plant))
    # Case 5 is the uncertain plant: the estimates of the run meant for it.
    groups = next((c.aux.get("estimate_groups") for k, c in runs.built.items() if k[0] == "vdc"), None)
    f3 = figure("case5_estimates.png", "estimates", lambda: plots.estimates_figure(
        trajs[("vdc", 5)], true5, groups=groups, title=f"Case 5: {LABELS['vdc']}, estimates over their true values"))
    md += [f"### Parameter estimates ({LABELS['vdc']}, Case 5, uncertain plant, sensors {profile.name})", "",
           f"![estimates]({f3})", ""]
    exc = excitation_report(trajs[("vdc", 5)], runs.cases[5], plant)
    md += ["What the Case 5 reference excites (`eha_design.analysis.excitation`: each parameter's share of its "
           "subsystem's parametric effort and the part of its regressor the other parameters cannot "
           f"reproduce; excited: share >= {SHARE_MIN:g} and independence >= {INDEPENDENCE_MIN:g}), and how far "
           "each estimate went from its start towards its true value:", "", excitation_table(exc), "",
           excitation_summary(exc), ""]
    la = loop_analysis("pid", plant, runs.gains["pid"])
    f4 = figure("pid_bode.png", "bode", lambda: la.figure)
    md += ["### Linearised PID loop (python-control)", "",
           f"Gain margin {la.gain_margin:.3g} (a lower margin: the loop is conditionally stable), "
           f"phase margin {la.phase_margin:.1f} deg.", "", f"![bode]({f4})", ""]
    _draw(jobs, tmp)
    return md


def _draw(jobs: list[tuple[str, float, Callable]], folder: Path) -> None:
    """Draw and save every ``(file name, weight, recipe)`` in ``folder``, shared between this
    process and a forked one (:func:`eha_design.io.shared`): ~11 s of drawing on one core."""
    from ..io import shared

    shared([(weight, lambda name=name, recipe=recipe: _fig_save(recipe(), folder / name))
            for name, weight, recipe in jobs])


def _export_section(gains, plant, duration: float | None, tmp: Path, out: Path, say) -> tuple[bool, list[str]]:
    """Section 5: the VDC exported to C into ``vdc_c/`` and its replay check."""
    from ..export import ExportSpec, export

    say("exporting the VDC controller to C and running its replay check ...")
    res = export(ExportSpec(gains, plant, target="c", duration=None if duration is None else min(duration, 2.0)),
                 tmp / "vdc_c", check=True, progress=lambda s: say("  " + s))
    export_ok = res.status == "ok" and res.check is not None and res.check.passed
    dev = f"{res.check.max_dev_u:.3g}" if res.check is not None else "n/a"
    return export_ok, ["## 5. Exported C controller", "",
                       f"`vdc_c/` ({res.message.replace(str(tmp), str(out))}); replay of the recorded closed loops "
                       f"through the compiled C `step`: largest relative command deviation **{dev}** (required "
                       f"<= 1e-9): **{'pass' if export_ok else 'FAIL'}**. Build: `make -C vdc_c check`.", ""]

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
    fig.savefig(path, dpi=110)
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
                 sensors: str = "typical") -> ReportResult:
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
    sensors : str
        Sensor profile of the runs (:func:`eha_design.controllers.sensors.load_sensors`); the ideal
        profile is run beside it on :data:`COMPARED_CASES`.
    """
    from ..controllers.sensors import load_sensors
    from ..plant.params import builtin_plant

    say = progress or (lambda s: None)
    t0 = time.perf_counter()
    out = Path(out).resolve()  # the export builds and runs its check inside it
    plant = builtin_plant()
    profile = load_sensors(sensors)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        md: list[str] = ["# eha_design report", ""]
        md.append(f"Plant `{plant.source}`; cases {', '.join(map(str, CASES))}; controllers "
                  f"{', '.join(LABELS[c] for c in RUNS)}. Made by `eha-design report`"
                  + (" --retune" if retune else "") + ".")
        md.append("")
        result, text = _proof_section(say)
        md += text
        gains = _gains(retune, plant, sensors, profile, tmp, say)
        md += _gains_section(gains, profile)
        runs = _Runner(plant, gains, profile, say)
        runs.all_cases(duration)
        _write_csv(tmp / "comparison.csv", runs.rows + runs.ideal_rows + runs.robust_rows)
        md += _comparison_section(runs)
        refs = _causal_refs(runs)
        md += _causal_section(runs, refs)
        md += _piston_mode_section(runs)
        md += _figures_section(runs, refs, tmp)
        export_ok = None
        if export_c:
            export_ok, text = _export_section(gains["vdc"], plant, duration, tmp, out, say)
            md += text
        wall = time.perf_counter() - t0
        md += ["---", f"Generated in {wall:.0f} s."]
        (tmp / "report.md").write_text("\n".join(md) + "\n")
        (tmp / "metrics.json").write_text(json.dumps(runs.rows + runs.ideal_rows + runs.robust_rows, indent=2) + "\n")
        _replace_dir(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return ReportResult(out, tuple(runs.rows), result.holds, export_ok, wall,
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
        say(f"tuning {name} (cases 1-4, sensors {profile.name}, 30 iterations) ...")
        r = tune(TuningConfig(controller=name, sensors=sensors), plant, progress=lambda s: say("  " + s))
        if r.gains is None:
            raise RuntimeError(f"tuning {name} found no valid gains: {r.message}")
        r.gains.write(tmp / f"{name}_tuned.json")
        gains[name] = r.gains
    return gains


def _gains_section(gains: dict, profile) -> list[str]:
    """Section 2: where the gains come from and what the sensors are."""
    md = ["## 2. Gains and sensors", ""]
    for name in RUNS:
        g = gains[name]
        md.append(f"- {LABELS[name]}: `{g.origin}` — {g.metadata.get('source', '')}")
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

    def run(self, name: str, case, g, prof, derivatives=None):
        from ..controllers import get_controller
        from ..sim.simulation import simulate_closed_loop

        deriv = derivatives or g.metadata.get("options", {}).get("derivatives")
        opts = {"derivatives": deriv} if name == "vdc" and deriv else {}
        key = (name, deriv, prof if isinstance(prof, str) else prof.name)
        if key not in self.built:
            self.built[key] = get_controller(name, sensors=prof, **opts)
        ctrl = self.built[key]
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
                    ctrl = self.built.get((name, g.metadata.get("options", {}).get("derivatives"), self.profile.name))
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
CSV_COLUMNS = ("controller", "case", "sensors", "status", "rms_error_m", "max_abs_error_m", "at_limit_fraction",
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
          "RMS and max tracking error, the share of samples with the voltage at its limit, the RMS "
          "sample-to-sample voltage change, the RMS current (copper loss) and the share of the voltage's "
          f"power above {HF_CUTOFF_HZ:g} Hz (and its RMS); peaks over the whole run; the limits are 270 V, 150 A, 28 MPa. "
          "A status other than `ok` says the run is not deployable (`eha_design.sim.metrics`: "
          f"`saturating` above {AT_LIMIT_FLAG * 100:g} % at the limit, `chattering` when the voltage's "
          f"content above the cutoff exceeds {HF_FLAG * 100:g} % of u_max RMS, `oscillating` for a "
          "sustained limit cycle of the current). "
          "[comparison.csv](comparison.csv).", "",
          "| controller | case | status | RMS error [um] | max error [um] | at limit [%] | RMS du [V] | "
          "RMS i [A] | HF power [%] | peak I [A] | peak P [MPa] |",
          "|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in runs.rows:
        md.append(f"| {r['controller']} | {r['case']} | {r['status']} | {_fmt(r['rms_error_m'], 1e6)} | "
                  f"{_fmt(r['max_abs_error_m'], 1e6)} | {_fmt(r['at_limit_fraction'], 100, 3)} | "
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


def _causal_refs(runs: _Runner) -> dict:
    """Case 3's causal LQ references, one per load model."""
    from ..analysis.causal import LOAD_MODELS, causal_reference

    refs = {}
    for lm in LOAD_MODELS:
        runs.say(f"case 3: causal LQ reference, load model {lm} ...")
        refs[lm] = causal_reference(runs.plant, runs.cases[3], load_model=lm, sensors=runs.profile, seed=NOISE_SEED)
    return refs


def _causal_section(runs: _Runner, refs: dict) -> list[str]:
    """Case 3 beside causal references: what a causal controller that knows more reaches."""
    pid3 = runs.row("pid", 3)["rms_error_m"]
    md = ["### Case 3 beside causal references", "",
          "A discrete LQ tracker on the linearised plant (`eha-design causal`, `eha_design.analysis.causal`) "
          f"reads the same sensors ({runs.profile.name}; the unmeasured velocity from the same observer), "
          "the load cell, knows the exact nominal plant and, with the "
          "*spectrum* load model, how the random load is generated; with *persistent*, only "
          "that the load's rate persists, as the VDC's exact rates assume. Best of a sweep of its "
          "weights, on the exact plant within the same limits. A reference, not a bound "
          "(`eha-design bound` gives the preview optimum; `eha-design causal --horizon 50` "
          "the constrained MPC form with ideal sensors, slower).", "",
          "| controller | case 3 RMS error [um] | x tuned PID |", "|---|---|---|"]
    for name in RUNS:
        r = runs.row(name, 3)
        ratio = pid3 / r["rms_error_m"] if r["rms_error_m"] and pid3 else float("nan")
        md.append(f"| {LABELS[name]} | {_fmt(r['rms_error_m'], 1e6)} | {ratio:.2f} |")
    for lm, ref in refs.items():
        b = ref.best
        if b is None:
            md.append(f"| causal LQ, {lm} load model | every setting diverged | |")
            continue
        md.append(f"| causal LQ, {lm} load model (rho {b.rho:g}, q_v {b.q_v:g}) | {_fmt(b.rms_m, 1e6)} | "
                  f"{(pid3 / b.rms_m) if pid3 else float('nan'):.2f} |")
    md.append("")
    return md


def _piston_mode_section(runs: _Runner) -> list[str]:
    """Why every controller's error bursts after a reversal: the friction-undamped piston mode."""
    from ..analysis.piston_mode import piston_mode_sweep

    md = ["### Why the error bursts after every velocity reversal", "",
          "Every controller's error shows a burst at the piston mode's frequency after each "
          "reversal. The plant itself is unstable there: on the friction law's falling Stribeck "
          "branch, the load's damping is negative. The plant linearised at each piston speed "
          "(`eha_design.analysis.piston_mode`) gives:", ""]
    for label, plant in (("nominal plant", runs.plant), ("Case 5 true plant", runs.cases[5].true_plant(runs.plant))):
        s = piston_mode_sweep(plant)
        md.append(f"- {label} (`{plant.source}`): {s.summary()}.")
        if s.band is not None:
            most = plant.u_max / s.volts_per_um
            seen = (f"the pressure sensor's noise ({runs.profile.name}) is "
                    f"{runs.profile.signals['P_e'].noise / 1e3:g} kPa" if "P_e" in runs.profile.measured
                    else "the pressure is not measured")
            md.append(f"  Within the {plant.u_max:g} V bus the drive damps at most about {most:.2g} um of "
                      f"that oscillation, while {seen}.")
    md += ["", "So part of every controller's error here is beyond what the drive can damp within "
           "the bus voltage, seen through these sensors (an estimate from the linearised plant). "
           "The causal LQ tracker, which knows the plant, shows the same bursts "
           "(`eha-design causal --case 1`).", ""]
    return md


def _figures_section(runs: _Runner, refs: dict, tmp: Path) -> list[str]:
    """Section 4: per case the tracking error and the effort, the estimates on Case 5, what
    Case 5 excites, the linearised PID loop."""
    from . import plots
    from ..analysis.excitation import INDEPENDENCE_MIN, SHARE_MIN, excitation_report, excitation_table
    from ..analysis.interop import loop_analysis
    from ..controllers.vdc import true_parameter_values
    from ..sim.cases import get_case

    plant, profile, trajs = runs.plant, runs.profile, runs.trajs
    runs.say("figures ...")
    md = ["## 4. Figures", ""]
    for cnum in CASES:
        case = runs.cases[cnum]
        curves = [(LABELS[n], trajs[(n, cnum)]) for n in RUNS]
        f1 = _fig_save(plots.tracking_error_figure(curves, case.window_start, title=f"Case {cnum}: {case.title}"),
                       tmp / f"case{cnum}_error.png")
        f2 = _fig_save(plots.voltage_current_figure(curves, plant.u_max, plant.i_max,
                                                    title=f"Case {cnum}: control effort, sensors {profile.name}",
                                                    window_start=case.window_start),
                       tmp / f"case{cnum}_effort.png")
        md += [f"### Case {cnum}: {case.title}", "", f"![tracking error]({f1})", "", f"![effort]({f2})", ""]
        if cnum == 3 and refs["spectrum"].best is not None:
            b = refs["spectrum"].best
            pair = [(LABELS["vdc"], trajs[("vdc", 3)]),
                    (f"causal LQ, spectrum (rho {b.rho:g}, q_v {b.q_v:g})", refs["spectrum"].trajectory)]
            f5 = _fig_save(plots.tracking_error_figure(pair, case.window_start,
                                                       title="Case 3: VDC beside the causal LQ reference"),
                           tmp / "case3_causal.png")
            md += [f"![causal reference]({f5})", ""]
    true5 = {k[: -len("_hat")]: v for k, v in
             true_parameter_values(get_case(5).true_plant(plant)).items()}
    # Case 5 is the uncertain plant: the estimates of the run meant for it.
    f3 = _fig_save(plots.estimates_figure(trajs[("vdc", 5)], true5,
                                          title=f"Case 5: {LABELS['vdc']}, estimates (true values dashed)"),
                   tmp / "case5_estimates.png")
    md += [f"### Parameter estimates ({LABELS['vdc']}, Case 5, uncertain plant, sensors {profile.name})", "",
           f"![estimates]({f3})", ""]
    exc = excitation_report(trajs[("vdc", 5)], runs.cases[5], plant)
    md += ["What the Case 5 reference excites (`eha_design.analysis.excitation`: each parameter's share of its "
           "subsystem's parametric effort and the part of its regressor the other parameters cannot "
           f"reproduce; excited: share >= {SHARE_MIN:g} and independence >= {INDEPENDENCE_MIN:g}), and how far "
           "each estimate went from its start towards its true value:", "", excitation_table(exc), ""]
    la = loop_analysis("pid", plant, runs.gains["pid"])
    f4 = _fig_save(la.figure, tmp / "pid_bode.png")
    md += ["### Linearised PID loop (python-control)", "",
           f"Gain margin {la.gain_margin:.3g} (a lower margin: the loop is conditionally stable), "
           f"phase margin {la.phase_margin:.1f} deg.", "", f"![bode]({f4})", ""]
    return md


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

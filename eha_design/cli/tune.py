"""``eha-design tune``: tune a controller's gains by optimisation (IPOPT through CasADi)."""

from __future__ import annotations

import argparse
import sys

from ..numeric.vdc_stored import DERIVATIVE_MODES
from ..limits import MAX_NOISE_SEEDS, MAX_ROBUST, MAX_TUNE_ITER
from ..tuning.defaults import (CASES, CURRENT_WEIGHT, DU_REF, HF_MAX, HF_WEIGHT, INCREMENT_WEIGHT, TUNE_ADAPTATION,
                               FLAT_RATES, TUNE_FILTER)
from .common import (CONTROLLER_NAMES, OBSERVER_NAMES, add_sensor_arguments, case_list, check_out_file, finite_float,
                     nonneg_float, nonneg_int, path_arg, positive_int, share_float)


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "tune",
        help="tune a controller's gains over the simulated cases",
        description="Optimise log10 of the gains with IPOPT, exact gradients by CasADi AD through the "
        "sampled-data simulation (smooth surrogate plant), subject to the current and pressure limits; "
        "validate on the exact plant and write the gains file atomically. Exit 0 on success, 1 when "
        "no valid gains were found, 2 on bad input.",
    )
    p.add_argument("--controller", choices=CONTROLLER_NAMES, default="vdc")
    p.add_argument("--cases", type=case_list, default=None,
                   help="cases in the objective (default: those of the shipped gains, "
                   + "; ".join(f"{c} {','.join(map(str, v))}" for c, v in CASES.items()) + ")")
    p.add_argument("--plant", default=None, help="plant TOML file or built-in name (default li2018)")
    p.add_argument("--robust", type=nonneg_int, default=0,
                   help=f"extra plant samples around the nominal (default 0, at most {MAX_ROBUST}); tuned "
                   "on the nominal plant first, then a third as many iterations more with the samples")
    p.add_argument("--seed", type=nonneg_int, default=0, help="seed of the robust samples (default 0)")
    p.add_argument("--max-iter", type=positive_int, default=30,
                   help=f"IPOPT iterations in all on the nominal plant (default 30, at most {MAX_TUNE_ITER})")
    p.add_argument("--horizon", type=nonneg_float, default=0.6,
                   help="optimisation horizon: each case cut to its first HORIZON s (default 0.6; 0 = full cases)")
    p.add_argument("--short-horizon", type=nonneg_float, default=0.0,
                   help="a first stage on shorter horizons [s] (default 0: none)")
    p.add_argument("--derivatives", choices=DERIVATIVE_MODES, default="filter",
                   help="VDC: how the required values' rates are formed (default filter: exact "
                   "derivatives differentiate the sensors' noise and chatter)")
    p.add_argument("--flat-rates", type=share_float, default=None, metavar="K",
                   help="VDC, filter mode: the share in [0, 1] of the reference's flat-trajectory rates fed to "
                   "the command filters (default: " + ", ".join(f"{c} {v:g}" for c, v in FLAT_RATES.items())
                   + "; 0: the filters alone)")
    p.add_argument("--observer", choices=OBSERVER_NAMES, default=None,
                   help="model: the controller reads the nominal model's estimates of every state "
                   "(eha_design.controllers.model_observer); its gain is designed, not tuned")
    p.add_argument("--tune-filter", action=argparse.BooleanOptionalAction, default=None,
                   help="VDC: also tune the command-filter bandwidth, and the load filter's (omega_fl) when "
                   "the start sets it above 0 (default: "
                   + ", ".join(f"{c} {'yes' if v else 'no'}" for c, v in TUNE_FILTER.items()) + ")")
    p.add_argument("--tune-adaptation", action=argparse.BooleanOptionalAction, default=None,
                   help="VDC: also tune a common scale of the adaptation gains (default: "
                   + ", ".join(f"{c} {'yes' if v else 'no'}" for c, v in TUNE_ADAPTATION.items()) + ")")
    p.add_argument("--tune-shares", action="store_true",
                   help="VDC, filter mode: also tune the rate shares sigma_<subsystem> in (0, 1], the share of "
                   "each command filter's rate beyond the flat trajectory's that its law takes (default: kept "
                   "as started, 1)")
    p.add_argument("--start", type=path_arg, default=None, help="starting gains file (default: the starting gains)")
    p.add_argument("--no-jit", action="store_true", help="do not compile the loop (slower)")
    add_sensor_arguments(p, seed=False)
    p.add_argument("--noise-seeds", type=positive_int, default=2, metavar="K",
                   help="noise realisations per case and plant while optimising "
                   f"(default 2, at most {MAX_NOISE_SEEDS})")
    p.add_argument("--validation-seeds", type=positive_int, default=2, metavar="K",
                   help="fresh noise seeds of the validation on the nominal plant (default 2, at most "
                   f"{MAX_NOISE_SEEDS}; more catch gains that are good on some seeds only: measured, a tune "
                   "validated 0.71 um on Case 2's two seeds that gives 0.98 um on three others)")
    p.add_argument("--min-damping", type=finite_float, default=0.0, metavar="ZETA",
                   help="a floor on the damping ratio of the tuned loop's least damped mode (eha-design modes), "
                   "a constraint of the optimisation (default 0: none; the shipped VDC's is 0.569 at 74 Hz; "
                   "the one shipped before the flat rates rang at 79 Hz, 0.336, in its current on Case 3)")
    p.add_argument("--composite-in-loop", action="store_true",
                   help="VDC: optimise the loop with the composite update on, as it is validated (default: "
                   "held off while optimising; worth it with whole cases, --horizon 0, on an uncertain plant; ignored by pid, rsmc)")
    p.add_argument("--increment-weight", type=finite_float, default=None,
                   help=f"weight of the squared voltage increments (per {DU_REF:g} V) in the cost "
                   f"(default {INCREMENT_WEIGHT:g})")
    p.add_argument("--current-weight", type=finite_float, default=None,
                   help="weight of the scored window's mean square current over i_max squared (copper loss) "
                   f"in the cost (default {CURRENT_WEIGHT:g})")
    p.add_argument("--hf-weight", type=finite_float, default=None,
                   help="weight of the chatter term, the command's mean square above the chatter cutoff "
                   f"relative to the level flagged as chattering (default {HF_WEIGHT:g})")
    p.add_argument("--hf-max", type=finite_float, default=None,
                   help="constrain the command's RMS above the chatter cutoff to this fraction of the level "
                   "flagged as chattering, 0 for no constraint (default "
                   + ", ".join(f"{c} {v:g}" for c, v in HF_MAX.items()) + ", others none)")
    p.add_argument("--at-limit-max", type=finite_float, default=None,
                   help="largest share of the scored window at the voltage limit (default 0.02, the share "
                   "above which a run is flagged)")
    p.add_argument("--allow-worse", action="store_true",
                   help="write the gains even when they validate worse than the start on a tuning case")
    p.add_argument("--out", type=path_arg, required=True, help="gains JSON file to write")
    from .common import add_cache_argument

    add_cache_argument(p)
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from ..controllers import starting_gains
    from ..controllers.gains import load_gains
    from ..plant.params import load_plant
    from ..tuning.tuner import TuningConfig, check_floor, check_start, start_bounds_warnings, tune

    from ..controllers.sensors import load_sensors

    plant = load_plant(args.plant)
    load_sensors(args.sensors)  # a bad profile is refused before anything is compiled
    cfg = TuningConfig(controller=args.controller, cases=args.cases, robust=args.robust, seed=args.seed,
                       max_iter=args.max_iter, horizon=None if args.horizon == 0 else args.horizon,
                       short_horizon=args.short_horizon, derivatives=args.derivatives, flat_rates=args.flat_rates,
                       observer=args.observer,
                       tune_filter=args.tune_filter, tune_adaptation=args.tune_adaptation,
                       tune_shares=args.tune_shares, jit=not args.no_jit,
                       sensors=args.sensors, noise_seeds=args.noise_seeds, validation_seeds=args.validation_seeds,
                       composite_in_loop=args.composite_in_loop, min_damping=args.min_damping,
                       **{k: v for k, v in (("increment_weight", args.increment_weight),
                                            ("current_weight", args.current_weight),
                                            ("hf_weight", args.hf_weight), ("hf_max", args.hf_max),
                                            ("at_limit_max", args.at_limit_max)) if v is not None})
    check_floor(cfg, plant)  # a damping floor the plant's stroke cannot linearise: before anything is compiled
    start = load_gains(args.start) if args.start is not None else None
    if start is not None:
        check_start(cfg, plant, start)  # before anything is compiled
        for line in start_bounds_warnings(cfg, plant, start):
            print(line, file=sys.stderr)
    else:  # a plant the starting-gain rule fails on (m_e = 1e12): refused before the tuner starts
        starting_gains(cfg.controller, plant)
    check_out_file(args.out)
    for tag in ("rejected", "worse"):  # (a result may go beside --out: a folder there lost it after the work)
        check_out_file(_beside(args.out, tag), f"--out {args.out}: the file for {tag} gains,")
    result = tune(cfg, plant, start, progress=lambda s: print(s, flush=True))
    print()
    print(validation_table(result, cfg))
    notes = validation_notes(result, cfg)
    for line in notes:
        print(line)
    for line in validation_warnings(result):
        print(line, file=sys.stderr)
    if result.gains is not None or result.candidate is not None:
        line, below = modes_line(cfg, plant, result.gains or result.candidate)
        print(line)
        if below:
            print(f"warning: {below}", file=sys.stderr)
    print(f"status: {result.status} ({result.message}); {result.iterations} iterations, "
          f"{result.wall_time_s:.1f} s")
    if result.gains is None:
        where = ""
        if result.candidate is not None:
            aside = _beside(args.out, "rejected")
            result.candidate.write(aside)
            where = f"; the rejected gains are in {aside} to examine ({args.out} is left as it was)"
        print(f"eha-design: no valid gains: {result.message}{where}", file=sys.stderr)
        return 1
    if notes and not args.allow_worse:
        # Nothing is lost: the result goes beside the target, which keeps its old gains.
        aside = _beside(args.out, "worse")
        result.gains.write(aside)
        print(f"eha-design: the tuned gains validate worse than the start on case(s) "
              f"{', '.join(str(c.case) for c in result.cases if c.worse)}; {args.out} is left as it was, "
              f"the result is in {aside} (--allow-worse writes it to --out)", file=sys.stderr)
        return 1
    gains = result.gains
    if notes:  # written by --allow-worse: the recorded command must say so to reproduce the file
        gains = gains.with_metadata(source=gains.metadata["source"] + " --allow-worse")
    gains.write(args.out)
    print(f"wrote {args.out}")
    return 0


def _beside(out, tag: str):
    """Where a result that does not go to ``--out`` is written: beside it, ``NAME.tag.json``."""
    return out.with_name(out.stem + f".{tag}" + (out.suffix or ".json"))


def modes_line(cfg, plant, gains) -> tuple[str, str]:
    """The tuned loop's least damped mode (:mod:`eha_design.analysis.modes`): where a load will
    make it ring, which no RMS figure of the validation shows; and, when it lies below the
    tuning's damping floor (``--min-damping``: the optimisation's constraint, which IPOPT may
    not have met in its budget), a warning saying so (else "")."""
    from ..analysis.modes import closed_loop_modes
    from ..controllers import get_controller
    from ..controllers.gains import build_options
    from ..controllers.sensors import load_sensors
    from ..errors import EHAInputError

    profile = load_sensors(cfg.sensors)
    options = build_options(gains)
    if cfg.observer:
        options["observer"] = cfg.observer
    try:
        a = closed_loop_modes(get_controller(cfg.controller, sensors=profile, **options), gains, plant, profile)
    except EHAInputError as exc:  # a plant whose stroke the test ramp does not fit
        return f"closed-loop modes: not computed ({exc})", ""
    m = a.least_damped
    below = (f"the tuned loop's least damped mode ({m.where}, damping {m.damping:.3f}) lies below "
             f"--min-damping {cfg.min_damping:g}" if cfg.min_damping > 0 and m is not None
             and m.damping < cfg.min_damping else "")
    return f"closed-loop modes of the tuned gains (eha-design modes): {a.summary()}", below


def validation_table(result, cfg) -> str:
    """Start against tuned gains on fresh noise seeds of the nominal plant, and the tuned
    gains on fresh plant samples (the worst), case by case."""
    def um(v):
        return "diverged" if v is None else f"{v * 1e6:.4g}"

    def pct(v):
        return "-" if v is None else f"{v * 100:.2f}"

    def volt(v):
        return "-" if v is None else f"{v:.3g}"

    def cost(v):
        return "-" if v is None else f"{v:.3f}"

    head = (f"{'case':>4}  {'validation cost':>17}  {'RMS [um]':>19}  {'at limit [%]':>15}  {'RMS du [V]':>13}  "
            f"{'held-out plants':>22}  rated (before; after; held out)")
    sub = (f"{'':>4}  {'before':>8} {'after':>8}  {'before':>9} {'after':>9}  {'before':>7} {'after':>7}  "
           f"{'before':>6} {'after':>6}  {'RMS [um]':>11} {'lim [%]':>10}")
    lines = [f"validation on the exact plant, sensors {cfg.sensors}: nominal plant on "
             f"{cfg.validation_seeds} fresh noise seed(s); held out: {cfg.validation_plants} fresh plant "
             f"sample(s), worst", head, sub]
    for c in result.cases:
        lines.append(f"{c.case:>4}  {cost(c.validation_cost_before):>8} {cost(c.validation_cost_after):>8}  "
                     f"{um(c.rms_before_m):>9} "
                     f"{um(c.rms_after_m):>9}  {pct(c.at_limit_before):>7} {pct(c.at_limit_after):>7}  "
                     f"{volt(c.du_rms_before_V):>6} {volt(c.du_rms_after_V):>6}  {um(c.held_out_rms_m):>11} "
                     f"{pct(c.held_out_at_limit):>10}  {c.status_before}; {c.status_after}; "
                     f"{'-' if c.held_out_rms_m is None and c.held_out_status == 'ok' else c.held_out_status}")
    return "\n".join(lines)


def validation_notes(result, cfg) -> list[str]:
    """A note per case the tuned gains track worse than the start on the whole case.

    The optimiser sees short horizons of a smoothed plant, the validation the whole case
    on the exact one; they can disagree (measured: exact-mode VDC on
    ``tests/data/small_eha.toml``, case 4 0.189 -> 4.59 um, a saturated start-up; with
    ``--derivatives filter`` 1.01 -> 0.383 um).
    """
    from ..tuning.tuner import held_off

    # What the optimised loop left out that the validation has: name only what applies.
    gains = result.gains or result.candidate
    held = sorted(n for n, v in (gains.values.items() if gains is not None else ())
                  if held_off(cfg, n) and v != 0)
    causes = (["the tuning horizons"] if cfg.horizon is not None else []) + ["the noise seeds", "the smoothed plant"]
    if held:
        causes.append(f"the composite update ({', '.join(held)}, held off while optimising)")
    missed = ", ".join(causes[:-1]) + " or " + causes[-1]
    if cfg.controller == "vdc" and cfg.derivatives == "exact":
        hint = "try --derivatives filter"
    elif cfg.horizon is not None:
        hint = "try a longer --horizon (0: whole cases)"
    elif held and cfg.controller == "vdc":  # whole cases already: the update can identify there
        hint = "try --composite-in-loop"
    else:
        hint = "try other --cases or --noise-seeds, or another --start"

    def words(c) -> str:
        if c.rms_after_m is None:
            return "the tuned gains diverge on it where the start did not"
        if c.flagged and c.status_before == "ok":
            return f"the tuned gains' run is rated {c.status_after} where the start's was ok ({c.flags_after})"
        if c.validation_cost_after is not None and c.validation_cost_before is not None:
            return (f"the tuned gains validate worse than the start on the whole case (cost "
                    f"{c.validation_cost_after:.3f} against {c.validation_cost_before:.3f}; RMS "
                    f"{c.rms_after_m * 1e6:.4g} um against {c.rms_before_m * 1e6:.4g} um)")
        return (f"the tuned gains track it worse than the start on the whole case "
                f"({c.rms_after_m * 1e6:.4g} um against {c.rms_before_m * 1e6:.4g} um)")

    return [f"note: case {c.case}: {words(c)}: {missed} miss it; {hint}" for c in result.cases if c.worse]


def validation_warnings(result) -> list[str]:
    """A warning per case whose tuned gains' run is rated other than ok, as the start's was
    too (then not worse than the start, so written, but not a controller to deploy), and per
    case whose tuned gains' error spreads widely across the validation's noise seeds."""
    out = [f"warning: case {c.case}: the tuned gains' run is rated {c.status_after}, as the start's was "
           f"({c.flags_after}): not a controller to deploy" for c in result.cases if c.flagged and not c.worse]
    for c in result.cases:
        if c.seed_sensitive:
            lo, hi = c.rms_after_range_m
            out.append(f"warning: case {c.case}: the tuned gains' RMS error spreads {lo * 1e6:.3g}-{hi * 1e6:.3g} um "
                       "over the validation's noise seeds: good on some realisations only (more "
                       "--validation-seeds see more of it)")
    return out

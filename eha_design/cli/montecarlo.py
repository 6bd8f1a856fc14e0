"""``eha-design montecarlo``: a controller's robustness over the plant's spread and the sensor noise.

Runs ``--samples`` closed loops of a case on Dask (a local cluster of ``--workers``
processes, or ``--scheduler ADDRESS``), and writes in ``--out DIR``: ``campaign.json`` (the
arguments; a rerun with other ones is refused), ``chunks/`` (finished chunks; a rerun
completes an interrupted campaign), ``results.csv``, ``summary.json``, ``hist_rms.png``,
``rms_vs_<param>.png`` and ``report.md``. Every input is checked before anything is written.
"""

from __future__ import annotations

import argparse
import json
import sys
import time

from ..numeric.vdc_stored import DERIVATIVE_MODES
from ..limits import MAX_MC_CHUNK, MAX_MC_SAMPLES, MAX_MC_WORKERS
from .common import (CONTROLLER_NAMES as CONTROLLERS, add_reproducible_argument, add_sensor_arguments,
                     check_out_folder, controller_and_gains, path_arg, png_bytes, positive_float)


def add(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "montecarlo",
        help="closed loops over a plant-parameter spread and fresh noise, on Dask",
        description="Run --samples closed loops of a case with true plants drawn from a parameter "
        "spread (default: the uncertain plant's ranges of Case 5, log-uniform) and a fresh sensor-noise "
        "seed each, on a local Dask cluster or a scheduler; write the results table, quantiles, the "
        "failure probability with a confidence interval, figures and a report section to --out.",
    )
    p.add_argument("--case", required=True, metavar="N", help="simulation case 1-5")
    p.add_argument("--duration", type=positive_float, default=None,
                   help="cut the case to its first DURATION seconds (default: the whole case)")
    p.add_argument("--plant", default=None, help="nominal plant TOML file or built-in name (default li2018)")
    p.add_argument("--controller", required=True, metavar="C", help=f"controller: {', '.join(CONTROLLERS)}")
    p.add_argument("--gains", type=path_arg, default=None,
                   help="gains file (default: the shipped tuned gains, or the starting-gain rule)")
    p.add_argument("--derivatives", choices=DERIVATIVE_MODES, default=None,
                   help="VDC: how the required values' rates are formed (default: the gains file's)")
    p.add_argument("--samples", type=int, required=True, metavar="S",
                   help=f"closed loops to run (at most {MAX_MC_SAMPLES})")
    p.add_argument("--spread", type=path_arg, default=None, metavar="FILE",
                   help="TOML of distributions per plant parameter (default: the Case 5 ranges)")
    add_sensor_arguments(p, seed=False)
    add_reproducible_argument(p)
    p.add_argument("--seed", type=int, default=0, metavar="K",
                   help="seed of the campaign: sample i draws from SeedSequence([K, i]) (default 0)")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="a running Dask scheduler (tcp://host:port); default: a local cluster")
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help=f"processes of the local cluster (default 2, at most {MAX_MC_WORKERS})")
    p.add_argument("--chunk", type=int, default=8, metavar="M",
                   help=f"samples per task, run as one batch (default 8, at most {MAX_MC_CHUNK})")
    p.add_argument("--out", type=path_arg, required=True, metavar="DIR", help="output folder")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from ..controllers.registry import controller_entry
    from ..controllers.sensors import load_sensors
    from ..errors import CaseError, ControllerError
    from ..plant.params import load_plant
    from ..sim.cases import get_case
    from ..sim.montecarlo import Campaign, check_campaign_folder, load_spread

    # --- every input first: nothing is written before all of them are good ---------------
    if args.controller not in CONTROLLERS:
        controller_entry(args.controller)  # an unknown name: the registry's message
        raise ControllerError(f"--controller {args.controller}: a campaign runs {', '.join(CONTROLLERS)}")
    if not 1 <= args.samples <= MAX_MC_SAMPLES:
        raise CaseError(f"--samples {args.samples} must be in [1, {MAX_MC_SAMPLES}] (eha_design.limits.MAX_MC_SAMPLES)")
    if not 1 <= args.chunk <= MAX_MC_CHUNK:
        raise CaseError(f"--chunk {args.chunk} must be in [1, {MAX_MC_CHUNK}] (eha_design.limits.MAX_MC_CHUNK)")
    if args.scheduler is not None and args.workers is not None:
        raise CaseError("--workers is for the local cluster; the scheduler's workers are its own")
    workers = 2 if args.workers is None else args.workers
    if not 1 <= workers <= MAX_MC_WORKERS:
        raise CaseError(f"--workers {workers} must be in [1, {MAX_MC_WORKERS}] (eha_design.limits.MAX_MC_WORKERS)")
    if args.seed < 0:
        raise CaseError(f"--seed {args.seed} must be >= 0")
    case = get_case(args.case)
    if args.duration is not None:
        case = case.truncated(args.duration)
    plant = load_plant(args.plant)
    profile = load_sensors(args.sensors)
    spread = load_spread(args.spread, plant)
    check_out_folder(args.out)
    ctrl, gains, options = controller_and_gains(args.controller, args.gains, plant, args.derivatives, profile)
    campaign = Campaign(case, args.controller, dict(zip(ctrl.gain_names, gains.vector(ctrl.gain_names))),
                        profile, plant, spread, args.samples, seed=args.seed, chunk=args.chunk,
                        options=options)
    check_campaign_folder(campaign, args.out)

    # --- run --------------------------------------------------------------------------------
    from ..sim.montecarlo import dask_client, run_campaign, summarise, table_text

    def progress(line: str) -> None:
        print(line, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    where = f"scheduler {args.scheduler}" if args.scheduler else f"a local cluster of {workers} workers"
    progress(f"montecarlo: {args.samples} runs of case {case.number} ({case.duration:g} s), {args.controller}, "
             f"in {len(campaign.chunks())} chunks on {where}")
    with dask_client(args.scheduler, workers) as client:
        result = run_campaign(campaign, args.out, client, progress)
    elapsed = time.perf_counter() - t0

    # --- outputs (one set, the summary last) --------------------------------------------------
    from ..io import write_files
    from ..report import campaign as figs

    out = args.out
    summary = summarise(campaign, result.rows)
    if not args.reproducible:
        summary["timing"] = {"elapsed_s": round(elapsed, 3), "computed_runs": result.computed,
                             "runs_per_s": round(result.runs_per_s, 4) if result.computed else None,
                             "worker_cpu_s": round(result.cpu_s, 3),
                             "where": where}
    title = f"case {case.number}, {args.controller}, {args.samples} samples, plant {plant.source}"
    figures = {"hist_rms.png": figs.rms_histogram(result.rows, title)}
    for p in spread.parameters:
        figures[f"rms_vs_{p}.png"] = figs.rms_against(result.rows, p, getattr(plant, p), title)
    # One set, the summary last: interrupted, the folder keeps an earlier run's whole.
    write_files(out, {"results.csv": table_text(result.columns, result.rows),
                      **{name: png_bytes(fig) for name, fig in figures.items()},
                      "report.md": figs.markdown_section(summary, list(figures), None if args.reproducible else elapsed),
                      "summary.json": json.dumps(summary, indent=2) + "\n"})

    fp, dp = summary["failure_probability"], summary["divergence_probability"]
    q = summary["rms_error_m"]
    print(f"{args.samples} runs in {elapsed:.1f} s ({result.computed} computed now"
          + (f", {result.runs_per_s:.2f} runs/s" if result.computed else "") + ")")
    if q:
        print(f"RMS error 5/50/95 %: {q['q05'] * 1e6:.4g} / {q['q50'] * 1e6:.4g} / {q['q95'] * 1e6:.4g} um")
    print(f"not ok: {fp['count']}/{fp['of']} (95 % CI {fp['wilson95'][0] * 100:.2f}-{fp['wilson95'][1] * 100:.2f} %); "
          f"diverged or failed: {dp['count']}/{dp['of']} (95 % CI {dp['wilson95'][0] * 100:.2f}-"
          f"{dp['wilson95'][1] * 100:.2f} %)")
    iv = summary["invalid_plants"]
    if iv["count"]:
        print(f"warning: {iv['count']}/{iv['of']} samples drew a plant that breaks the plant's rules (status "
              "invalid_plant, not run): left out of the probabilities above", file=sys.stderr)
    ob, ed = summary.get("outside_projection_bounds"), summary.get("exact_parameters_differ")
    if ob and ob["count"]:
        print(f"warning: {ob['count']}/{ob['of']} samples draw a parameter outside the VDC's projection bounds "
              "(column outside_bounds): their adaptation runs outside the stability proof's premise", file=sys.stderr)
    if ed and ed["count"]:
        print(f"warning: {ed['count']}/{ed['of']} samples move a parameter the VDC takes as exactly known (column "
              "model_differs): its cancellations leave a residue outside the stability proof", file=sys.stderr)
    print(f"wrote {out}/: results.csv, summary.json, report.md, {len(figures)} figures")
    return 0

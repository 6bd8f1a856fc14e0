"""What the ``tests/measure_*.py`` scripts share: their list arguments, the gains file they run,
and the row of figures they print per run. Not collected by pytest."""

from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eha_design import builtin_plant  # noqa: E402
from eha_design.controllers import shipped_gains  # noqa: E402
from eha_design.controllers.gains import GainSet, load_gains  # noqa: E402
from eha_design.controllers.sensors import load_sensors  # noqa: E402
from eha_design.sim.cases import get_case  # noqa: E402
from eha_design.sim.metrics import compute_metrics  # noqa: E402
from eha_design.sim.simulation import simulate_closed_loop  # noqa: E402

#: The header of :func:`figures` (after the scripts' own columns).
FIGURES_HEAD = f"{'RMS [um]':>9} {'at limit':>9} {'RMS du [V]':>10} {'RMS i [A]':>9}"


def numbers(text: str, kind=float) -> list:
    """A comma-separated list argument (``"0,0.5,1"``) as numbers."""
    return [kind(v) for v in text.split(",") if v.strip()]


def vdc_gains(path: str | None, plant) -> GainSet:
    """The VDC gains file ``path``, or the shipped one."""
    return load_gains(path) if path else shipped_gains("vdc", plant)


def add_run_arguments(ap, cases: bool = True) -> None:
    """The scripts' common options: ``--cases`` (unless the script has its case), ``--gains``,
    ``--sensors``, ``--noise-seeds``."""
    if cases:
        ap.add_argument("--cases", default="1,2,3,4,5")
    ap.add_argument("--gains", help="VDC gains file (default: the shipped one)")
    ap.add_argument("--sensors", default="typical")
    ap.add_argument("--noise-seeds", default="0")


def run_inputs(a):
    """``(plant, gains, profile)`` of the parsed :func:`add_run_arguments`: li2018, the gains file
    and the sensor profile."""
    plant = builtin_plant()
    return plant, vdc_gains(a.gains, plant), load_sensors(a.sensors)


def figures(m) -> str:
    """A run's RMS error, at-limit share, RMS voltage increment and RMS current
    (:class:`eha_design.sim.metrics.RunMetrics`), under :data:`FIGURES_HEAD`."""
    return f"{m.rms_error_m * 1e6:9.4g} {m.at_limit_fraction * 100:8.2f}% {m.du_rms_V:10.3g} {m.i_rms_A:9.3g}"


def print_cases(label: str, ctrl, gains, plant, profile, cases: str, seeds: str) -> None:
    """Run the VDC ``ctrl`` with ``gains`` (a vector or a GainSet) on each case and noise seed of
    the list arguments ``cases``, ``seeds``, and print a row each, starting with ``label``."""
    for number in numbers(cases, int):
        case = get_case(number)
        for seed in numbers(seeds, int):
            traj = simulate_closed_loop(ctrl, plant, case, gains, sensors=profile, seed=seed)
            m = compute_metrics(traj, case, "vdc", plant)
            row = f"{label} {number:4d} {seed:4d}"
            print(f"{row}  diverged: {m.message}" if m.diverged else f"{row} {figures(m)}  {m.status}", flush=True)

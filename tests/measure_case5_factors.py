"""Which of Case 5's plant errors breaks a controller: one true-plant factor at a time (issue 14).

    PYTHONPATH=. python3 tests/measure_case5_factors.py [--gains FILE] [--derivatives MODE]
        [--observer model] [--sensors NAME|FILE] [--noise-seed S] [--set NAME=VALUE ...]

Case 5 runs its three sinusoids against a true plant that differs from li2018 in ten
parameters at once (:data:`eha_design.sim.cases.CASE5_TRUE_PLANT_FACTORS`). This runs
Case 5's reference and window once on the nominal plant and once per factor alone, and
prints the RMS error, the share at the voltage limit, the RMS voltage increment, the
status and the friction estimates at the end. Why: the exact-mode VDC holds Case 1's
piston-mode burst (the README's "Model observer") where the filter mode cannot, and
chatters on Case 5; the table says which plant error it does not survive. Asserts
nothing; not collected by pytest.

Measured 2026-12-18 (ideal sensors, noise seed 0):

- ``--gains tests/data/vdc_model_observer_hand.json --derivatives exact``: nominal
  0.083 um rated ok; ``F_s`` x 1.5 60.1 um, 20 % at the limit, chattering, although
  ``F_sc_hat`` ends at 1242 N of the true 1250; ``E_e`` x 0.6 4.09 um, 3.7 % at the
  limit, chattering; ``J_m`` x 1.2 and ``K_vis`` x 1.5 flagged (0.18, 0.46 um); the other
  six rated ok.
- the shipped file (filter mode, flat rates 1, ``sigma_cylinder`` 0.6): nominal 3.24 um; every
  factor rated ok, the worst ``F_s`` x 1.5 at 9.40 um (before the rate shares,
  ``tests/data/vdc_before_rate_shares.json``: 3.27 um, worst 9.41 um; the file shipped before the flat rates,
  ``tests/data/vdc_ringing_79hz.json``: 3.40 um, worst 9.34 um).
- the hand gains, exact, ``--observer model --sensors typical``: nominal 1.63 um rated ok;
  the motor's ``J_m`` x 1.2 (39.0 um, 11 % at the limit) and ``R_e`` x 1.2 (43.0 um, 15 %)
  chatter, and ``F_c`` x 1.5 is flagged (2.27 um): the observer predicts the motor with
  its nominal model; ``F_s`` x 1.5 is rated ok there (9.30 um).
"""

import argparse
import dataclasses
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from eha_design import builtin_plant  # noqa: E402
from eha_design.controllers import get_controller, shipped_gains  # noqa: E402
from eha_design.controllers.gains import build_options, load_gains  # noqa: E402
from eha_design.controllers.sensors import load_sensors  # noqa: E402
from eha_design.sim.cases import CASE5_TRUE_PLANT_FACTORS, get_case  # noqa: E402
from eha_design.sim.metrics import compute_metrics  # noqa: E402
from eha_design.sim.simulation import simulate_closed_loop  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gains", help="VDC gains file (default: the shipped one)")
    ap.add_argument("--derivatives", choices=("filter", "exact"), help="default: the gains file's")
    ap.add_argument("--observer", choices=("model",))
    ap.add_argument("--sensors", default="ideal")
    ap.add_argument("--noise-seed", type=int, default=0)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="override one gain")
    a = ap.parse_args()
    plant = builtin_plant()
    gains = load_gains(a.gains) if a.gains else shipped_gains("vdc", plant)
    options = {**build_options(gains, a.derivatives), **({"observer": a.observer} if a.observer else {})}
    mode = options.get("derivatives", "filter")
    profile = load_sensors(a.sensors)
    ctrl = get_controller("vdc", sensors=profile, **options)
    if a.observer:
        from eha_design.controllers.model_observer import with_designed_gain

        gains = with_designed_gain(gains, plant, ctrl)
    g = np.asarray(gains.vector(ctrl.gain_names), dtype=float)
    for item in a.set:
        name, value = item.split("=")
        g[ctrl.gain_names.index(name)] = float(value)
    base = get_case(5)
    print(f"Case 5's reference, one true-plant factor at a time; VDC ({mode}"
          f"{', model observer' if a.observer else ''}), gains {a.gains or 'shipped'}, sensors {profile.name}, "
          f"noise seed {a.noise_seed}")
    print(f"{'factor':>12} {'RMS [um]':>9} {'at limit':>9} {'RMS du [V]':>10} {'F_c_hat':>8} {'F_sc_hat':>8}  status")
    for name, factor in [(None, None), *CASE5_TRUE_PLANT_FACTORS.items()]:
        case = dataclasses.replace(base, true_plant_factors={} if name is None else {name: factor})
        traj = simulate_closed_loop(ctrl, plant, case, g, sensors=profile, seed=a.noise_seed)
        m = compute_metrics(traj, case, "vdc", plant)
        label = "none" if name is None else f"{name} x {factor:g}"
        if m.diverged:
            print(f"{label:>12}  diverged: {m.message}")
            continue
        print(f"{label:>12} {m.rms_error_m * 1e6:9.3f} {m.at_limit_fraction * 100:8.2f}% {m.du_rms_V:10.2f} "
              f"{traj.extra['F_c_hat'][-1]:8.0f} {traj.extra['F_sc_hat'][-1]:8.0f}  {m.status}", flush=True)


if __name__ == "__main__":
    main()

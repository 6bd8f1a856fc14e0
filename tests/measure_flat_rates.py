"""The filter-mode VDC with its command filters fed the flat trajectory's rates (issue 14).

    PYTHONPATH=. python3 tests/measure_flat_rates.py [--shares LIST] [--cases LIST]
        [--gains FILE] [--sensors NAME|FILE] [--noise-seeds LIST]

Why: on Case 2 (the 10 mm step) the VDC shipped before them was 1.59x the causal LQ (issue 14
asks for 1.5x). Its error is the piston lagging the move: over 0.2-0.3 s, the acceleration, 1.35 um
RMS (mean 1.15 um, 1 % of it above 250 Hz), 52 % of the case's squared error, against the
LQ's 0.24 um there. The lag is the command filters': a critically damped filter's rate lags a
ramping rate by 2/omega_f, and with ideal sensors the same error is 2.46, 1.23, 0.63 and
0.34 um at omega_f 325, 649 (that file's), 1300 and 2600 rad/s; under ``typical`` sensors
a wider filter chatters (README, "Velocity observer"). Fed a share ``k`` of each required
value's exact rate along the reference's flat trajectory (``get_controller("vdc",
flat_rates=k)``, :func:`eha_design.numeric.vdc_step._flat_rate`: noise-free, it needs no
wider filter), the filter's rate no longer lags that part. This runs a gains file (not
re-tuned for it) with each share and prints each case's RMS error, effort and status. The
shipped file is tuned with the share 1 (``tune --flat-rates 1``, the default): README, "Flat rates".
Asserts nothing; not collected by pytest.

Measured 2026-12-18 with ``--gains tests/data/vdc_ringing_79hz.json`` (the VDC shipped before
the flat rates, tuned without them), ``typical``, noise seed 0 (Case 2's causal LQ: 0.4165 um):

======  ========  ========  ========  ========  ========
share   Case 1    Case 2    Case 3    Case 4    Case 5
======  ========  ========  ========  ========  ========
0       2.904     0.6605    13.70     2.914     4.909
0.5     2.896     0.5016    13.69     2.741     4.883
1       2.932     0.4621    13.70     2.664     5.052
======  ========  ========  ========  ========  ========

(um; the voltage increments and the current within 10 % of the share 0's but Case 5's current
at the share 1, +13 %). The flat trajectory is the nominal model's: on Case 5's perturbed plant the
whole rate overshoots (5.05 um, past issue 14's 5 um), half of it does not.
"""

import argparse
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from measure_common import FIGURES_HEAD, add_run_arguments, numbers, print_cases, run_inputs  # noqa: E402

from eha_design.controllers import get_controller  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shares", default="0,0.5,1", help="flat-rate shares (default 0,0.5,1)")
    add_run_arguments(ap)
    a = ap.parse_args()
    plant, gains, profile = run_inputs(a)
    print(f"VDC (filter), gains {a.gains or 'shipped'}, sensors {profile.name}")
    print(f"{'share':>5} {'case':>4} {'seed':>4} {FIGURES_HEAD}  status")
    for share in numbers(a.shares):
        ctrl = get_controller("vdc", sensors=profile, derivatives="filter", flat_rates=share)
        g = np.asarray(gains.vector(ctrl.gain_names), dtype=float)
        print_cases(f"{share:5g}", ctrl, g, plant, profile, a.cases, a.noise_seeds)


if __name__ == "__main__":
    main()

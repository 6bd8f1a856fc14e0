"""The filter-mode VDC with a share of its command filters' rates (issue 14).

    PYTHONPATH=. python3 tests/measure_rate_shares.py [--shares LIST] [--subsystems LIST]
        [--cases LIST] [--gains FILE] [--sensors NAME|FILE] [--noise-seeds LIST]

Why: Case 3 (a fast load) cost the VDC shipped before the shares 50.5 A RMS against the PID's
25.5 A (issue 14 asks for no more effort than the PID). Case 5's compliance
(``tests/measure_case5_compliance.py``) pointed at the cylinder's law: with ``C_h_hat`` pinned (its
projection bounds) at 0.6 of its nominal value those gains tracked Cases 1, 3, 4 and 5 better,
on li2018 itself (ideal sensors, Case 1 2.869 against 2.901 um, Case 3 12.25 against 13.72 um,
a pinned ``C_h_hat`` scaling the whole term). In
that law ``C_h_hat`` multiplies the required pressure's rate, which the command filter estimates:
the flat trajectory's rate (noise-free, :func:`eha_design.numeric.vdc_step._flat_rate`) plus the
filtered rate of what feedback and the load add to the required pressure, which lags by about
``2/omega_f``. The gain ``sigma_<subsystem>`` in [0, 1] is the share of that second part the law
takes (1 in every gains file that does not set it: the filter's rate whole, the same values).
This runs a gains file, not re-tuned, with each share on the subsystems named and prints each
case's RMS error, effort and status. Asserts nothing; not collected by pytest.

Measured 2026-12-18 with ``--gains tests/data/vdc_before_rate_shares.json`` (the gains shipped
before the shares, tuned at 1), ``typical``, noise seed 0 (um, and A RMS on Case 3):

=======================  ======  ======  ============  ======  ======
sigma                    Case 1  Case 2  Case 3        Case 4  Case 5
=======================  ======  ======  ============  ======  ======
1 (as they were tuned)   2.899   0.512   13.75 / 50.5  2.613   4.885
cylinder 0.6             2.891   0.537   12.27 / 39.5  2.604   4.797
cylinder 0.3             2.887   0.505   13.83 / 32.4  2.582   4.881
motor_torque 0.6         2.890   0.611   14.58 / 42.5  2.592   4.905
motor_electrical 0.6     2.897   0.507   14.17 / 49.4  2.611   4.843
all three 0.6            2.890   0.546   14.25 / 33.9  2.596   4.919
=======================  ======  ======  ============  ======  ======

every run rated ok; ``sigma_cylinder`` 0.8 / 0.7 / 0.5 / 0.4: Case 3 12.48 / 12.23 / 12.55 /
13.10 um at 44.9 / 42.1 / 37.0 / 34.6 A, Case 5 4.814 / 4.798 / 4.812 / 4.840 um.

Tuned by the shipped recipe (the tuner's validation, two fresh noise seeds; the file before the
shares: 2.903 / 0.459 / 13.76 / 2.612 / 4.886 um on Cases 1-5, its least damped mode at 61.9 Hz,
damping 0.604):

* from the starting-gain rule's ``sigma_cylinder`` 0.6 (:data:`eha_design.controllers.vdc.PRESSURE_RATE_SHARE`),
  held: 2.895 / 0.445 / 11.06 / 2.572 / 4.784 um, the mode at 74.2 Hz, damping 0.569. This is
  the shipped file; run with noise seed 0: 2.892 / 0.488 / 11.06 at 42.2 A / 2.576 / 4.786 um
  (with its ``sigma_cylinder`` set to 1: 2.898 / 0.475 / 12.24 at 55.7 A / 2.595 / 4.878 um).
* ``--tune-shares`` from every share at 1: ``sigma_cylinder`` 0.73, ``sigma_motor_torque`` 0.99,
  ``sigma_motor_electrical`` 0.97; 2.890 / 0.433 / 11.66 / 2.598 / 4.795 um, the mode at 72.4 Hz,
  damping 0.532: the tuner finds the cylinder's share below 1 by itself.
* ``--tune-shares`` from the rule's: ``sigma_cylinder`` 0.70; 2.953 / 0.426 / 11.64 / 2.648 /
  4.887 um, the mode at 79.5 Hz, damping 0.374.

The shares are held unless asked: tuned, where they land depends on the start, and neither
start did better than the rule's 0.6 held on Cases 3 and 5.
"""

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from measure_common import FIGURES_HEAD, add_run_arguments, numbers, print_cases, run_inputs  # noqa: E402

from eha_design.controllers import get_controller  # noqa: E402
from eha_design.controllers.gains import build_options  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--shares", default="1,0.6,0.3", help="rate shares (default 1,0.6,0.3)")
    ap.add_argument("--subsystems", default="cylinder", help="the subsystems they are set on, comma-separated "
                    "(default cylinder; any of cylinder, motor_torque, motor_electrical)")
    add_run_arguments(ap)
    a = ap.parse_args()
    plant, gains, profile = run_inputs(a)
    ctrl = get_controller("vdc", sensors=profile, **build_options(gains))
    names = [f"sigma_{s.strip()}" for s in a.subsystems.split(",") if s.strip()]
    unknown = [n for n in names if n not in ctrl.gain_names]
    if unknown:
        sys.exit(f"--subsystems: {', '.join(unknown)} is not a gain of this VDC")
    print(f"VDC, gains {a.gains or 'shipped'}, sensors {profile.name}, shares on {', '.join(names)}")
    print(f"{'share':>5} {'case':>4} {'seed':>4} {FIGURES_HEAD}  status")
    for share in numbers(a.shares):
        g = dataclasses.replace(gains, values={**gains.values, **{n: share for n in names}})
        print_cases(f"{share:5g}", ctrl, g, plant, profile, a.cases, a.noise_seeds)


if __name__ == "__main__":
    main()

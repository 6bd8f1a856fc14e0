"""Case 5's oil compliance C_h: what learning it, or knowing it, does to the VDC's tracking (issue 14).

    PYTHONPATH=. python3 tests/measure_case5_compliance.py [--gammas LIST] [--known LIST]
        [--gains FILE] [--sensors NAME|FILE] [--noise-seeds LIST]

Why: issue 14 asks for Case 5 <= 5 um with every estimate the reference excites within 10 % of
its true value. The shipped VDC meets the first (4.786 um) and every estimate but ``C_h =
V_e/(4 E_e)``, which its flat rates excite (1.5 % of the cylinder's balance) and which it does
not learn (``gamma_cylinder = 0``, the starting-gain rule, :func:`eha_design.controllers.vdc.design_gains`):
``C_h_hat`` stays at the nominal value, 40 % below Case 5's true one (``E_e`` x 0.6).
This runs the gains file on Case 5

* with each ``gamma_cylinder`` of ``--gammas`` (the cylinder's composite update switched on), and
* with the cylinder's update off but the controller told a share of the true compliance from
  the start: its nominal ``E_e`` times each factor of ``--known`` (1: li2018's, 0.6: Case 5's
  true one; the flat trajectory and every estimate's start follow the nominal plant),

and prints the RMS error over the last 2 s, the RMS voltage increment and ``C_h_hat``'s end
value against the true one. Asserts nothing; not collected by pytest.

Measured 2026-12-18 with ``--gains tests/data/vdc_before_rate_shares.json`` (the gains shipped
before the rate shares, ``sigma`` 1), ``typical``, noise seed 0:

==================  ========  ==========  ===========
run                 RMS [um]  du [V]      C_h at end
==================  ========  ==========  ===========
gamma_cylinder 0    4.885     2.92        -40.0 %
gamma_cylinder 1000 4.912     3.08        -19.2 %
gamma_cylinder 3000 5.001     3.15        -11.1 %
gamma_cylinder 5000 5.030     3.17        -9.0 %
known, E_e x 0.8    4.987     3.06        -25.0 %
known, E_e x 0.6    5.255     3.27        0.0 %
==================  ========  ==========  ===========

So the cost is not the estimator's: told the true compliance from the start, the same gains
track worse (5.255 um) than with the wrong one, and with ``--sensors ideal`` too (4.831 um
off, 5.234 um told E_e x 0.6). There the part of the error above 250 Hz (the piston-mode
burst) stays 4.66 / 4.65 um and the part below doubles, 1.28 -> 2.40 um: the gains were tuned
with ``C_h_hat`` at its nominal value (the tuner holds the composite update off) and suit it.
Tuned with the fit in the loop (``tune ... --start`` the shipped file with ``gamma_cylinder``
3000 ``--composite-in-loop``, the shipped recipe otherwise): 5.000 / 4.998 / 4.991 um on noise
seeds 0 / 1 / 2 with ``C_h`` -10.9 / -11.0 / -10.9 %, both targets missed by about 1 %.

The shipped gains now (``sigma_cylinder`` 0.6, tuned with it: README, "Rate shares"), the same
runs: off 4.786 um; ``gamma_cylinder`` 300 / 1000 / 3000 / 5000 / 30000: 4.904 / 5.000 / 5.099 /
5.133 / 5.182 um with ``C_h`` -30.2 / -19.2 / -10.9 / -8.8 / -6.0 %; told ``E_e`` x 0.8 / 0.6:
4.863 / 5.101 um (ideal sensors: 4.781 off, 5.156 told). Re-tuned with the share, the gains
again suit the nominal ``C_h_hat`` they were tuned with.

A larger share with the update on (2026-12-18, ``--gammas 5000 --sigma-cylinder S``): ``S`` 0.3 /
0.45 / 0.6 / 0.75 / 0.9 / 1 gave 5.566 / 5.323 / 5.133 / 5.008 / 4.965 / 4.973 um, ``C_h``
-8.8 to -9.1 % each. At 0.9 both Case 5 targets hold on noise seeds 0 / 1 / 2 (4.965 / 4.961 /
4.947 um, ``C_h`` -9.0 %), but not for free: the RMS voltage increment 2.71 -> 3.23 V and the
RMS current 29.0 -> 32.0 A (the PID: 2.70 V, 26.0 A); on Case 3 11.06 um at 42.2 A -> 11.41 um
at 52.2 A; and on Case 2, where the plant is the nominal one and the step hardly excites the
compliance, ``C_h_hat`` wanders 22 % low (0.488 -> 0.613 um). Re-tuned from there by the
shipped recipe with ``--composite-in-loop``: Case 5 5.043 um, Case 3 12.18 um. Not shipped.
"""

import argparse
import dataclasses
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from measure_common import add_run_arguments, numbers, run_inputs  # noqa: E402

from eha_design.controllers import get_controller  # noqa: E402
from eha_design.controllers.gains import build_options  # noqa: E402
from eha_design.sim.cases import get_case  # noqa: E402
from eha_design.sim.metrics import compute_metrics  # noqa: E402
from eha_design.sim.simulation import simulate_closed_loop  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--gammas", default="0,1000,3000,5000", help="gamma_cylinder values (default 0,1000,3000,5000)")
    ap.add_argument("--known", default="0.8,0.6", help="factors on the controller's nominal E_e (default 0.8,0.6)")
    ap.add_argument("--sigma-cylinder", type=float, help="the cylinder's rate share in every run (default: the file's)")
    add_run_arguments(ap, cases=False)
    a = ap.parse_args()
    plant, gains, profile = run_inputs(a)
    case = get_case(5)
    true = case.true_plant(plant)
    C_h = true.V_e / (4 * true.E_e)
    ctrl = get_controller("vdc", sensors=profile, **build_options(gains))
    runs = [(f"gamma_cylinder {gam:g}", {"gamma_cylinder": gam}, plant) for gam in numbers(a.gammas)]
    runs += [(f"known, E_e x {f:g}", {"gamma_cylinder": 0.0}, dataclasses.replace(plant, E_e=plant.E_e * f))
             for f in numbers(a.known)]
    print(f"VDC, gains {a.gains or 'shipped'}, sensors {profile.name}, case 5 (true C_h {C_h:.4g} m^3/Pa)")
    print(f"{'run':<22} {'seed':>4} {'RMS [um]':>9} {'RMS du [V]':>10}  {'C_h at end':>10}  status")
    for label, change, nominal in runs:
        if a.sigma_cylinder is not None:
            change = {**change, "sigma_cylinder": a.sigma_cylinder}
        g = dataclasses.replace(gains, values={**gains.values, **change})
        for seed in numbers(a.noise_seeds, int):
            traj = simulate_closed_loop(ctrl, plant, case, g.vector(ctrl.gain_names), plant_nominal=nominal,
                                        sensors=profile, seed=seed)
            m = compute_metrics(traj, case, "vdc", plant)
            if m.diverged:
                print(f"{label:<22} {seed:4d}  diverged: {m.message}")
                continue
            end = traj.extra["C_h_hat"][-1] / C_h - 1
            print(f"{label:<22} {seed:4d} {m.rms_error_m * 1e6:9.4g} {m.du_rms_V:10.3g}  {end * 100:+9.1f}%  {m.status}",
                  flush=True)


if __name__ == "__main__":
    main()

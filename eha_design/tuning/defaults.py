"""The tuning objective's defaults (cases, weights, reference levels), in one place for the tuner
(:class:`eha_design.tuning.tuner.TuningConfig`) and the ``tune`` command's help, which must
not import CasADi to print them."""

#: The voltage increment [V] that costs ``increment_weight`` (the deployable controller's
#: target: an RMS sample-to-sample change of 5 V at 10 kHz, 2 % of a 270 V bus).
DU_REF = 5.0
#: Weight of the squared voltage increments over ``DU_REF`` (one unit = a tenfold error).
INCREMENT_WEIGHT = 0.2
#: Weight of the window's mean square current over ``i_max`` squared (copper loss, ``R_e i^2``;
#: one unit = a tenfold error). 0 by default: the shipped gains were tuned without it.
#: Measured, the VDC's shipped command with ``--current-weight 3`` (``simulate``, seed 0):
#: Case 3 12.5 um at 52.1 A RMS against the shipped 14.2 um at 66.1 A, but Case 5 6.17 um
#: against 5.49 and Case 1 3.01 against 2.92 (weights 1 and 10: Case 3 63.9 and 53.3 A).
CURRENT_WEIGHT = 0.0
#: Weight of the chatter term (the command's mean square above the chatter cutoff, relative
#: to the level at which a run is flagged as chattering).
HF_WEIGHT = 0.0
#: The chatter constraint by controller (``hf_max``: each run's RMS above the cutoff at most
#: this fraction of the flagged level; none for the others). The VDC's: its shipped gains
#: were tuned so. Measured on Cases 1-5, ``typical`` sensors, seed 0, filter bandwidth tuned:
#: without it Case 5 chattered (15.0 V above the cutoff against the flag's 13.5 V); with 1.0
#: it ran at 10.5 V and Case 5 at 5.49 um (a weight of 0.1 instead: 10.5 V, 5.84 um), and
#: every case stayed ``ok`` with every noise level doubled and with two samples of delay.
HF_MAX = {"vdc": 1.0}
#: Cases in the objective by controller: those its shipped gains were tuned on, so that
#: ``tune --controller C`` (and ``report --retune``) remakes them. The VDC has Case 5's
#: mismatched actuator too: tuned on Cases 1-4 alone it chattered there (17-27 V RMS above
#: the cutoff). Measured with Case 5 in the objective, the PID validated worse on Case 2
#: (0.79 um against 0.62) and the RSMC's held-out plants sat at the voltage limit up to 72 %
#: of the time, so theirs stay Cases 1-4.
CASES = {"vdc": (1, 2, 3, 4, 5), "pid": (1, 2, 3, 4), "rsmc": (1, 2, 3, 4)}
#: Whether the VDC's tuning also scales its adaptation gains (one common log-scale), as its
#: shipped gains were made. Measured on Cases 1-5 under ``typical`` sensors, seed 0 (with the
#: filter bandwidth held at 1000 rad/s and no chatter constraint, the recipe before): with it
#: 2.97 / 2.14 / 10.9 / 3.05 / 6.44 um, without it 3.02 / 5.60 / 12.1 / 3.21 / 7.97 um.
TUNE_ADAPTATION = {"vdc": True}
#: Whether the VDC's tuning also tunes its command-filter bandwidth ``omega_f``, as its
#: shipped gains were made. It trades the load rejection of Case 3 (a wide filter) against
#: the chatter of Case 5 (a narrow one). Measured (seed 0): held at 1000 rad/s, Case 5
#: chattered without the chatter constraint (17.3 V), and with one at 0.7 Case 3 went to
#: 28.6 um; tuned, with the constraint at 1.0, it went to 566 rad/s, Case 3 to 14.2 um.
TUNE_FILTER = {"vdc": True}
#: The share of each required value's rate along the reference's flat trajectory the VDC's
#: command filters are fed in filter mode (``flat_rates``, :func:`eha_design.numeric.vdc_step._flat_rate`),
#: as its shipped gains were made: the filters' lag then delays only what feedback adds
#: (measured, the shipped recipe with each share: README, "Flat rates").
FLAT_RATES = {"vdc": 1.0}

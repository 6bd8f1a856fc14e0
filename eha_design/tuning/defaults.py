"""The tuning objective's defaults (cases, weights, reference levels), in one place for the tuner
(:class:`eha_design.tuning.tuner.TuningConfig`) and the ``tune`` command's help, which must
not import CasADi to print them."""

#: The voltage increment [V] that costs ``increment_weight`` (the deployable controller's
#: target: an RMS sample-to-sample change of 5 V at 10 kHz, 2 % of a 270 V bus).
DU_REF = 5.0
#: Weight of the squared voltage increments over ``DU_REF`` (one unit = a tenfold error).
INCREMENT_WEIGHT = 0.2
#: Weight of the chatter term (the command's mean square above the chatter cutoff, relative
#: to the level at which a run is flagged as chattering).
HF_WEIGHT = 0.0
#: Cases in the objective by controller: those its shipped gains were tuned on, so that
#: ``tune --controller C`` (and ``report --retune``) remakes them. The VDC has Case 5's
#: mismatched actuator too: tuned on Cases 1-4 alone it chattered there (17-27 V RMS above
#: the cutoff). Measured with Case 5 in the objective, the PID validated worse on Case 2
#: (0.79 um against 0.62) and the RSMC's held-out plants sat at the voltage limit up to 72 %
#: of the time, so theirs stay Cases 1-4.
CASES = {"vdc": (1, 2, 3, 4, 5), "pid": (1, 2, 3, 4), "rsmc": (1, 2, 3, 4)}
#: Whether the VDC's tuning also scales its adaptation gains (one common log-scale), as its
#: shipped gains were made. Measured on Cases 1-5 under ``typical`` sensors, seed 0: with it
#: 2.97 / 2.14 / 10.9 / 3.05 / 6.44 um, without it 3.02 / 5.60 / 12.1 / 3.21 / 7.97 um.
TUNE_ADAPTATION = {"vdc": True}

"""The tuning objective's default weights and reference levels, in one place for the tuner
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

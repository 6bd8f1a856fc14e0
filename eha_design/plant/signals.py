"""The names of the plant's signals, in the order of every vector that carries them.

Kept apart from :mod:`eha_design.plant.model` (SymPy) so that the numeric side - the
controllers' interface, the sensors, the simulation - can use them without importing SymPy.
The model's symbols follow these names (:data:`eha_design.plant.model.STATE` is built from
:data:`STATE_NAMES`).
"""

#: The plant's state ``x``.
STATE_NAMES = ("x_e", "v_e", "P_e", "w_e", "i_e")
#: What a sampled controller reads each sample (``y``): the state and the load cell's force ...
MEASUREMENT_NAMES = STATE_NAMES + ("F_e",)
#: ... and the reference it follows (``r``): ``x_ed`` and its first five time derivatives.
REFERENCE_NAMES = ("x_ed", "dx_ed", "ddx_ed", "d3x_ed", "d4x_ed", "d5x_ed")

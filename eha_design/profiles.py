"""The built-in sensor profiles' names and the default one (the profiles themselves are
``data/sensors_<name>.toml``, read by :func:`eha_design.controllers.sensors.load_sensors`).

Kept apart from :mod:`eha_design.controllers.sensors`, and importing nothing, because the
command line's parser names them in every ``--sensors`` help: importing the sensors module
imports CasADi (~0.3 s before any command could start its work).
"""

#: Built-in profiles (``data/sensors_<name>.toml``).
BUILTIN_PROFILES = ("ideal", "typical")
#: The profile every command that judges or tunes a controller uses unless told otherwise.
DEFAULT_PROFILE = "typical"

"""Registry of sampled controllers: one name -> one factory, its gains and its defaults.

``get_controller(name, **options)`` builds a :class:`~eha_design.controllers.base.SampledController`.
The baselines (``pid``, ``rsmc``) register themselves when this package is imported; a
controller living elsewhere registers with :func:`register_controller` when its module
is imported, and :data:`PLUGIN_MODULES` names the module to import on first use (so
``vdc`` works everywhere - CLI, tuning - as soon as ``eha_design.controllers.vdc`` registers it).

The pattern follows ``scipy.integrate.solve_ivp``'s method table: one entry point, a
small table, the work in the entries.
"""

from __future__ import annotations

import dataclasses

from typing import Any

from ..errors import ControllerError, GainsError, ParameterError
from ..plant.params import PlantParams, builtin_plant, check_plant
from ._entry import ControllerEntry
from .base import SampledController
from .gains import GainSet, default_gains
from .registry import (
    KNOWN_NAMES,
    PLUGIN_MODULES,
    available_controllers,
    controller_entry,
    load_controller_module,
    register_controller,
)


def get_controller(name: str, sensors: Any = None, **options: Any) -> SampledController:
    """Build the controller ``name`` with ``options`` (e.g. ``Ts=1e-4``, ``derivatives="filter"``).

    Parameters
    ----------
    sensors : str, Path or SensorProfile, optional
        The sensors it will run with (:func:`eha_design.controllers.sensors.load_sensors`: ``"typical"``,
        ``"ideal"`` or a file). A signal the controller reads that the profile does not
        measure is estimated by a part of the controller (:mod:`eha_design.controllers.estimator`),
        and so is the voltage applied over the last sample when the profile's drive
        applies commands late; the simulations run it under this profile by default. ``None``: the controller
        of the proof, every state measured exactly (the ``ideal`` profile). A controller with a
        ``fit_velocity`` option (the VDC's composite update) takes ``"encoder"`` when the
        profile does not measure ``v_e``, unless ``options`` say otherwise.
    observer : {"model"}, optional (in ``options``)
        ``"model"``: every state the controller reads is the model observer's estimate instead
        (:mod:`eha_design.controllers.model_observer`); its gain is in the gains
        (``L_*``, designed for the plant and sensors by
        :func:`~eha_design.controllers.model_observer.observer_gain` when all 0).
        ``observer_smooth=True``: its model is the smooth surrogate (the tuner's loop).

    Raises
    ------
    ControllerError
        Unknown or unavailable controller, or an option it does not take.
    """
    from .sensors import check_sensor_spec

    check_sensor_spec(sensors, "get_controller: sensors")
    entry = controller_entry(name)
    accepted = entry.option_names
    observer = options.pop("observer", None)
    smooth = bool(options.pop("observer_smooth", False))
    for key in options:
        if key not in accepted:
            raise ControllerError(f"controller {name!r} has no option {key!r} "
                                  f"(options: {', '.join(accepted) or 'none'})")
    if observer is not None:
        return _with_observer(entry, sensors, observer, options, smooth)
    if sensors is None:
        return entry.factory(**options)
    from dataclasses import replace

    from .estimator import with_drive_delay, with_velocity_observer
    from .sensors import load_sensors

    profile = load_sensors(sensors)
    if "fit_velocity" in accepted:
        from .vdc import fit_velocity_for

        options = {"fit_velocity": fit_velocity_for(profile), **options}
    ctrl = entry.factory(**options)
    ctrl = with_drive_delay(ctrl, profile.delay)
    if "v_e" in profile.unmeasured:
        ctrl = with_velocity_observer(ctrl)
    from .base import signals_read
    from .sensors import SensorError

    # the observer stands in for v_e only: a profile without another signal the controller
    # reads is refused here, naming the profile's file (not later, by the loop, in API words)
    missing = [n for n in profile.unmeasured if n in signals_read(ctrl)]
    if missing:
        raise SensorError(f"{profile.origin}: {missing[0]}.measured = false, but controller {name!r} reads "
                          f"{', '.join(missing)} and nothing estimates it (only v_e has an estimator, the "
                          "velocity observer)")
    return replace(ctrl, sensors=profile, options={**ctrl.options, "sensors": profile.name})


def _with_observer(entry: ControllerEntry, sensors: Any, observer: str, options: dict,
                   smooth: bool) -> SampledController:
    """``get_controller`` with ``observer="model"``: the controller of the proof (every state
    read) behind the model observer (:mod:`eha_design.controllers.model_observer`), which
    estimates every state from the profile's readings and predicts through the drive's delay
    (so neither the velocity observer nor the drive-delay wrapper; the VDC's composite update
    fits along the observer's velocity, its own default)."""
    from dataclasses import replace

    from .model_observer import MODEL, with_model_observer
    from .sensors import load_sensors

    if observer != MODEL:
        raise ControllerError(f"observer = {observer!r} is not one of: {MODEL}")
    profile = load_sensors("ideal" if sensors is None else sensors)
    ctrl = with_model_observer(entry.factory(**options), profile, smooth)
    return replace(ctrl, sensors=profile, options={**ctrl.options, "sensors": profile.name})


def starting_gains(name: str, plant: PlantParams | None = None) -> GainSet:
    """Gains to start from: the shipped defaults for the built-in plant, else the design rule.

    For a plant other than the built-in ``li2018`` the controller's ``design_gains`` rule
    is applied to it (so a user plant gets gains made for it); a controller without a
    rule uses its default gains file for every plant.
    """
    entry = controller_entry(name)
    if plant is None or plant == builtin_plant() or entry.design_gains is None:
        return default_gains(name)
    return _design_for(name, entry, plant)


def _design_for(name: str, entry: ControllerEntry, plant: PlantParams) -> GainSet:
    """``entry.design_gains(plant)``, or :class:`ParameterError` naming the plant file when the
    rule cannot make gains for it: a well-formed but absurd plant (``m_e = 1e12``, ``E_e =
    1e300``) makes the rule fail inside (no crossover meets the margins, a linearisation
    that overflows, a derived gain that over- or underflows to inf or 0). The numeric
    warnings on the way say nothing the message does not, and are not shown."""
    import warnings

    import numpy as np

    try:
        with warnings.catch_warnings(), np.errstate(all="ignore"):
            warnings.simplefilter("ignore", RuntimeWarning)
            gains = entry.design_gains(plant)
        # (named for what made them: outputs said "gains <python>")
        return dataclasses.replace(gains, origin=f"the {name} starting-gain rule for {plant.source}")
    except (ArithmeticError, ValueError, RuntimeError) as exc:  # GainsError, LinAlgError are ValueErrors
        why = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        why = why.removeprefix("<python>: ")
        raise ParameterError(f"{plant.source}: the {name} starting-gain rule cannot make gains for this plant "
                             f"({why}); {_furthest_from_reference(plant)}; give --gains FILE") from None


def _furthest_from_reference(plant: PlantParams) -> str:
    """The plant key furthest (in decades) from the built-in plant's, as words: the likely
    culprit when a rule fails on a derived value."""
    import math

    ref = builtin_plant()
    ratios = {k: abs(math.log10(abs(v) / abs(r))) for k, v in plant.as_dict().items()
              for r in [getattr(ref, k)] if v != 0 and r != 0}
    key = max(ratios, key=ratios.get)
    return f"furthest from {ref.source}: {key} = {getattr(plant, key)!r} ({ref.source}: {getattr(ref, key)!r})"


def shipped_gains(name: str, plant: PlantParams | None = None) -> GainSet:
    """The best gains the package ships for ``plant``: the tuned file
    ``data/<name>_tuned.json`` for the built-in ``li2018`` (made by the command in its
    ``source``), else :func:`starting_gains`.

    The RSMC's file was made before the velocity observer took its current form
    (:mod:`eha_design.controllers.estimator`). Its command, run again after that change, gave
    gains better on Cases 1 and 2 and worse on 3 and 5 (Case 5 6.00 against 5.63 um); the
    file was kept.
    """
    from .gains import builtin_gains

    check_plant(plant, "shipped_gains: plant", optional=True)
    controller_entry(name)
    if plant is None or plant == builtin_plant():
        try:
            return builtin_gains(f"{name}_tuned.json")
        except GainsError:
            pass
    return starting_gains(name, plant)


def _register_builtins() -> None:
    from . import pid, rsmc

    for module in (pid, rsmc):
        register_controller(module.ENTRY, replace=True)


_register_builtins()

__all__ = [
    "ControllerEntry",
    "KNOWN_NAMES",
    "PLUGIN_MODULES",
    "available_controllers",
    "controller_entry",
    "get_controller",
    "load_controller_module",
    "register_controller",
    "shipped_gains",
    "starting_gains",
]

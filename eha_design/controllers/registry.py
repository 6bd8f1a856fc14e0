"""The controller registry: one name -> one :class:`~eha_design.controllers._entry.ControllerEntry`.

Kept apart from the package's ``__init__`` so that the gains module can find a controller's
gain specification (loading a plug-in on the way) without importing the controllers, and
the controllers can register without importing the package: no import circles.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

from ..errors import ControllerError

if TYPE_CHECKING:  # annotations only: the entry module imports the gains
    from ._entry import ControllerEntry
    from .gains import GainSpec

_REGISTRY: dict[str, ControllerEntry] = {}

#: Controllers that live outside this package: name -> module whose import registers it.
PLUGIN_MODULES: dict[str, str] = {"vdc": "eha_design.controllers.vdc"}
#: Names shown as choices on the command line (whether or not a plug-in is installed).
KNOWN_NAMES: tuple[str, ...] = ("vdc", "pid", "rsmc")


def register_controller(entry: ControllerEntry, replace: bool = False) -> None:
    """Add ``entry`` to the registry (its gain spec is then what :func:`gain_spec` returns)."""
    if entry.name in _REGISTRY and _REGISTRY[entry.name] is not entry and not replace:
        raise ControllerError(f"controller {entry.name!r} is already registered")
    _REGISTRY[entry.name] = entry


def load_controller_module(name: str) -> None:
    """Import the plug-in module that registers ``name``, if there is one and it exists."""
    if name in _REGISTRY or name not in PLUGIN_MODULES:
        return
    module = PLUGIN_MODULES[name]
    try:
        importlib.import_module(module)
    except ModuleNotFoundError as exc:
        # Only "the plug-in is not installed" means unavailable; a broken plug-in must be loud.
        if exc.name is None or not module.startswith(exc.name):
            raise


def available_controllers() -> tuple[str, ...]:
    """Names of the controllers that can be built now (plug-ins loaded on the way)."""
    for name in PLUGIN_MODULES:
        load_controller_module(name)
    return tuple(sorted(_REGISTRY))


def controller_entry(name: str) -> ControllerEntry:
    """The registry entry of ``name``; :class:`ControllerError` if it is not available."""
    load_controller_module(name)
    try:
        return _REGISTRY[name]
    except KeyError:
        # (the list after loading the plug-ins: it left out vdc when not yet imported)
        raise ControllerError(f"controller {name!r} is not available (available: "
                              f"{', '.join(available_controllers())})") from None


def registered_gain_spec(name: str) -> "GainSpec | None":
    """The gain specification of the registered controller ``name`` (its plug-in imported
    if needed), or ``None`` when there is no such controller."""
    load_controller_module(name)
    entry = _REGISTRY.get(name)
    return None if entry is None else entry.gain_spec

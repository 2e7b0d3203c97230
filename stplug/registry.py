"""Taps registered per planner class, so that ``stplug.attach(planner)`` needs no tap.

The bundled backbones register theirs in ``stplug.adapters``; users can do
the same for their own planner classes.
"""

from __future__ import annotations

import importlib

from torch import nn

from .tap import Tap, TapError

_TAPS: dict[type, Tap] = {}
# Modules that register taps for the bundled backbones when imported.
_BUNDLED = ("stplug.adapters",)


def register_tap(planner_class: type, tap: Tap) -> None:
    """Make ``tap`` the default for instances of ``planner_class`` (and subclasses)."""
    if not (isinstance(planner_class, type) and issubclass(planner_class, nn.Module)):
        raise TypeError(f"register_tap needs an nn.Module subclass, got {planner_class!r}")
    if not isinstance(tap, Tap):
        raise TypeError(f"register_tap needs a Tap, got {type(tap).__name__}")
    _TAPS[planner_class] = tap


def tap_for(planner: nn.Module) -> Tap:
    """The registered tap for this planner's class (nearest base class first)."""
    for name in _BUNDLED:
        importlib.import_module(name)
    for cls in type(planner).__mro__:
        if cls in _TAPS:
            return _TAPS[cls]
    known = ", ".join(sorted(c.__qualname__ for c in _TAPS)) or "none"
    raise TapError(
        f"no tap is registered for {type(planner).__qualname__} (registered: {known}); pass one: "
        "stplug.attach(planner, stplug.Tap(planning=('decoder', 'b r m d'), ...))"
    )

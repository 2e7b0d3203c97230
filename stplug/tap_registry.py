"""Taps registered per planner class, so that ``stplug.attach(planner)`` needs no tap.

The core knows no backbone. A backbone's adapter module calls ``register_tap``
when it is imported, and announces itself to stplug as an entry point of the
group ``stplug.adapters`` (the bundled ones in stplug's own pyproject.toml):

    [project.entry-points."stplug.adapters"]
    my_planner = "my_package.stplug_adapter"

The first lookup that finds no tap imports the announced modules once; a
planner class registered by a plain ``register_tap`` call needs no entry point.
"""

from __future__ import annotations

import importlib
from importlib.metadata import entry_points

from torch import nn

from .tap import Tap, TapError

ENTRY_POINT_GROUP = "stplug.adapters"
_TAPS: dict[type, Tap] = {}
_loaded_entry_points = False


def register_tap(planner_class: type, tap: Tap) -> None:
    """Make ``tap`` the default for instances of ``planner_class`` (and subclasses)."""
    if not (isinstance(planner_class, type) and issubclass(planner_class, nn.Module)):
        raise TypeError(f"register_tap needs an nn.Module subclass, got {planner_class!r}")
    if not isinstance(tap, Tap):
        raise TypeError(f"register_tap needs a Tap, got {type(tap).__name__}")
    _TAPS[planner_class] = tap


def registered_taps() -> dict[type, Tap]:
    """A copy of the registry (planner class -> tap)."""
    return dict(_TAPS)


def restore_taps(taps: dict[type, Tap]) -> None:
    """Replace the registry by ``taps`` (what ``registered_taps`` returned); for tests."""
    _TAPS.clear()
    _TAPS.update(taps)


def load_entry_points() -> list[str]:
    """Import every module announced under ENTRY_POINT_GROUP (once); their names."""
    global _loaded_entry_points
    names = []
    for point in entry_points(group=ENTRY_POINT_GROUP):
        try:
            importlib.import_module(point.value)
        except ImportError as err:
            raise TapError(
                f"the stplug adapter module {point.value!r} (entry point {point.name!r}) cannot be imported: {err}"
            ) from err
        names.append(point.name)
    _loaded_entry_points = True
    return names


def ensure_entry_points() -> None:
    """load_entry_points once per process (the tap and the backbone registries share it)."""
    if not _loaded_entry_points:
        load_entry_points()


def _lookup(planner: nn.Module) -> Tap | None:
    for cls in type(planner).__mro__:
        if cls in _TAPS:
            return _TAPS[cls]
    return None


def tap_for(planner: nn.Module) -> Tap:
    """The registered tap for this planner's class (nearest base class first)."""
    tap = _lookup(planner)
    if tap is None and not _loaded_entry_points:
        ensure_entry_points()
        tap = _lookup(planner)
    if tap is not None:
        return tap
    known = ", ".join(sorted(c.__qualname__ for c in _TAPS)) or "none"
    raise TapError(
        f"no tap is registered for {type(planner).__qualname__} (registered: {known}); pass one: "
        "stplug.attach(planner, stplug.Tap(planning=('decoder', 'b r m d'), ...)), or register it with "
        "stplug.register_tap(PlannerClass, tap)"
    )

"""Bindings between stplug and bundled backbones or outside tools (installed as ``stplug.adapters``).

Importing this package registers the taps of the bundled backbones, so that
``stplug.attach(planner)`` needs no tap for them (see ``stplug.register_tap``).
"""

from . import pluto  # noqa: F401  (registers the Pluto-like planner's tap)

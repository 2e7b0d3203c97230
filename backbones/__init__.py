"""Bundled backbones (installed as ``stplug.backbones``): planners stplug ships with.

Each backbone lives in its own sub-package with its model, feature builder and
phase-1 training; the glue that binds it to stplug is in ``stplug.adapters``.
"""

"""Bundled backbones (installed as ``stplug.backbones``): planners stplug ships with.

Each backbone lives in its own sub-package (``pluto``, ``pgp``) with its features, model,
training samples, phase-1 training, closed-loop planner and weight files (``checkpoint``);
``past_frames`` (the past frames a sample carries for history by replay) and ``sim_planner``
(the batched stplug.sim planner both drive through) are shared. The glue that binds a backbone
to stplug is in ``stplug.adapters``.
"""

"""Bindings between stplug and the bundled backbones (installed as ``stplug.adapters``).

One module per backbone: its registered tap, its fine-tuning loss and its
recipe (how stplug's drivers build its samples and drive it in stplug.sim).
Each module is announced as an entry point of the group ``stplug.adapters``
(pyproject.toml), so ``stplug.attach(planner)`` finds its tap without the core
ever importing a backbone; importing the module registers it directly.
"""

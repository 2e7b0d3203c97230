"""Small helpers shared by every layer: atomic file writes, the cache folder, a progress bar, command-line
argument types (``arguments``).

The package and those modules import neither torch nor any other part of stplug, so the embedded world
(``stplug.sim``) and the command-line drivers can use them without the core. ``digests`` and ``weight_files``
need torch and are imported only where they are used.
"""

from .atomic import atomic_folder, fsync_write, recover_folder, recover_outputs, write_file_atomic
from .cache import cache_dir
from .progress import Progress

__all__ = [
    "Progress",
    "atomic_folder",
    "cache_dir",
    "fsync_write",
    "recover_folder",
    "recover_outputs",
    "write_file_atomic",
]

"""Small torch-free helpers shared by every layer: atomic file writes, the cache folder, a progress bar.

Nothing here imports torch or any other part of stplug, so the embedded world
(``stplug.sim``) and the command-line drivers can use them without the core.
"""

from .atomic import atomic_folder, fsync_write, recover_folder, write_file_atomic
from .cache import cache_dir
from .progress import Progress

__all__ = ["Progress", "atomic_folder", "cache_dir", "fsync_write", "recover_folder", "write_file_atomic"]

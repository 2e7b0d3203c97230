"""Where generated data goes: $STPLUG_CACHE, default ~/.cache/stplug (never the repository)."""

from __future__ import annotations

import os
from pathlib import Path

ENV = "STPLUG_CACHE"


def cache_dir(*parts: str) -> Path:
    """A folder under the cache root (created); an OSError naming $STPLUG_CACHE when it cannot be made there."""
    root = Path(os.environ.get(ENV) or Path.home() / ".cache" / "stplug")
    path = root.joinpath(*parts)
    try:
        path.mkdir(parents=True, exist_ok=True)
    except (FileExistsError, NotADirectoryError, PermissionError) as err:
        blocking = next((p for p in (path, *path.parents) if p.exists() and not p.is_dir()), None)
        why = f"{blocking} is a file" if blocking is not None else err.strerror
        raise OSError(f"the cache folder {path} cannot be made ({why}); set {ENV} to a folder that can be") from err
    return path

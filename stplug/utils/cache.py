"""Where generated data goes: $STPLUG_CACHE, default ~/.cache/stplug (never the repository)."""

from __future__ import annotations

import os
from pathlib import Path

ENV = "STPLUG_CACHE"


def cache_dir(*parts: str) -> Path:
    """A folder under the cache root (created)."""
    root = Path(os.environ.get(ENV) or Path.home() / ".cache" / "stplug")
    path = root.joinpath(*parts)
    path.mkdir(parents=True, exist_ok=True)
    return path

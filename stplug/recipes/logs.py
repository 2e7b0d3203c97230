"""Seeds and expert logs for the drivers: from the cache, the missing ones written by worker processes."""

from __future__ import annotations

from collections.abc import Sequence

from stplug.sim import Log, cached_logs
from stplug.utils import Progress

LOG_WORKERS = 2  # processes that write missing expert logs (this machine has 2 cores)


def parse_seeds(text: str) -> list[int]:
    """'0-9' or '0,3,5' or '7' -> seeds; anything else is a ValueError that quotes it."""
    out: list[int] = []
    try:
        for part in text.split(","):
            if "-" in part:
                lo, hi = part.split("-")
                out += list(range(int(lo), int(hi) + 1))
            else:
                out.append(int(part))
    except ValueError as err:
        raise ValueError(f"seeds {text!r}: expected a range '0-9', a list '0,3,5' or one seed") from err
    return out


def logs_for(types: Sequence[str], seeds: Sequence[int], label: str, duration: float | None = None,
             workers: int = LOG_WORKERS) -> list[Log]:
    """Expert logs of every (type, seed), from the cache or written by ``workers`` processes."""
    jobs = [(t, s) for t in types for s in seeds]
    with Progress(len(jobs), label) as bar:
        return cached_logs(jobs, duration, workers, on_done=bar.update)

"""Worker processes for the drivers: spawned, one torch thread each.

On this 2-core machine a process with two torch threads beside another busy process runs several times
slower than with one (the threads spin on a core the other process holds), and closed-loop driving
spends half of each step in single-threaded Python anyway. ``stplug demo`` and ``stplug ablate`` hand
their jobs to such a pool.
"""

from __future__ import annotations

import multiprocessing
from concurrent.futures import ProcessPoolExecutor


def one_torch_thread() -> None:
    """A worker's initializer: torch computes on one thread."""
    import torch

    torch.set_num_threads(1)


def worker_pool(workers: int) -> ProcessPoolExecutor:
    """``workers`` spawned processes (no fork of a process that holds torch threads), one torch thread each."""
    return ProcessPoolExecutor(workers, mp_context=multiprocessing.get_context("spawn"), initializer=one_torch_thread)

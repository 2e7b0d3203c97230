"""torch.distributed set-up for fine-tuning under torchrun (gloo on CPU, nccl on GPU).

``stplug.finetune`` joins the process group torchrun describes by itself (``setup``); a driver that
has work of its own before and after the training (``stplug finetune``: logs, caches, the adapter
folder) joins it first with ``process_group`` and lets the main rank write what the others then read
first (``main_first``: the expert logs).
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from datetime import timedelta

import torch
import torch.distributed as dist

GROUP_TIMEOUT = timedelta(hours=2)  # how long a rank waits at a barrier: the main rank may build every log first
DEVICE_WORDS = ("auto", "cpu", "cuda")  # besides "cuda:N"


@dataclass(frozen=True)
class DistInfo:
    rank: int
    world_size: int
    started_here: bool  # this process called init_process_group (and should destroy it)
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))  # where this rank's collectives run

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def setup(device: torch.device) -> DistInfo:
    """Join the process group torchrun describes (WORLD_SIZE > 1), or run alone. ``device``: where this
    process's tensors are (its collectives run there: nccl reduces only CUDA tensors)."""
    if dist.is_available() and dist.is_initialized():
        return DistInfo(dist.get_rank(), dist.get_world_size(), False, device)
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo(0, 1, False, device)
    if not dist.is_available():
        raise RuntimeError("WORLD_SIZE > 1 but this torch build has no torch.distributed")
    backend = "nccl" if device.type == "cuda" else "gloo"
    dist.init_process_group(backend=backend, timeout=GROUP_TIMEOUT)
    return DistInfo(dist.get_rank(), dist.get_world_size(), True, device)


def process_device(requested: str) -> torch.device:
    """This process's device for ``requested``: "cpu"; "cuda" (under torchrun, the GPU of this process's
    LOCAL_RANK, else GPU 0); "cuda:N"; "auto" (as "cuda" where torch sees a GPU, else "cpu").
    A GPU that torch does not see is a ValueError that says which ones it sees."""
    text = requested.strip().lower()
    if text == "auto":
        text = "cuda" if torch.cuda.is_available() else "cpu"
    if text == "cpu":
        return torch.device("cpu")
    kind, colon, index_text = text.partition(":")
    if kind != "cuda" or (colon and not index_text.isdigit()):
        raise ValueError(f"device {requested!r}: expected one of {', '.join(DEVICE_WORDS)} or cuda:N")
    seen = torch.cuda.device_count() if torch.cuda.is_available() else 0
    index = int(index_text) if index_text else int(os.environ.get("LOCAL_RANK", "0"))
    if index >= seen:
        found = f"GPUs 0..{seen - 1}" if seen else "no GPU (this torch build: " + torch.__version__ + ")"
        raise ValueError(f"device {requested!r} needs GPU {index}; torch sees {found}")
    return torch.device("cuda", index)


@contextmanager
def process_group(device: torch.device) -> Iterator[DistInfo]:
    """The process group torchrun describes joined for the block (or this process alone), left after it.
    On a GPU the process's current device is set first, as nccl expects."""
    if device.type == "cuda":
        torch.cuda.set_device(device)
    info = setup(device)
    try:
        yield info
    finally:
        teardown(info)


@contextmanager
def main_first(info: DistInfo) -> Iterator[None]:
    """The main rank runs the block first, every other rank after it has finished (so that what the
    main rank writes to caches is read, not written again, by the others)."""
    if not info.is_main:
        barrier(info)
    yield
    if info.is_main:
        barrier(info)


def barrier(info: DistInfo) -> None:
    if info.world_size > 1:
        dist.barrier()


def teardown(info: DistInfo) -> None:
    if info.started_here and dist.is_initialized():
        dist.destroy_process_group()


def mean_across(values: dict[str, float], info: DistInfo) -> dict[str, float]:
    """Average logged numbers over ranks (for the progress bar and history)."""
    if info.world_size <= 1 or not values:
        return values
    keys = sorted(values)
    t = torch.tensor([values[k] for k in keys], dtype=torch.float64, device=info.device)
    dist.all_reduce(t)
    return {k: v / info.world_size for k, v in zip(keys, t.tolist())}

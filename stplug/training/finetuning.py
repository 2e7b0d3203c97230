"""stplug.finetune: train only the adapter, the paper's way.

Defaults follow the paper's nuPlan table: AdamW (lr 1e-3, weight decay 1e-4),
3 warm-up epochs then cosine decay (warm-up is capped at 60 % of the run for
short runs), gradient clipping at norm 5.0, 5 epochs, loss weights 1.0.

Data is a sequence of examples (mappings), batched here so that the order is
a function of (seed, epoch) alone:

    {"inputs": <what the planner is called with>,
     "target": (T, C) ground-truth trajectory, "target_mask": (T,) optional,
     "past": {offset: inputs} optional (history by replay, e.g. {-10: ...}),
     "past_valid": {offset: bool} optional}

Without "past", the history is STConfig.history ("current" or "duplicate").
Under torchrun each rank takes an interleaved share of every global batch
and DistributedDataParallel averages the gradients, so N processes compute
the same steps as one process would; only rank 0 writes files.
"""

from __future__ import annotations

import io
import json
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import default_collate

from ..files import CONFIG_NAME, WEIGHTS_NAME, read_adapter_config, write_adapter_files
from ..losses import PlanningLoss
from ..model import STModel
from . import distributed
from ..utils import atomic_folder
from .loop import epoch_batches, run_epochs
from .schedule import warmup_cosine

TRAINER_STATE = "trainer_state.pt"
MAX_WARMUP_FRACTION = 0.6  # of all steps, so that short runs still decay

LossFn = Callable[[Any, Any, Mapping[str, Any]], "Tensor | tuple[Tensor, dict[str, float]]"]


@dataclass
class FinetuneResult:
    history: list[dict[str, float]] = field(default_factory=list)
    checkpoint: Path | None = None


def move_to(value: Any, device: torch.device) -> Any:
    """Tensors inside nested dicts, lists and tuples moved to ``device``."""
    if isinstance(value, Tensor):
        return value.to(device)
    if isinstance(value, Mapping):
        return {k: move_to(v, device) for k, v in value.items()}
    if isinstance(value, tuple) and hasattr(value, "_fields"):
        return type(value)(*(move_to(v, device) for v in value))
    if isinstance(value, (list, tuple)):
        return type(value)(move_to(v, device) for v in value)
    return value


def _checkpoints(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("epoch-*") if (p / TRAINER_STATE).is_file())


def _save_checkpoint(model: STModel, folder: Path, state: dict[str, Any]) -> Path:
    path = folder / f"epoch-{state['epoch']:04d}"
    buffer = io.BytesIO()
    torch.save(state, buffer)
    with atomic_folder(path, {CONFIG_NAME, WEIGHTS_NAME, TRAINER_STATE}) as tmp:
        write_adapter_files(model, tmp)
        (tmp / TRAINER_STATE).write_bytes(buffer.getvalue())
    return path


def _load_checkpoint(model: STModel, path: Path) -> dict[str, Any]:
    from safetensors.torch import load_file

    saved = read_adapter_config(path)
    if saved["config"] != model.config.to_dict() or saved["tap"] != model.tap.to_dict():
        raise ValueError(f"checkpoint {path} was written for another STConfig or Tap; use a fresh checkpoint_dir")
    model.load_adapter_state_dict(load_file(str(path / WEIGHTS_NAME)))
    return torch.load(path / TRAINER_STATE, weights_only=True)


def finetune(
    model: STModel,
    data: Sequence[Mapping[str, Any]],
    loss_fn: LossFn | None = None,
    *,
    epochs: int = 5,
    batch_size: int = 32,
    lr: float = 1e-3,
    weight_decay: float = 1e-4,
    warmup_epochs: float = 3.0,
    min_lr: float = 1e-6,
    clip_norm: float = 5.0,
    seed: int = 0,
    checkpoint_dir: str | Path | None = None,
    resume: bool = True,
    progress: bool = True,
    collate: Callable[[list[Any]], Any] = default_collate,
) -> FinetuneResult:
    """Fine-tune the adapter of ``model`` on ``data``; returns the per-epoch history.

    loss_fn(output, captured, batch) -> loss or (loss, logs); default
    PlanningLoss for the model's tap. With ``checkpoint_dir`` an adapter
    folder plus trainer state is written after every epoch, and (resume=True)
    a later call continues from the newest one. The model is left in eval mode.
    """
    if not isinstance(model, STModel):
        raise TypeError(f"finetune() needs the model returned by stplug.attach, got {type(model).__name__}")
    if epochs < 1 or batch_size < 1:
        raise ValueError(f"epochs and batch_size must be >= 1, got {epochs} and {batch_size}")
    if not isinstance(data, Sequence) or len(data) == 0:
        raise ValueError("finetune() needs a non-empty sequence of examples (a list or a map-style dataset)")
    params = model.trainable_parameters()
    if not params:
        raise RuntimeError("the model has no trainable parameters; was the adapter frozen by hand?")
    loss_fn = loss_fn or PlanningLoss.for_tap(model.tap)
    device = params[0].device
    info = distributed.setup(device)
    try:
        return _train(
            model, data, loss_fn, info, device, epochs, batch_size, lr, weight_decay, warmup_epochs, min_lr,
            clip_norm, seed, Path(checkpoint_dir) if checkpoint_dir is not None else None, resume,
            progress and info.is_main, collate,
        )
    finally:
        distributed.teardown(info)


def _train(
    model: STModel, data: Sequence[Mapping[str, Any]], loss_fn: LossFn, info: distributed.DistInfo,
    device: torch.device, epochs: int, batch_size: int, lr: float, weight_decay: float,
    warmup_epochs: float, min_lr: float, clip_norm: float, seed: int, checkpoint_dir: Path | None,
    resume: bool, show_progress: bool, collate: Callable[[list[Any]], Any],
) -> FinetuneResult:
    torch.manual_seed(seed)
    params = model.trainable_parameters()
    steps_per_epoch = len(epoch_batches(len(data), batch_size, seed, 0, info.world_size))
    if steps_per_epoch == 0:
        raise ValueError(f"{len(data)} examples give no batch for {info.world_size} processes")
    total_steps = steps_per_epoch * epochs
    warmup = min(int(round(warmup_epochs * steps_per_epoch)), int(MAX_WARMUP_FRACTION * total_steps))
    optimizer = torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)
    scheduler = warmup_cosine(optimizer, total_steps, warmup, min_lr)
    result = FinetuneResult()
    start_epoch = 0
    if checkpoint_dir is not None and resume and _checkpoints(checkpoint_dir):
        latest = _checkpoints(checkpoint_dir)[-1]
        state = _load_checkpoint(model, latest)
        if state["steps_per_epoch"] != steps_per_epoch or state["epochs"] != epochs:
            raise ValueError(
                f"checkpoint {latest} was made for {state['epochs']} epochs of {state['steps_per_epoch']} steps; "
                f"this run has {epochs} of {steps_per_epoch}"
            )
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["rng"])
        start_epoch = state["epoch"]
        result.history = json.loads(state["history"])
        result.checkpoint = latest
    trained = (
        DistributedDataParallel(model, find_unused_parameters=False) if info.world_size > 1 else model
    )
    epoch_of_step = {"epoch": start_epoch}

    def step(indices: list[int]) -> tuple[Tensor, dict[str, float]]:
        local = indices[info.rank :: info.world_size]
        batch = move_to(collate([data[i] for i in local]), device)
        if "inputs" not in batch:
            raise KeyError(f"each example needs an 'inputs' entry; found keys {sorted(batch)}")
        history = model.replay(batch["past"], batch.get("past_valid")) if "past" in batch else nullcontext()
        with history:
            output = trained(batch["inputs"])
        returned = loss_fn(output, model.captured, batch)
        loss, logs = returned if isinstance(returned, tuple) else (returned, {"loss": float(returned.detach())})
        if not torch.isfinite(loss):
            raise FloatingPointError(f"loss is {float(loss.detach())} at epoch {epoch_of_step['epoch'] + 1}; logs {logs}")
        logs = dict(logs)
        logs.setdefault("loss", float(loss.detach()))
        # Each rank's mean weighted by its share, so DDP's average is the global mean.
        return loss * (len(local) * info.world_size / len(indices)), logs

    def epoch_done(history: list[dict[str, float]]) -> None:
        epoch_of_step["epoch"] = len(history)
        result.history = history
        if checkpoint_dir is not None and info.is_main:
            state = {
                "epoch": len(history), "epochs": epochs, "steps_per_epoch": steps_per_epoch,
                "optimizer": optimizer.state_dict(), "scheduler": scheduler.state_dict(),
                "rng": torch.get_rng_state(), "history": json.dumps(history),
            }
            result.checkpoint = _save_checkpoint(model, checkpoint_dir, state)
        distributed.barrier(info)

    result.history = run_epochs(
        model, params, len(data), step, optimizer, scheduler, epochs=epochs, batch_size=batch_size, seed=seed,
        clip_norm=clip_norm, start_epoch=start_epoch, world_size=info.world_size, label="epoch",
        progress=show_progress, history=result.history, reduce=lambda means: distributed.mean_across(means, info),
        on_epoch_end=epoch_done,
    )
    return result

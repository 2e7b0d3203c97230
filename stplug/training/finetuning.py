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

import hashlib
import io
import json
import math
import numbers
import warnings
from collections.abc import Callable, Mapping, Sequence
from contextlib import nullcontext
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import Tensor
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import default_collate

from ..adapter_files import CONFIG_NAME, WEIGHTS_NAME, AdapterFileError, read_adapter, write_adapter_files
from ..losses import PlanningLoss
from ..model import STModel
from ..utils import atomic_folder
from ..utils.digests import update_digest
from . import distributed
from .devices import move_to
from .loop import epoch_batches, run_epochs
from .schedule import warmup_cosine

TRAINER_STATE = "trainer_state.pt"
TRAINER_DIGEST = "trainer_state.sha256"  # the state file's SHA-256, checked before it is loaded
CHECKPOINT_FILES = {CONFIG_NAME, WEIGHTS_NAME, TRAINER_STATE, TRAINER_DIGEST}
MAX_WARMUP_FRACTION = 0.6  # of all steps, so that short runs still decay
DATA_PROBES = 64  # examples hashed (evenly spaced) into a run's data fingerprint


class CheckpointWarning(UserWarning):
    """A fine-tuning checkpoint could not be used; an earlier one (or a fresh start) was taken instead."""


LossFn = Callable[[Any, Any, Mapping[str, Any]], "Tensor | tuple[Tensor, dict[str, float]]"]


@dataclass
class FinetuneResult:
    """What ``finetune`` returns: one dict of mean losses (and the learning rate) per epoch, and the newest
    checkpoint folder written or resumed from (None without ``checkpoint_dir``)."""

    history: list[dict[str, float]] = field(default_factory=list)
    checkpoint: Path | None = None


def _checkpoints(folder: Path) -> list[Path]:
    return sorted(p for p in folder.glob("epoch-*") if (p / TRAINER_STATE).is_file())


def _save_checkpoint(model: STModel, folder: Path, state: dict[str, Any]) -> Path:
    path = folder / f"epoch-{state['epoch']:04d}"
    buffer = io.BytesIO()
    torch.save(state, buffer)
    blob = buffer.getvalue()
    with atomic_folder(path, CHECKPOINT_FILES) as tmp:
        write_adapter_files(model, tmp)
        (tmp / TRAINER_STATE).write_bytes(blob)
        (tmp / TRAINER_DIGEST).write_text(hashlib.sha256(blob).hexdigest() + "\n")
    return path


class CheckpointError(ValueError):
    """A checkpoint folder that is corrupt or incomplete (the previous epoch's is tried next)."""


def _read_checkpoint(path: Path) -> tuple[dict[str, Tensor], dict[str, Any], dict[str, Any]]:
    """(adapter state, adapter config fields, trainer state) of a checkpoint, every file verified."""
    try:
        saved = read_adapter(path)  # weights' and config's SHA-256 checked
    except AdapterFileError as err:
        raise CheckpointError(str(err)) from err
    state_file, digest_file = path / TRAINER_STATE, path / TRAINER_DIGEST
    if not digest_file.is_file():
        raise CheckpointError(f"{digest_file} not found")
    blob = state_file.read_bytes()
    digest = hashlib.sha256(blob).hexdigest()
    if digest != digest_file.read_text().strip():
        raise CheckpointError(
            f"{state_file} is corrupt: sha256 {digest[:12]}..., {TRAINER_DIGEST} says "
            f"{digest_file.read_text().strip()[:12]}..."
        )
    try:
        state = torch.load(io.BytesIO(blob), weights_only=True)
    except Exception as err:  # noqa: BLE001 - any unreadable state is the same failure
        raise CheckpointError(f"{state_file} cannot be read ({type(err).__name__}: {err})") from err
    return saved.state, {"config": saved.config.to_dict(), "tap": saved.tap.to_dict()}, state


def _latest_good_checkpoint(folder: Path) -> tuple[Path, dict[str, Tensor], dict[str, Any], dict[str, Any]] | None:
    """The newest checkpoint whose files all verify; unusable newer ones are reported and skipped."""
    for path in reversed(_checkpoints(folder)):
        try:
            return (path, *_read_checkpoint(path))
        except CheckpointError as err:
            warnings.warn(
                f"checkpoint {path} is not usable ({err}); trying the previous epoch", CheckpointWarning, stacklevel=4
            )
    return None


def data_fingerprint(data: Sequence[Any]) -> dict[str, Any]:
    """How many examples, and the SHA-256 of up to DATA_PROBES of them (evenly spaced): what a resume must match."""
    n = len(data)
    picks = sorted({round(i * (n - 1) / max(DATA_PROBES - 1, 1)) for i in range(min(n, DATA_PROBES))})
    digest = hashlib.sha256()
    for i in picks:
        digest.update(f"#{i}".encode())
        update_digest(digest, data[i])
    return {"examples": n, "sha256": digest.hexdigest()}


def _check_arguments(**values: Any) -> None:
    """Every numeric argument of finetune, named in the error when it is out of range."""
    rules = {
        "epochs": (True, lambda v: v >= 1, "an integer >= 1"),
        "batch_size": (True, lambda v: v >= 1, "an integer >= 1"),
        "seed": (True, lambda v: v >= 0, "an integer >= 0"),
        "lr": (False, lambda v: v > 0, "a number > 0"),
        "weight_decay": (False, lambda v: v >= 0, "a number >= 0"),
        "warmup_epochs": (False, lambda v: v >= 0, "a number >= 0"),
        "min_lr": (False, lambda v: v >= 0, "a number >= 0"),
        "clip_norm": (False, lambda v: v > 0, "a number > 0 (the gradient norm's ceiling)"),
    }
    for name, (integer, ok, what) in rules.items():
        v = values[name]
        kind_ok = isinstance(v, numbers.Integral) if integer else isinstance(v, numbers.Real)
        if isinstance(v, bool) or not kind_ok or not math.isfinite(float(v)) or not ok(v):
            raise ValueError(f"finetune(): {name} must be {what}, got {v!r}")
    if values["min_lr"] > values["lr"]:
        raise ValueError(f"finetune(): min_lr ({values['min_lr']!r}) cannot exceed lr ({values['lr']!r})")
    if values["resume"] not in (True, False, "force"):
        raise ValueError(f"finetune(): resume must be True, False or 'force', got {values['resume']!r}")


def _non_finite_examples(examples: Sequence[Any], indices: Sequence[int]) -> list[str]:
    """'example 17: target' for each example holding NaN or inf where the loss reads it (masked targets excluded)."""
    found = []
    for i, example in zip(indices, examples):
        bad = []

        def visit(value: Any, where: str, _bad: list[str] = bad) -> None:
            if isinstance(value, Tensor):
                if value.is_floating_point() and not torch.isfinite(value).all():
                    _bad.append(where)
            elif isinstance(value, Mapping):
                for k, v in value.items():
                    visit(v, f"{where}.{k}" if where else str(k))
            elif isinstance(value, (list, tuple)):
                for j, v in enumerate(value):
                    visit(v, f"{where}[{j}]")

        if isinstance(example, Mapping) and isinstance(example.get("target"), Tensor) and "target_mask" in example:
            target, mask = example["target"], torch.as_tensor(example["target_mask"]).bool()
            visit(target.masked_fill(~mask[..., None], 0.0) if mask.shape == target.shape[:-1] else target, "target")
            visit({k: v for k, v in example.items() if k != "target"}, "")
        else:
            visit(example, "")
        if bad:
            found.append(f"example {i}: {', '.join(bad[:4])}")
    return found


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
    resume: bool | str = True,
    progress: bool = True,
    collate: Callable[[list[Any]], Any] = default_collate,
) -> FinetuneResult:
    """Fine-tune the adapter of ``model`` on ``data``; returns a FinetuneResult: the per-epoch history and
    the newest checkpoint folder written or resumed from (None without ``checkpoint_dir``).

    loss_fn(output, captured, batch) -> loss or (loss, logs). Without one, the loss is
    ``stplug.losses.PlanningLoss.for_tap(model.tap)``: imitation (smooth-L1 on the candidate nearest the
    target plus cross-entropy on the scores) and the comfort hinge over nuPlan's limits on that candidate,
    each at weight 1 -- the paper's two terms, in the form that needs nothing but the tap's trajectory
    channels. The recipes of stplug.recipes (``stplug finetune --recipe``) build their own loss per backbone
    instead: the ``default`` recipe switches comfort off and adds the terms chosen for the backbone, the
    ``paper`` recipe uses LHPF's relative comfort term. With ``checkpoint_dir`` an adapter
    folder plus trainer state is written after every epoch, and (resume=True)
    a later call continues from the newest checkpoint whose files verify (a
    corrupt one is reported and the epoch before it is used). A resume whose
    data fingerprint or settings (lr, schedule, batch size, seed, ...) differ
    from the checkpoint's is refused; resume="force" continues anyway. The
    model is left in eval mode.
    """
    if not isinstance(model, STModel):
        raise TypeError(f"finetune() needs the model returned by stplug.attach, got {type(model).__name__}")
    _check_arguments(
        epochs=epochs,
        batch_size=batch_size,
        lr=lr,
        weight_decay=weight_decay,
        warmup_epochs=warmup_epochs,
        min_lr=min_lr,
        clip_norm=clip_norm,
        seed=seed,
        resume=resume,
    )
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
            model,
            data,
            loss_fn,
            info,
            device,
            epochs,
            batch_size,
            lr,
            weight_decay,
            warmup_epochs,
            min_lr,
            clip_norm,
            seed,
            Path(checkpoint_dir) if checkpoint_dir is not None else None,
            resume,
            progress and info.is_main,
            collate,
        )
    finally:
        distributed.teardown(info)


def _train(
    model: STModel,
    data: Sequence[Mapping[str, Any]],
    loss_fn: LossFn,
    info: distributed.DistInfo,
    device: torch.device,
    epochs: int,
    batch_size: int,
    lr: float,
    weight_decay: float,
    warmup_epochs: float,
    min_lr: float,
    clip_norm: float,
    seed: int,
    checkpoint_dir: Path | None,
    resume: bool | str,
    show_progress: bool,
    collate: Callable[[list[Any]], Any],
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
    settings = {
        "epochs": epochs,
        "batch_size": batch_size,
        "lr": lr,
        "weight_decay": weight_decay,
        "warmup_epochs": warmup_epochs,
        "min_lr": min_lr,
        "clip_norm": clip_norm,
        "seed": seed,
        "world_size": info.world_size,
    }
    fingerprint = data_fingerprint(data) if checkpoint_dir is not None else None
    found = _latest_good_checkpoint(checkpoint_dir) if checkpoint_dir is not None and resume else None
    if found is not None:
        latest, adapter_state, saved, state = found
        if saved["config"] != model.config.to_dict() or saved["tap"] != model.tap.to_dict():
            raise ValueError(f"checkpoint {latest} was written for another STConfig or Tap; use a fresh checkpoint_dir")
        if state["steps_per_epoch"] != steps_per_epoch or state["epochs"] != epochs:
            raise ValueError(
                f"checkpoint {latest} was made for {state['epochs']} epochs of {state['steps_per_epoch']} steps; "
                f"this run has {epochs} of {steps_per_epoch}"
            )
        changed = [
            f"{k}: checkpoint {state.get('settings', {}).get(k)!r}, now {v!r}"
            for k, v in settings.items()
            if state.get("settings", {}).get(k) != v
        ]
        if state.get("data") != fingerprint:
            changed.append(f"data: checkpoint {state.get('data')}, now {fingerprint}")
        if changed and resume != "force":
            raise ValueError(
                f"checkpoint {latest} was made by another run ({'; '.join(changed)}); resuming would mix "
                "two runs' schedules. Use a fresh checkpoint_dir, or resume='force' to continue anyway"
            )
        if changed:
            warnings.warn(
                f"resuming {latest} although {'; '.join(changed)} (resume='force')", CheckpointWarning, stacklevel=3
            )
        model.load_adapter_state_dict(adapter_state)
        optimizer.load_state_dict(state["optimizer"])
        scheduler.load_state_dict(state["scheduler"])
        torch.set_rng_state(state["rng"])
        start_epoch = state["epoch"]
        result.history = json.loads(state["history"])
        result.checkpoint = latest
    trained = DistributedDataParallel(model, find_unused_parameters=False) if info.world_size > 1 else model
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
            culprits = _non_finite_examples([data[i] for i in local], local)
            where = f"; non-finite values in {'; '.join(culprits[:8])}" if culprits else "; no input holds NaN or inf"
            raise FloatingPointError(
                f"loss is {float(loss.detach())} at epoch {epoch_of_step['epoch'] + 1}; logs {logs}{where}"
            )
        logs = dict(logs)
        logs.setdefault("loss", float(loss.detach()))
        # Each rank's mean weighted by its share, so DDP's average is the global mean.
        return loss * (len(local) * info.world_size / len(indices)), logs

    def epoch_done(history: list[dict[str, float]]) -> None:
        epoch_of_step["epoch"] = len(history)
        result.history = history
        if checkpoint_dir is not None and info.is_main:
            state = {
                "epoch": len(history),
                "epochs": epochs,
                "steps_per_epoch": steps_per_epoch,
                "optimizer": optimizer.state_dict(),
                "scheduler": scheduler.state_dict(),
                "rng": torch.get_rng_state(),
                "history": json.dumps(history),
                "settings": settings,
                "data": fingerprint,
            }
            result.checkpoint = _save_checkpoint(model, checkpoint_dir, state)
        distributed.barrier(info)

    result.history = run_epochs(
        model,
        params,
        len(data),
        step,
        optimizer,
        scheduler,
        epochs=epochs,
        batch_size=batch_size,
        seed=seed,
        clip_norm=clip_norm,
        start_epoch=start_epoch,
        world_size=info.world_size,
        label="epoch",
        progress=show_progress,
        history=result.history,
        reduce=lambda means: distributed.mean_across(means, info),
        on_epoch_end=epoch_done,
    )
    return result

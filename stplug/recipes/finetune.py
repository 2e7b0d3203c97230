"""``stplug finetune``: fine-tune the adapter on a frozen backbone, by a named recipe.

    stplug finetune --out my-adapter                          # the default recipe on the shipped Pluto-like backbone
    stplug finetune --recipe paper --out paper-adapter        # LHPF's own configuration
    stplug finetune --interval 5 --set lr=5e-4 --out my-adapter

The settings come from the recipe (stplug.recipes.settings: ``--list-settings`` prints every setting with each
recipe's value); options and ``--set key=value`` change single settings. The data are the backbone's own phase-1
training logs (as the paper fine-tunes on its backbone's training split), each sample carrying the logged past
frames of every past slot. What the frozen backbone computes per sample is computed once (its Backbone record's
frozen_cache, then the past frames' planning frames). Writes the adapter folder, per-epoch checkpoints and
training.json under --out.

A rerun of the same command into the same --out resumes from its last epoch checkpoint (a run killed during
its final save only writes its outputs again), to the same adapter as a run never stopped; what a killed save
left under --out is cleared first. "The same command" is the same settings, scenario types, log seeds, epochs,
log duration, weight file contents and process count (checkpoints/run.json records them). Checkpoints of a
finished run made otherwise are replaced (a fresh start); those of an unfinished run made otherwise end the
command before any work, saying what differs (rerun it as it was to resume it, or remove its checkpoints/ folder
to start over).

``--device`` runs the backbone's passes and the training on a GPU; under torchrun
(``torchrun --nproc-per-node N -m stplug finetune ...``) the N processes share each batch
(torch.distributed: gloo on CPUs, nccl on GPUs, one GPU a process), the main rank writing
the logs first (the others read them) and --out.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shlex
import shutil
import sys
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

import stplug
from stplug.sim.ego_view import VIEW as EGO_VIEW
from stplug.sim.perception import occluded_logs, perception_at
from stplug.training import distributed
from stplug.training.finetuning import FinetuneResult
from stplug.utils import recover_outputs, write_file_atomic
from stplug.utils.arguments import (
    CommandParser,
    epoch_count,
    existing_file,
    non_negative_int,
    output_folder,
    positive_int,
)

from .backbone import Backbone, get_backbone
from .frozen_frames import with_past_frames
from .logs import logs_for, parse_seeds
from .settings import COMFORT_CHOICES, RECIPES, REPLAYED, FinetuneSettings, ListSettings, parse_set, setting_changes
from .train_backbone import add_backbone_argument

FROZEN_CHUNK = 512  # samples frozen at once: the Pluto-like encoder cache's shard, 8 past-frame batches
OUTPUT_NAMES = {"adapter", "checkpoints", "training.json"}  # what finetune_adapter writes under --out
RUN_RECORD = "run.json"  # under checkpoints/: what the run was made by, and whether its outputs were written


class ResumeRefused(ValueError):
    """--out holds the checkpoints of an unfinished run made by other settings (found before any work)."""


def add_weights_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--weights",
        type=existing_file_text,
        default=None,
        help="the frozen backbone's weight file (default: the backbone's shipped weights)",
    )


def add_arguments(parser: argparse.ArgumentParser, axes: bool = True) -> None:
    """The fine-tuning options, shared by ``stplug finetune`` and ``stplug demo``: the recipe, the paper's axes
    (``axes``), and ``--set`` for every other setting."""
    add_backbone_argument(parser)
    parser.add_argument(
        "--recipe",
        choices=sorted(RECIPES),
        default="default",
        help="the named set of fine-tuning settings to start from (default: default, the shipped "
        "best; paper: LHPF's configuration)",
    )
    add_weights_argument(parser)
    if axes:
        add_axis_arguments(parser)
    parser.add_argument("--seed", type=non_negative_int, default=0, help="the fine-tuning seed (default 0)")
    parser.add_argument(
        "--set",
        action="append",
        default=None,
        metavar="KEY=VALUE",
        help="any other fine-tuning setting (repeatable), e.g. lr=5e-4 or slot_motion=yes",
    )
    parser.add_argument(
        "--list-settings",
        action=ListSettings,
        help="list every setting with its meaning and each recipe's value, and exit",
    )


def add_axis_arguments(parser: argparse.ArgumentParser) -> None:
    """The paper's axes as options of their own (each also a --set key)."""
    parser.add_argument(
        "--fusion",
        default=None,
        help="how past slots join the present queries: sum or attention (default: the recipe's)",
    )
    parser.add_argument(
        "--interval",
        type=positive_int,
        default=None,
        help="frames between pool slots at 10 Hz (10: now and 1 s ago; >= window: no memory; default: the recipe's)",
    )
    parser.add_argument(
        "--window", type=positive_int, default=None, help="frames of history the pool spans (default: the recipe's)"
    )
    parser.add_argument("--epochs", type=epoch_count, default=None, help="fine-tuning epochs (default: the recipe's)")
    parser.add_argument(
        "--comfort",
        choices=("off",) + COMFORT_CHOICES,
        default=None,
        help="the comfort term: off, relative (LHPF's) or hinge, at weight 1 unless --set comfort_weight=W (default: the recipe's)",
    )
    parser.add_argument(
        "--decoder-layers",
        type=positive_int,
        default=None,
        help="layers of the adapter's spatio-temporal decoder (default: the recipe's)",
    )
    parser.add_argument(
        "--train-heads",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="also train copies of the backbone's output heads, as the paper does (default: the recipe's)",
    )


def existing_file_text(text: str) -> str:
    """--weights: a file that exists (kept as text: FinetuneSettings stores it)."""
    return str(existing_file(text))


FIRST_CLASS = ("fusion", "interval", "window", "epochs", "decoder_layers", "train_heads")  # options that are settings


def condition_defaults(
    perception_dropout: float | None, perception_occlusion: bool, hide_ego_acceleration: bool = False
) -> dict[str, Any]:
    """The fine-tuning settings of the evaluation conditions a command drives under (``demo``, ``ablate``): an
    adapter is fine-tuned on logs seen as it will be driven, unless ``--set`` says otherwise."""
    conditions = {"perception_dropout": perception_dropout, "perception_occlusion": perception_occlusion or None,
                  "hide_ego_acceleration": hide_ego_acceleration or None}  # fmt: skip
    return {name: value for name, value in conditions.items() if value}


def settings_from_args(args: argparse.Namespace, defaults: Mapping[str, Any] | None = None) -> FinetuneSettings:
    """The FinetuneSettings of parsed fine-tuning options over ``defaults`` (settings the options and ``--set``
    may still change); a ValueError for a bad --set or combination."""
    changes = {**(defaults or {}), **parse_set(args.set)}
    for name in FIRST_CLASS:
        if getattr(args, name, None) is not None:
            changes[name] = getattr(args, name)
    if getattr(args, "comfort", None) is not None:  # --set comfort_weight=W (or comfort=...) wins
        changes = {**setting_changes("comfort", args.comfort), **changes}
    return FinetuneSettings(backbone=args.backbone, recipe=args.recipe, weights=args.weights, seed=args.seed, **changes)


def settings_or_exit(
    parser: argparse.ArgumentParser, args: argparse.Namespace, defaults: Mapping[str, Any] | None = None
) -> FinetuneSettings:
    """The FinetuneSettings of parsed arguments (over ``defaults``, as settings_from_args); a value or combination
    they reject ends the command (exit 2)."""
    try:
        settings = settings_from_args(args, defaults)
        checked_weights(settings)
    except (ValueError, KeyError) as err:
        parser.error(str(err.args[0] if err.args else err))
    return settings


def replayed_offsets(settings: FinetuneSettings) -> tuple[int, ...]:
    """The past slot offsets the fine-tuning samples of ``settings`` carry: every past slot of the window for
    a replayed history source (none when interval >= window), none otherwise."""
    if settings.history not in REPLAYED:
        return ()
    return tuple(stplug.STConfig(interval=settings.interval, window=settings.window).slot_offsets[1:])


def resolve(settings: FinetuneSettings) -> tuple[Backbone, Path, list[int]]:
    """The backbone, its weight file and the fine-tuning seeds (defaults filled in from the backbone); a
    ValueError for settings the backbone refuses."""
    backbone = get_backbone(settings.backbone)
    backbone.check_settings(settings)
    if settings.past_view not in backbone.past_views:
        raise ValueError(
            f"backbone {backbone.name!r} cannot build past views in the present frame "
            f"(history={settings.history!r}); use history=replay or history=duplicate"
        )
    weights = backbone.weight_file(settings.weights)
    if not weights.is_file():
        raise ValueError(f"no backbone weights at {weights}; train some with `stplug train-backbone`")
    return backbone, weights, parse_seeds(settings.finetune_seeds or backbone.train_seeds)


def checked_weights(settings: FinetuneSettings) -> tuple[Backbone, Path, list[int]]:
    """``resolve(settings)`` with the weight file loaded now: a wrong or corrupt file is a ValueError naming it
    before any log is written."""
    backbone, weights, seeds = resolve(settings)
    backbone.check_files(weights)
    return backbone, weights, seeds


def weights_digest(weights: Path) -> str:
    """The SHA-256 of a weight file's bytes: what run records and resumes know the frozen weights by."""
    return hashlib.sha256(weights.read_bytes()).hexdigest()


def adapter_config(settings: FinetuneSettings, backbone: Backbone) -> stplug.STConfig:
    """The adapter's STConfig for ``settings``."""
    return stplug.STConfig(
        fusion=settings.fusion,
        interval=settings.interval,
        window=settings.window,
        decoder_layers=settings.decoder_layers,
        dropout=settings.adapter_dropout,
        history="duplicate" if settings.history == "duplicate" else "current",
        past_view=settings.past_view,
        slot_motion=settings.slot_motion,
        observation_views=(EGO_VIEW,) if settings.hide_ego_acceleration else (),
        train_modules=backbone.retrained + (backbone.heads if settings.train_heads else ()),
    )


@dataclass
class Finetuned:
    model: stplug.STModel
    result: FinetuneResult
    samples: int
    logs: int


def frozen_samples(
    backbone: Backbone, model: stplug.STModel, groups: Iterable[list[Any]], chunk: int = FROZEN_CHUNK
) -> list[Any]:
    """The samples of ``groups`` (in order) with what the frozen backbone computes of them done once: its
    ``frozen_cache`` (the Pluto-like encoder's output), then the past frames' planning frames.

    ``chunk`` samples at a time, so that the raw past features (about 40 kB per frame for the Pluto-like
    planner: 4 GB for interval 1's 19 past slots over 5,208 samples) never pile up; a multiple of the
    encoder's and the past frames' batch sizes, so every batch holds the rows one pass over all samples
    would give it (the same numbers)."""
    out: list[Any] = []
    pending: list[Any] = []

    def freeze(part: list[Any]) -> None:
        cached = backbone.frozen_cache(model.planner, part)
        out.extend(with_past_frames(model, cached))

    for group in groups:
        pending += group
        while len(pending) >= chunk:
            freeze(pending[:chunk])
            pending = pending[chunk:]
    if pending:
        freeze(pending)
    return out


def _read_run_record(path: Path) -> dict[str, Any] | str:
    """checkpoints/run.json as a dict, or why it cannot be used (one phrase)."""
    try:
        record = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        return f"{path} is not readable ({type(err).__name__})"
    if not isinstance(record, dict) or not isinstance(record.get("run"), dict):
        return f"{path} is not a run record"
    return record


def _differences(before: Mapping[str, Any], now: Mapping[str, Any], prefix: str = "") -> list[str]:
    """'epochs: 2 there, 1 now' for each entry that differs (nested settings by their own names)."""
    found = []
    for key in sorted(set(before) | set(now)):
        a, b = before.get(key), now.get(key)
        if isinstance(a, dict) and isinstance(b, dict):
            found += _differences(a, b, f"{prefix}{key}.")
        elif a != b:
            found.append(f"{prefix}{key}: {a!r} there, {b!r} now")
    return found


def prepare_checkpoints(out: Path, run: Mapping[str, Any], resume: bool, report: bool = True) -> bool:
    """Whether the run described by ``run`` resumes from the checkpoints under ``out``; checked before any work.

    Returns True for checkpoints of the same ``run`` (and ``resume``), False when there are none to resume; a
    ResumeRefused names what differs when they are an unfinished run's made otherwise (``resume`` False
    discards them instead). Reads only: ``start_checkpoints`` applies the answer."""
    checkpoints = out / "checkpoints"
    epochs = sorted(checkpoints.glob("epoch-*")) if checkpoints.is_dir() else []
    if not epochs:
        return False
    record = _read_run_record(checkpoints / RUN_RECORD)
    if isinstance(record, dict) and record["run"] == dict(run):
        return bool(resume)
    if not resume or (isinstance(record, dict) and record.get("finished") is True):
        if report:
            print(f"stplug finetune: replacing the checkpoints in {checkpoints} (another run's)", file=sys.stderr)
        return False
    what = "; ".join(_differences(record["run"], run)[:4]) if isinstance(record, dict) else record
    raise ResumeRefused(
        f"{checkpoints} holds the checkpoints of an unfinished run made otherwise ({what}): rerun it as it "
        f"was to resume it, or remove {checkpoints} to start over"
    )


def start_checkpoints(out: Path, run: Mapping[str, Any], resuming: bool) -> None:
    """Clear what a killed save left under ``out`` (a running process's is left alone), discard the checkpoints
    unless ``resuming``, and record ``run`` as unfinished in checkpoints/run.json."""
    checkpoints = out / "checkpoints"
    recover_outputs(out, OUTPUT_NAMES)
    recover_outputs(checkpoints)
    if not resuming and checkpoints.is_dir():
        shutil.rmtree(checkpoints)
    write_file_atomic(checkpoints / RUN_RECORD, json.dumps({"run": dict(run), "finished": False}, indent=1).encode())


def run_description(
    settings: FinetuneSettings,
    weights: Path,
    types: Sequence[str],
    seeds: Sequence[int],
    epochs: int,
    duration: float | None,
    world_size: int,
) -> dict[str, Any]:
    """What a fine-tuning run's result is a function of: the settings, the log types and seeds, epochs, log
    duration (s), the weight file's SHA-256 and the process count (a resume must match all of them)."""
    return {
        "settings": settings.to_dict(),
        "types": list(types),
        "seeds": [int(s) for s in seeds],
        "epochs": int(epochs),
        "duration_s": duration,
        "weights_sha256": weights_digest(weights),
        "world_size": world_size,
    }


def finetune_adapter(
    settings: FinetuneSettings,
    out: Path,
    types: Sequence[str] | None = None,
    seeds: Sequence[int] | None = None,
    epochs: int | None = None,
    duration: float | None = None,
    progress: bool = True,
    group: distributed.DistInfo | None = None,
    resume: bool = False,
) -> Finetuned:
    """Fine-tune an adapter on the frozen backbone by ``settings``; writes out/adapter, checkpoints, training.json.

    ``types`` (default: the settings' finetune_types, else the backbone's training types), ``seeds`` and
    ``epochs`` override the settings' (the
    demo's --quick). ``group``: the torchrun process group this process has joined
    (distributed.process_group; default: this process alone on the CPU); the frozen backbone's passes and the
    training run on its device (the returned model is on the CPU); its main rank writes the logs first (the
    others then read them) and the files under ``out``; every rank builds the samples and trains on its share
    of each batch. What a killed save left under ``out`` is cleared first. With ``resume`` the run continues
    from the last epoch checkpoint of the same run (prepare_checkpoints: a ResumeRefused, before any work, for
    an unfinished run's made otherwise); without, earlier checkpoints are discarded."""
    group = group or distributed.DistInfo(0, 1, False)
    backbone, weights, default_seeds = resolve(settings)
    config = adapter_config(settings, backbone)
    progress = progress and group.is_main
    types = list(types or settings.types or backbone.log_types)
    seeds = list(seeds) if seeds is not None else default_seeds
    epochs = epochs or settings.epochs
    duration = duration if duration is not None else backbone.log_duration
    run = run_description(settings, weights, types, seeds, epochs, duration, group.world_size)
    resuming = prepare_checkpoints(out, run, resume, report=group.is_main)
    with distributed.main_first(group):
        if group.is_main:
            start_checkpoints(out, run, resuming)
        logs = logs_for(types, seeds, "fine-tuning logs", duration, progress=progress)
    offsets = replayed_offsets(settings)
    seen = occluded_logs(
        logs, perception_at(settings.perception_dropout, settings.perception_occlusion, settings.hide_ego_acceleration)
    )
    groups = (backbone.samples([log], offsets, 0, config.past_view) for log in seen)
    torch.manual_seed(settings.seed)
    model = backbone.attached(backbone.load(weights), config).to(group.device)
    if progress:  # named by its folder: the demo fine-tunes two (the adapter, and the control in no_history/)
        print(f"{out}: ", end="")
        model.print_trainable_parameters()
    # every rank builds its samples at once (the same ones: a rank trains on its share of each batch); a cache
    # file two ranks write is written whole by each (stplug.utils.write_file_atomic), with the same content
    samples = frozen_samples(backbone, model, groups)
    loss = backbone.fine_tuning_loss(model.planner, settings)
    if resuming and progress:
        print(f"stplug finetune: resuming from the checkpoints in {out / 'checkpoints'}", file=sys.stderr)
    result = stplug.finetune(
        model,
        samples,
        loss,
        epochs=epochs,
        lr=settings.lr,
        seed=settings.seed,
        checkpoint_dir=out / "checkpoints",
        resume=resuming,
        progress=progress,
    )
    model.cpu()
    if group.is_main:
        model.save_adapter(out / "adapter")
        write_file_atomic(out / "training.json", json.dumps(result.history, indent=2).encode())
        write_file_atomic(
            out / "checkpoints" / RUN_RECORD, json.dumps({"run": run, "finished": True}, indent=1).encode()
        )
    return Finetuned(model, result, len(samples), len(logs))


def build_parser() -> argparse.ArgumentParser:
    parser = CommandParser(prog="stplug finetune", description=__doc__.splitlines()[0].split(": ", 1)[-1])
    add_arguments(parser)
    parser.add_argument(
        "--out",
        type=output_folder(OUTPUT_NAMES),
        default=Path("stplug-adapter"),
        help="folder for adapter/, checkpoints/ and training.json (default stplug-adapter); the same "
        "command run again resumes from its last epoch checkpoint, an unfinished run of other settings "
        "there is refused",
    )
    parser.add_argument(
        "--device",
        default="cpu",
        metavar="DEVICE",
        help="where the frozen backbone's passes and the training run: cpu (default), cuda (under "
        "torchrun each process's LOCAL_RANK GPU), cuda:N, or auto",
    )
    return parser


def main(argv: list[str] | None = None) -> None:
    parser = build_parser()
    args = parser.parse_args(argv)
    settings = settings_or_exit(parser, args)
    try:
        device = distributed.process_device(args.device)
    except ValueError as err:
        parser.error(f"--device: {err}")
    with distributed.process_group(device) as group:
        try:
            done = finetune_adapter(settings, args.out, group=group, resume=True)
        except ResumeRefused as err:  # raised before any work
            parser.error(str(err))
    if not group.is_main:
        return
    last = done.result.history[-1]
    print(
        f"{done.samples} samples from {done.logs} logs, {settings.epochs} epochs ({settings.recipe} recipe): "
        f"loss {last['loss']:.3f}; adapter in {args.out / 'adapter'} (evaluate it: {evaluate_command(settings, args.out)})"
    )


def evaluate_command(settings: FinetuneSettings, out: Path) -> str:
    """The ``stplug eval`` line that drives a fine-tuned adapter on the weights it was fine-tuned on."""
    weights = "" if settings.weights is None else f" --weights {shlex.quote(str(settings.weights))}"
    return f"stplug eval --backbone {settings.backbone}{weights} --adapter {shlex.quote(str(out / 'adapter'))}"

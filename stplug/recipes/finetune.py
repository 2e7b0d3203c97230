"""``stplug finetune``: fine-tuning of the adapter on a frozen backbone.

    stplug finetune --weights pluto_small.safetensors --out my-adapter

Defaults (FinetuneSettings): the backbone's own phase-1 training logs (as the paper
fine-tunes on nuPlan's training split; seeds 100-111 for the shipped Pluto-like
weights; ``--perturbed N`` adds N perturbed copies of each sample, the ego-state
augmentation of the backbone's own training: off, worse on validation at N = 2; ``--speed-warped N``
N speed-warped copies, the logged drive at another speed around the sample: off, worse at N = 1;
``--speed-warped-targets start`` supervises those copies over their first second only, ``start-held`` so
with their speed held, no return to the logged one: both worse on validation, R -3.7 and -4.6; ``expert``
supervises them whole on what the embedded expert drives from the warped state, the log's agents replaying,
labelled once and cached (stplug.backbones.pluto.warp_labels): level with the default on validation, R -0.33;
``expert-acc`` so, from the warped state with its present acceleration redrawn over +-3 m/s^2: R -0.53;
``expert-acc-view`` that acceleration only shown, the labels ``expert``'s: R -0.27), sum
fusion, a 1-layer decoder (``--decoder-layers``; the paper: 4), interval 10 over a 20-frame
window, 5 epochs, AdamW 1e-3 (``--lr``) / 1e-4
with warm-up + cosine and clipping 5.0 (stplug.finetune's defaults), and no comfort
term: with weight 1 both the hinge and LHPF's relative term ("relative": only
discomfort the expert does not show) made the shipped backbone drive worse on the
validation scenarios (README, "Does the adapter help here?"); ``--comfort-weight``
switches it on; ``--speed-weight`` weights the speed-profile term (stplug.losses.speed), whose default is the
backbone's own (Backbone.finetune_defaults): 1 for the Pluto-like backbone (chosen on validation for its shipped
weights, R 90.99 against 89.23 without it; on test, once, the adapter's gain R +1.32 against +0.42), 0 for the
PGP-like one, whose loss has no single plan to take it; ``--hide-ego-acceleration`` (also the Pluto-like
backbone's own default, since 2026-12-24: validation R 91.97 against 90.99, on test once R +2.25 against the backbone
over 5 seeds, +1.76 of it the backbone's own gain when driven so; ``--no-hide-ego-acceleration`` shows it; the
PGP-like backbone's features never read it) shows the frozen backbone the ego's acceleration as 0; ``--speed-start-weight`` the same term over the plan's
first second only, on top (start_speed_loss: the part a tracker drives; off, R +0.43 on validation at weight 1,
below the +0.5 a variant needs to be tested); ``--consistency-weight`` the consistency term (stplug.losses.consistency:
the supervised plan against the frozen backbone's plan made at the nearest past slot, over their common
future; off by default); ``--drivable-weight`` the drivable-area term (stplug.losses.drivable: the plan's
ego-box corners further off the drivable area than the ground truth's; off: it repairs the on-ramps and
costs lane following, docs/drivable-area.md) and ``--cross-track-weight`` the cross-track term
(stplug.losses.cross_track: the plan's distance to the ground truth's path; off: worse); ``--clearance-weight``
the clearance term (stplug.losses.clearance: the plan's ego box closer than the ground truth's to the other road
users' logged futures; the Pluto-like backbone's own default since 2026-12-24 at weight 3: validation R 93.46 against
91.97, on test once R +2.69 against the backbone over 5 seeds, +0.44 over the default without it; the PGP-like
backbone refuses it). History by
replay of the logged frame ``interval`` steps earlier (default) or by duplication of
the present (the paper's code), or ``self-rollout``: the log samples plus samples at
the states the frozen backbone itself visits in closed loop on the same scenarios,
labelled by the embedded expert's plan from there (or, ``--rollout-labels driven``, by
what the expert then drives from there; ``--rollout-non-reactive``: the other agents replay
the log meanwhile), with the backbone's own past as history
(recipes/self_rollout.py; DAgger-style), or ``recentred``: replay whose past frames are
re-expressed in the present sample's ego frame (LHPF's code re-runs its past views so; the
adapter then re-runs them in closed loop too, STConfig.past_view "current"); ``--history-dropout`` hides the past slot of a random
share of the samples in every batch, so that a missing slot is not out of distribution.
``--perception-dropout RATE`` fine-tunes on logs as a planner whose perception loses objects sees them
(stplug.sim.perception: each object hidden with probability RATE for each whole 1 s window, in the
present frame and in every past frame alike; the targets stay the expert's, who saw everything);
``--perception-occlusion`` hides the objects out of the ego's line of sight the same way;
``--hide-ego-acceleration`` shows the frozen backbone the ego's acceleration as 0 in every frame
(stplug.sim.ego_view: in closed loop it is the tracker's catch-up, which the planner would read back);
the adapter's STConfig.observation_views says so, and every driver shows it its observations so.
What the frozen backbone computes per sample is computed once (its Backbone record's
frozen_cache, then the past frames' planning frames). Writes the adapter folder,
per-epoch checkpoints and training.json under --out.

``--device`` runs the backbone's passes and the training on a GPU; under torchrun
(``torchrun --nproc-per-node N -m stplug finetune ...``) the N processes share each batch
(torch.distributed: gloo on CPUs, nccl on GPUs, one GPU a process), the main rank writing
the logs first (the others read them) and --out.
"""

from __future__ import annotations

import argparse
import hashlib
import itertools
import json
from collections.abc import Callable, Iterable, Sequence
from dataclasses import asdict, dataclass, fields
from dataclasses import replace as replace_fields
from pathlib import Path
from typing import Any

import torch
from torch.utils.data import default_collate

import stplug
from stplug.conventions import DT
from stplug.losses.clearance import CLEARANCE_MARGIN
from stplug.losses.speed import START_HORIZON
from stplug.sim import SCENARIO_TYPES
from stplug.training import distributed
from stplug.sim.ego_view import VIEW as EGO_VIEW
from stplug.sim.ego_view import EgoAccelerationHidden
from stplug.sim.perception import DROPOUT_WINDOW_S, occluded_logs, perception_at
from stplug.training.finetuning import FinetuneResult
from stplug.utils import write_file_atomic

from stplug.utils.arguments import (
    existing_file, non_negative_float, non_negative_int, output_folder, positive_float, positive_int, seeds_text,
    share,
)

from .drivable_maps import with_drivable_maps
from .logs import logs_for, parse_seeds
from .past_frames import with_past_frames, with_past_plans
from .registry import FINETUNE_DEFAULTED, Backbone, backbone_names, get_backbone
from .self_rollout import LABELS as ROLLOUT_LABELS
from .self_rollout import self_rollout_visits
from .train_backbone import add_backbone_argument
from .workers import worker_pool

WINDOW = 20  # frames of history the pool spans (2 s at 10 Hz)
COMFORT_CHOICES = ("hinge", "relative")
HISTORY_CHOICES = ("replay", "duplicate", "self-rollout", "recentred")
# how the speed-warped copies are supervised: over their whole target, over its first START_HORIZON only, or so
# with the copy's speed held (no return to the logged speed inside that second)
WARPED_TARGETS = ("whole", "start", "start-held", "expert", "expert-acc", "expert-acc-view")
EXPERT_WARPED_TARGETS = ("expert", "expert-acc", "expert-acc-view")  # the copies' targets driven by the expert (cached labels)
MASKED_WARPED_TARGETS = ("start", "start-held")  # the copies supervised over their first second only
REPLAYED = ("replay", "self-rollout", "recentred")  # history sources whose samples carry logged past frames
CONSISTENT = ("replay", "self-rollout")  # history sources whose past slot holds a plan in its own ego frame
PAST_VIEW = {"recentred": "current"}  # the past view of a history source; the others: "own"
DEFAULT_ROLLOUT_LABELS = "plan"
SELF_ROLLOUT_STRIDE = 5  # closed-loop steps between labelled visited states (0.5 s, as the log samples)
FROZEN_CHUNK = 512  # samples frozen at once: the Pluto-like encoder cache's shard, 8 past-frame batches


@dataclass(frozen=True)
class FinetuneSettings:
    """One fine-tuning configuration (what ``stplug ablate`` varies; every field has a CLI option)."""

    backbone: str = "pluto"
    weights: str | None = None  # None: the backbone's shipped weights
    finetune_seeds: str | None = None  # log seeds per type; None: the backbone's phase-1 training seeds
    perturbed: int = 0  # perturbed copies per log sample (the backbone's ego-state augmentation); 0: none
    speed_warped: int = 0  # speed-warped copies per log sample (the logged drive at another speed); 0: none
    speed_warped_targets: str = "whole"  # the copies' whole target, its first second (start, start-held), or the expert's drive
    epochs: int = 5
    lr: float = 1e-3  # AdamW's peak learning rate (the paper's; stplug.finetune's default)
    fusion: str = "sum"
    decoder_layers: int = 1  # the adapter's spatio-temporal decoder depth (STConfig.decoder_layers; the paper: 4)
    adapter_dropout: float = 0.1  # dropout inside the adapter while training (STConfig.dropout)
    interval: int = 10  # frames between pool slots; 20 leaves no past slot in the window
    comfort: str = "relative"  # the comfort term when comfort_weight > 0
    comfort_weight: float = 0.0  # off by default: measured worse at 1.0 (hinge and relative)
    comfort_smoothing: str = "nuplan"
    comfort_heading: str = "channels"  # "xy": headings derived from the positions
    speed_weight: float | None = None  # the speed-profile term (stplug.losses.speed); 0: off; None: the backbone's default
    speed_start_weight: float = 0.0  # the same term over the plan's first second only (start_speed_loss); 0: off
    consistency_weight: float = 0.0  # the consistency term against the nearest past slot's plan; 0: off
    drivable_weight: float = 0.0  # the drivable-area term (stplug.losses.drivable); 0: off
    cross_track_weight: float = 0.0  # the cross-track term (stplug.losses.cross_track); 0: off
    clearance_weight: float | None = None  # the clearance term (stplug.losses.clearance); 0: off; None: the backbone's default
    history: str = "replay"
    rollout_reactive: bool = True  # --history self-rollout: the other agents react (default) or replay the log
    rollout_labels: str = DEFAULT_ROLLOUT_LABELS  # --history self-rollout: the expert's plan from a visited state, or what it drives
    history_dropout: float = 0.0  # share of samples whose past slot is hidden, per batch
    slot_motion: bool = False  # past slots conditioned on the ego's motion since (STConfig.slot_motion, stplug.motion)
    perception_dropout: float = 0.0  # objects hidden from the planner's view of the logs (sim.perception); 0: none
    perception_occlusion: bool = False  # objects out of the ego's line of sight hidden too (sim.perception.LineOfSight)
    hide_ego_acceleration: bool | None = None  # the ego's acceleration shown as 0 (sim.ego_view); None: the backbone's default
    train_heads: bool = False
    seed: int = 0

    def __post_init__(self) -> None:
        for name in FINETUNE_DEFAULTED:  # None: the backbone's own default (Backbone.finetune_defaults)
            if getattr(self, name) is None:
                object.__setattr__(self, name, get_backbone(self.backbone).finetune_default(name))
        checks = [("epochs", self.epochs >= 1), ("lr", self.lr > 0), ("perturbed", self.perturbed >= 0),
                  ("speed_warped", self.speed_warped >= 0),
                  ("speed_warped_targets", self.speed_warped_targets in WARPED_TARGETS),
                  ("interval", self.interval >= 1), ("decoder_layers", self.decoder_layers >= 1),
                  ("comfort", self.comfort in COMFORT_CHOICES), ("comfort_weight", self.comfort_weight >= 0),
                  ("speed_weight", self.speed_weight >= 0), ("speed_start_weight", self.speed_start_weight >= 0),
                  ("consistency_weight", self.consistency_weight >= 0),
                  ("drivable_weight", self.drivable_weight >= 0), ("cross_track_weight", self.cross_track_weight >= 0),
                  ("clearance_weight", self.clearance_weight >= 0),
                  ("comfort_smoothing", self.comfort_smoothing in ("nuplan", "none")),
                  ("comfort_heading", self.comfort_heading in ("channels", "xy")),
                  ("history", self.history in HISTORY_CHOICES),
                  ("rollout_labels", self.rollout_labels in ROLLOUT_LABELS), ("history_dropout", 0 <= self.history_dropout < 1),
                  ("perception_dropout", 0 <= self.perception_dropout < 1),
                  ("adapter_dropout", 0 <= self.adapter_dropout < 1)]
        from stplug.fusion import FUSIONS  # the registry as it is now (a user's fusions included)

        checks.append(("fusion", self.fusion in FUSIONS))
        for name, neutral in (("rollout_labels", DEFAULT_ROLLOUT_LABELS), ("rollout_reactive", True)):
            if getattr(self, name) != neutral and self.history != "self-rollout":
                raise ValueError(f"FinetuneSettings: {name}={getattr(self, name)!r} sets up self-rollout samples; "
                                 f"history={self.history!r} has none (use history='self-rollout')")
        if self.speed_warped_targets != "whole" and self.speed_warped == 0:
            raise ValueError(f"FinetuneSettings: speed_warped_targets={self.speed_warped_targets!r} sets how the "
                             "speed-warped copies are supervised; speed_warped=0 makes none (use speed_warped >= 1)")
        if self.speed_warped_targets in MASKED_WARPED_TARGETS and self.history == "self-rollout":
            raise ValueError(f"FinetuneSettings: speed_warped_targets={self.speed_warped_targets!r} with "
                             "history='self-rollout' is not built: "
                             "the self-rollout samples carry no loss mask to batch with the copies' (use "
                             "history='replay')")
        if self.slot_motion and past_view_of(self.history) != "own":
            raise ValueError(f"FinetuneSettings: slot_motion conditions past frames seen in their own ego frame on the "
                             f"ego's motion since; history={self.history!r} already shows them in the present frame")
        if (self.perception_dropout > 0 or self.perception_occlusion) and self.history == "self-rollout":
            raise ValueError("FinetuneSettings: perception_dropout > 0 or perception_occlusion with "
                             "history='self-rollout' is not built: the "
                             "backbone's own closed loop that self-rollout records would have to be driven with the "
                             "same perception (use history='replay')")
        if self.drivable_weight > 0 and self.history == "self-rollout":
            raise ValueError("FinetuneSettings: drivable_weight > 0 with history='self-rollout' is not built: the "
                             "drivable-area maps are made per logged scenario (use history='replay')")
        if self.consistency_weight > 0 and (self.history not in CONSISTENT or not replayed_offsets(self)):
            raise ValueError(f"FinetuneSettings: consistency_weight={self.consistency_weight!r} compares the plan with "
                             "the one made at the nearest past slot, which needs a logged past slot in the window "
                             f"(history {' or '.join(CONSISTENT)}, interval < {WINDOW}); got history={self.history!r}, "
                             f"interval={self.interval!r}")
        bad = [name for name, ok in checks if not ok]
        if bad:
            hint = f" (registered fusions: {', '.join(sorted(FUSIONS))})" if "fusion" in bad else ""
            raise ValueError(f"FinetuneSettings: invalid {', '.join(f'{n}={getattr(self, n)!r}' for n in bad)}{hint}")

    def to_dict(self) -> dict[str, Any]:
        return asdict(self)

    def replace(self, **changes: Any) -> "FinetuneSettings":
        """These settings with ``changes`` (as ``dataclasses.replace``), a changed backbone's defaults followed.

        A backbone-defaulted setting (FINETUNE_DEFAULTED) is resolved when the settings are made, so
        ``dataclasses.replace(settings, backbone="pgp")`` would keep the Pluto-like backbone's speed-profile weight,
        which the PGP-like backbone's loss refuses. Here each such setting that holds the old backbone's default and
        is not among ``changes`` takes the new backbone's default instead; one set to another value is kept.
        """
        if changes.get("backbone", self.backbone) != self.backbone:
            old = get_backbone(self.backbone)
            for name in FINETUNE_DEFAULTED:
                if name not in changes and getattr(self, name) == old.finetune_default(name):
                    changes[name] = None  # None: the new backbone's own default (__post_init__)
        return replace_fields(self, **changes)

    @classmethod
    def from_args(cls, args: argparse.Namespace) -> "FinetuneSettings":
        return cls(**{f.name: getattr(args, f.name) for f in fields(cls) if hasattr(args, f.name)})


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """The fine-tuning options, shared by ``stplug finetune`` and ``stplug demo``."""
    add_backbone_argument(parser)
    d = FinetuneSettings()  # the fields' defaults; a backbone-defaulted one's option stays None: FinetuneSettings fills it
    speed_defaults = ", ".join(f"{name} {get_backbone(name).finetune_default('speed_weight'):g}"
                               for name in backbone_names())
    parser.add_argument("--weights", type=existing_file_text, default=None,
                        help="the frozen backbone's weight file (default: the shipped weights)")
    parser.add_argument("--finetune-seeds", type=seeds_text, default=None,
                        help="log seeds per type (default: the backbone's phase-1 training seeds, 100-111 for pluto)")
    parser.add_argument("--perturbed", type=non_negative_int, default=d.perturbed,
                        help="perturbed copies of each log sample, the ego-state augmentation the backbone was "
                             "trained with (2 for the shipped Pluto-like weights; default %(default)s: none)")
    parser.add_argument("--speed-warped", type=non_negative_int, default=d.speed_warped,
                        help="speed-warped copies of each log sample: the same place at 0.6-1.2 times the logged "
                             "speed, with a past and a way back to the logged speed that agree with it "
                             "(stplug.backbones.pluto.speed_warp; default %(default)s: none)")
    parser.add_argument("--speed-warped-targets", choices=WARPED_TARGETS, default=d.speed_warped_targets,
                        help="how the speed-warped copies are supervised: over their whole target (default), or "
                             f"start: over its first {START_HORIZON:g} s only, every term (how a plan starts from the "
                             "ego's own speed; their later seconds, off the log, no longer answer the traffic); "
                             "start-held: so, with the copy's speed held instead of returning to the logged speed; "
                             "expert: over the whole of what the embedded expert drives from the warped state instead "
                             "(the log's agents replaying; stplug.backbones.pluto.warp_labels, cached); expert-acc: "
                             "so, from the warped state with its present acceleration redrawn over +-3 m/s^2 (an "
                             "acceleration the plan should not simply continue); expert-acc-view: that acceleration "
                             "only shown, the label expert's (the plan should not depend on it)")
    parser.add_argument("--epochs", type=positive_int, default=d.epochs)
    parser.add_argument("--lr", type=positive_float, default=d.lr,
                        help="AdamW's peak learning rate, after warm-up (default %(default)s, the paper's)")
    parser.add_argument("--fusion", default=d.fusion)
    parser.add_argument("--decoder-layers", type=positive_int, default=d.decoder_layers,
                        help="depth of the adapter's spatio-temporal decoder (default %(default)s; the paper mirrors "
                             "Pluto's 4)")
    parser.add_argument("--adapter-dropout", type=share, default=d.adapter_dropout,
                        help="dropout inside the adapter while training (STConfig.dropout; default %(default)s)")
    parser.add_argument("--interval", type=positive_int, default=d.interval, help="frames between pool slots")
    parser.add_argument("--comfort", choices=COMFORT_CHOICES, default=d.comfort,
                        help="relative (default, LHPF's code): smooth-L1 between the plan's and the ground truth's "
                             "squared excess over nuPlan's limits; hinge: any excess")
    parser.add_argument("--comfort-weight", type=non_negative_float, default=d.comfort_weight,
                        help=f"weight of the comfort term (default {d.comfort_weight}: off)")
    parser.add_argument("--comfort-smoothing", choices=("nuplan", "none"), default=d.comfort_smoothing,
                        help="filter the plan like nuPlan's comfort metric first (default), or not (the paper)")
    parser.add_argument("--comfort-heading", choices=("channels", "xy"), default=d.comfort_heading,
                        help="headings for the comfort term from the heading channels (default) or from x, y")
    parser.add_argument("--speed-weight", type=non_negative_float, default=None,
                        help="weight of the speed-profile term: the supervised plan's step speeds against the "
                             "ground truth's, from the present pose on (stplug.losses.speed; 0: off; default: the "
                             f"backbone's own: {speed_defaults})")
    parser.add_argument("--speed-start-weight", type=non_negative_float, default=d.speed_start_weight,
                        help="weight of the start-speed term: the speed-profile term over the plan's first "
                             f"{START_HORIZON:g} s only, the part the tracker drives before the next plan, added "
                             "beside the whole-plan term (stplug.losses.speed.start_speed_loss; "
                             "default %(default)s: off)")
    parser.add_argument("--consistency-weight", type=non_negative_float, default=d.consistency_weight,
                        help="weight of the consistency term: the supervised plan against the frozen backbone's plan "
                             "made at the nearest past slot, over their common future (stplug.losses.consistency; "
                             "default %(default)s: off)")
    parser.add_argument("--drivable-weight", type=non_negative_float, default=d.drivable_weight,
                        help="weight of the drivable-area term: how much further (m) than the ground truth's the "
                             "supervised plan's ego-box corners lie outside the drivable area, on a map around each "
                             "sample (stplug.losses.drivable, after Pluto's collision term; default %(default)s: off)")
    parser.add_argument("--cross-track-weight", type=non_negative_float, default=d.cross_track_weight,
                        help="weight of the cross-track term: the mean distance (m) of the supervised plan's points to "
                             "the ground truth's path (stplug.losses.cross_track; default %(default)s: off)")
    clearance_defaults = ", ".join(f"{name} {get_backbone(name).finetune_default('clearance_weight'):g}"
                                   for name in backbone_names())
    parser.add_argument("--clearance-weight", type=non_negative_float, default=None,
                        help="weight of the clearance term: how much closer (m) than the ground truth the supervised "
                             f"plan's ego box comes to the other road users' logged futures, within "
                             f"{CLEARANCE_MARGIN:g} m (stplug.losses.clearance; 0: off; default: the backbone's own: "
                             f"{clearance_defaults})")
    parser.add_argument("--history", choices=HISTORY_CHOICES, default=d.history)
    parser.add_argument("--rollout-labels", choices=ROLLOUT_LABELS, default=d.rollout_labels,
                        help="--history self-rollout: label a visited state with the expert's 8 s plan from it "
                             "(default) or with the 8 s it then drives from it in closed loop (the logs' kind)")
    parser.add_argument("--rollout-non-reactive", dest="rollout_reactive", action="store_false",
                        help="--history self-rollout: the other agents replay the log while the backbone drives "
                             "and the expert labels (default: they react, nuPlan's IDM)")
    parser.add_argument("--history-dropout", type=share, default=d.history_dropout,
                        help="share of samples per batch whose past slot is hidden (default 0)")
    parser.add_argument("--slot-motion", action="store_true",
                        help="condition every past slot on the ego's motion since its frame (stplug.motion: scaled and "
                             "shifted by an MLP of that frame's ego pose in the present one; default: off)")
    parser.add_argument("--perception-dropout", type=share, default=d.perception_dropout, metavar="RATE",
                        help="fine-tune on the logs as a planner whose perception loses each object, with probability "
                             f"RATE, for each whole {DROPOUT_WINDOW_S:g} s window sees them (stplug.sim.perception; "
                             "present and past frames alike; stplug demo also drives every perceiving row so; "
                             "default 0: every object)")
    parser.add_argument("--perception-occlusion", action="store_true",
                        help="fine-tune on the logs as a planner whose perception loses every object hidden behind "
                             "another object's box sees them (stplug.sim.perception.LineOfSight; with "
                             "--perception-dropout too, dropout applies to what is in sight; stplug demo also drives "
                             "every perceiving row so; default: off)")
    hide_defaults = ", ".join(f"{name} {'on' if get_backbone(name).finetune_default('hide_ego_acceleration') else 'off'}"
                              for name in backbone_names())
    parser.add_argument("--hide-ego-acceleration", action=argparse.BooleanOptionalAction, default=None,
                        help="fine-tune with the ego's acceleration shown to the frozen backbone as 0 in every frame "
                             "(stplug.sim.ego_view: in closed loop it is the tracker's catch-up, which the planner "
                             "would read back and continue; the adapter's folder says so, and stplug eval drives it "
                             "so; stplug demo adds the backbone driven so as a control); default: the backbone's "
                             f"own: {hide_defaults}")
    parser.add_argument("--train-heads", action="store_true",
                        help="also train (copies of) the backbone's output heads, as the paper does")
    parser.add_argument("--seed", type=non_negative_int, default=d.seed)


OUTPUT_NAMES = {"adapter", "checkpoints", "training.json"}  # what finetune_adapter writes under --out


def existing_file_text(text: str) -> str:
    """--weights: a file that exists (kept as text: FinetuneSettings stores it)."""
    return str(existing_file(text))


def settings_or_exit(parser: argparse.ArgumentParser, args: argparse.Namespace) -> FinetuneSettings:
    """The FinetuneSettings of parsed arguments; a combination they reject ends the command (argparse's exit 2)."""
    try:
        settings = FinetuneSettings.from_args(args)
        resolve(settings)
    except (ValueError, KeyError) as err:
        parser.error(str(err.args[0] if err.args else err))
    return settings


def past_view_of(history: str) -> str:
    """The STConfig.past_view of a history source."""
    return PAST_VIEW.get(history, "own")


def replayed_offsets(settings: FinetuneSettings) -> tuple[int, ...]:
    """The past slot offsets the fine-tuning samples of ``settings`` carry: every past slot of the window for
    a replayed history source (none when interval >= window), none otherwise."""
    if settings.history not in REPLAYED:
        return ()
    return tuple(stplug.STConfig(interval=settings.interval, window=WINDOW).slot_offsets[1:])


def resolve(settings: FinetuneSettings) -> tuple[Backbone, Path, list[int]]:
    """The backbone, its weight file and the fine-tuning seeds (defaults filled in from the backbone)."""
    backbone = get_backbone(settings.backbone)
    backbone.check_settings(settings)
    if past_view_of(settings.history) not in backbone.past_views:
        raise ValueError(f"backbone {backbone.name!r} cannot build past views in the present frame "
                         f"(--history {settings.history}); it supports --history "
                         f"{', '.join(h for h in HISTORY_CHOICES if past_view_of(h) in backbone.past_views)}")
    weights = Path(settings.weights) if settings.weights else backbone.weights
    if not weights.is_file():
        raise SystemExit(f"no backbone weights at {weights}; train some with `stplug train-backbone`")
    return backbone, weights, parse_seeds(settings.finetune_seeds or backbone.train_seeds)


def hiding_history(share: float, seed: int, collate: Callable[[list[Any]], Any] = default_collate
                   ) -> Callable[[list[Any]], Any]:
    """A collate that marks the past slot of each sample missing with probability ``share`` (seeded)."""
    generator = torch.Generator().manual_seed(seed)

    def hide(examples: list[Any]) -> Any:
        batch = collate(examples)
        valid = batch.get("past_valid") if isinstance(batch, dict) else None
        if share > 0 and valid:
            batch["past_valid"] = {o: v & (torch.rand(v.shape, generator=generator) >= share) for o, v in valid.items()}
        return batch

    return hide


def consistency_offset(settings: FinetuneSettings) -> int | None:
    """The past slot whose plan the consistency term compares with (the nearest one), or None when it is off."""
    return -settings.interval if settings.consistency_weight > 0 else None


@dataclass
class Finetuned:
    model: stplug.STModel
    result: FinetuneResult
    samples: int
    logs: int


def self_rollout_samples(backbone: Backbone, weights: Path, logs: Sequence[Any], past_offsets: tuple[int, ...],
                         labels: str = "plan", reactive: bool = True, hide_ego_acceleration: bool = False) -> list[Any]:
    """The frozen backbone's own closed loop on ``logs``, labelled by the expert (recipes/self_rollout.py); with
    ``hide_ego_acceleration`` driven and sampled with the ego's acceleration shown as 0 (stplug.sim.ego_view)."""
    if backbone.visited_samples is None:
        raise ValueError(f"backbone {backbone.name!r} has no visited_samples: --history self-rollout needs it")
    visits = _visits(backbone, weights, logs, labels, reactive, hide_ego_acceleration)
    if hide_ego_acceleration:
        visits = [replace_fields(v, log=occluded_logs([v.log], EgoAccelerationHidden())[0]) for v in visits]
    return backbone.visited_samples(visits, past_offsets, "own")


def _visits(backbone: Backbone, weights: Path, logs: Sequence[Any], labels: str, reactive: bool,
            hide_ego_acceleration: bool = False) -> list[Any]:
    """The self-rollout visits of ``logs`` for the weight file ``weights`` (from the cache, or driven now)."""
    sha = hashlib.sha256(Path(weights).read_bytes()).hexdigest()
    return self_rollout_visits(backbone, backbone.load(weights), logs, sha, SELF_ROLLOUT_STRIDE, labels=labels,
                               reactive=reactive, hide_ego_acceleration=hide_ego_acceleration)


def self_rollout_data_set(settings: FinetuneSettings) -> tuple[Any, ...]:
    """What a self-rollout data set depends on: settings with one key share the driven and labelled scenarios
    (weights and seeds as resolved, so the shipped file named or left to its default is one set)."""
    backbone, weights, seeds = resolve(settings)
    return (backbone.name, weights.resolve(), tuple(seeds), settings.rollout_labels, settings.rollout_reactive,
            bool(settings.hide_ego_acceleration))


def _share_logs(settings: FinetuneSettings, types: Sequence[str], share: int, shares: int,
                duration: float | None) -> tuple[Backbone, Path, list[Any]]:
    """The backbone, weight file and every ``shares``-th fine-tuning log of ``settings`` from the ``share``-th on."""
    backbone, weights, seeds = resolve(settings)
    logs = logs_for(types, seeds, "fine-tuning logs", duration if duration is not None else backbone.log_duration,
                    workers=1, progress=False)[share::shares]
    return backbone, weights, logs


def self_rollout_share(settings: FinetuneSettings, types: Sequence[str], share: int, shares: int,
                        duration: float | None = None) -> None:
    """Drive and label (into the self-rollout cache) every ``shares``-th fine-tuning scenario of ``settings``
    from the ``share``-th on; a worker's job of cache_driven_data."""
    backbone, weights, logs = _share_logs(settings, types, share, shares, duration)
    _visits(backbone, weights, logs, settings.rollout_labels, settings.rollout_reactive,
            bool(settings.hide_ego_acceleration))


def warp_label_data_set(settings: FinetuneSettings) -> tuple[Any, ...]:
    """What the expert's labels of the speed-warped copies depend on (the scenarios and the copies, not the weights)."""
    backbone, _, seeds = resolve(settings)
    return (backbone.name, tuple(seeds), settings.speed_warped, settings.speed_warped_targets)


def warp_label_share(settings: FinetuneSettings, types: Sequence[str], share: int, shares: int,
                     duration: float | None = None) -> None:
    """Label (into the warp-label cache, stplug.backbones.pluto.warp_labels) the speed-warped copies of every
    ``shares``-th fine-tuning scenario of ``settings`` from the ``share``-th on; a worker's job of cache_driven_data."""
    backbone, _, logs = _share_logs(settings, types, share, shares, duration)
    for log in logs:  # no past frames: only the copies' labels are wanted here
        backbone.samples([log], (), 0, "own", speed_warped=settings.speed_warped,
                         warp_targets=settings.speed_warped_targets)


def driven_data_sets(settings: FinetuneSettings) -> dict[tuple[Any, ...], Callable[..., None]]:
    """The data of ``settings`` that the world drives before a fine-tuning can start (cached), each set's key
    -> the job that fills a share of it: self-rollout history, the expert's labels of speed-warped copies."""
    sets: dict[tuple[Any, ...], Callable[..., None]] = {}
    if settings.history == "self-rollout":
        sets[("self-rollout",) + self_rollout_data_set(settings)] = self_rollout_share
    if settings.speed_warped and settings.speed_warped_targets in EXPERT_WARPED_TARGETS:
        sets[("warp-labels",) + warp_label_data_set(settings)] = warp_label_share
    return sets


def cache_driven_data(settings: Sequence[FinetuneSettings], types: Sequence[str], workers: int,
                      duration: float | None = None) -> int:
    """Fill the cache of each distinct driven data set among ``settings`` (driven_data_sets: self-rollout history,
    the expert's labels of speed-warped copies; the logs of ``types`` x each one's fine-tuning seeds, ``duration`` s
    or the backbone's) before their fine-tunings run side by side, each set's scenarios dealt to ``workers``
    processes of one torch thread: otherwise every fine-tuning that finds the cache empty drives and labels the
    whole set itself (two ``stplug ablate`` workers each spent about 10 minutes on the same 168 self-rollout
    scenarios). Returns how many sets.

    A share's closed loop batches fewer scenarios side by side than one pass over all would, so its network
    outputs differ at the float rounding level (stplug.recipes.workers.evaluate_in_workers says the same of
    evaluation); the cache is keyed by the weights and the scenarios, not by the batching."""
    distinct = {key: (job, s) for s in settings for key, job in driven_data_sets(s).items()}
    if not distinct:
        return 0
    with worker_pool(workers) as pool:
        jobs = [pool.submit(job, s, tuple(types), k, workers, duration)
                for job, s in distinct.values() for k in range(workers)]
        for job in jobs:
            job.result()
    return len(distinct)


def frozen_samples(backbone: Backbone, model: stplug.STModel, groups: Iterable[list[Any]],
                   chunk: int = FROZEN_CHUNK, plan_offset: int | None = None) -> list[Any]:
    """The samples of ``groups`` (in order) with what the frozen backbone computes of them done once: its
    ``frozen_cache`` (the Pluto-like encoder's output), with ``plan_offset`` the plan it makes at that past
    slot (with_past_plans, for the consistency term), then the past frames' planning frames.

    ``chunk`` samples at a time, so that the raw past features (about 40 kB per frame for the Pluto-like
    planner: 4 GB for interval 1's 19 past slots over 5,208 samples) never pile up; a multiple of the
    encoder's and the past frames' batch sizes, so every batch holds the rows one pass over all samples
    would give it (the same numbers)."""
    out: list[Any] = []
    pending: list[Any] = []

    def freeze(part: list[Any]) -> None:
        cached = backbone.frozen_cache(model.planner, part)
        if plan_offset is not None:
            cached = with_past_plans(model, cached, plan_offset)
        out.extend(with_past_frames(model, cached))

    for group in groups:
        pending += group
        while len(pending) >= chunk:
            freeze(pending[:chunk])
            pending = pending[chunk:]
    if pending:
        freeze(pending)
    return out


def finetune_adapter(settings: FinetuneSettings, out: Path, types: Sequence[str], seeds: Sequence[int] | None = None,
                     epochs: int | None = None, duration: float | None = None, progress: bool = True,
                     group: distributed.DistInfo | None = None) -> Finetuned:
    """Fine-tune an adapter on the frozen backbone; writes out/adapter, checkpoints, training.json.

    ``seeds`` and ``epochs`` override the settings' (the demo's --quick). ``group``: the torchrun process
    group this process has joined (distributed.process_group; default: this process alone on the CPU); the
    frozen backbone's passes and the training run on its device (the returned model is on the CPU); its main
    rank writes the logs first (the others then read them) and the files under ``out``; every rank builds
    the samples and trains on its share of each batch."""
    group = group or distributed.DistInfo(0, 1, False)
    device = group.device
    backbone, weights, default_seeds = resolve(settings)
    config = stplug.STConfig(fusion=settings.fusion, interval=settings.interval, window=WINDOW,
                             decoder_layers=settings.decoder_layers, dropout=settings.adapter_dropout,
                             history="duplicate" if settings.history == "duplicate" else "current",
                             past_view=past_view_of(settings.history), slot_motion=settings.slot_motion,
                             observation_views=(EGO_VIEW,) if settings.hide_ego_acceleration else (),
                             train_modules=backbone.retrained + (backbone.heads if settings.train_heads else ()))
    progress = progress and group.is_main
    with distributed.main_first(group):
        logs = logs_for(types, list(seeds) if seeds is not None else default_seeds, "fine-tuning logs",
                        duration if duration is not None else backbone.log_duration, progress=progress)
    offsets = replayed_offsets(settings)
    seen = occluded_logs(logs, perception_at(settings.perception_dropout, settings.perception_occlusion,
                                             settings.hide_ego_acceleration))
    warped = {"speed_warped": settings.speed_warped}
    if settings.speed_warped_targets in MASKED_WARPED_TARGETS:  # only then a loss mask: every other set as before
        warped["warped_steps"] = round(START_HORIZON / DT)
        warped["warp_held"] = settings.speed_warped_targets == "start-held"
    elif settings.speed_warped_targets in EXPERT_WARPED_TARGETS:  # the expert's drive from the warped state, whole
        warped["warp_targets"] = settings.speed_warped_targets
    groups: Iterable[list[Any]] = (backbone.samples([log], offsets, settings.perturbed, config.past_view, **warped)
                                   for log in seen)
    if settings.drivable_weight > 0:  # each log's samples with the outside-distance map around their pose
        groups = (with_drivable_maps(group, log.scenario.roadmap) for group, log in zip(groups, seen))
    if settings.history == "self-rollout":
        groups = itertools.chain(groups, [self_rollout_samples(backbone, weights, logs, offsets,
                                                                  settings.rollout_labels, settings.rollout_reactive,
                                                                  bool(settings.hide_ego_acceleration))])
    torch.manual_seed(settings.seed)
    model = stplug.attach(backbone.load(weights), config=config).to(device)
    if progress:
        model.print_trainable_parameters()
    # every rank builds its samples at once (the same ones: a rank trains on its share of each batch); a cache
    # file two ranks write is written whole by each (stplug.utils.write_file_atomic), with the same content
    samples = frozen_samples(backbone, model, groups, plan_offset=consistency_offset(settings))
    loss = backbone.loss(model.planner, settings)
    result = stplug.finetune(model, samples, loss, epochs=epochs or settings.epochs, lr=settings.lr, seed=settings.seed,
                             checkpoint_dir=out / "checkpoints", resume=False, progress=progress,
                             collate=hiding_history(settings.history_dropout, settings.seed))
    model.cpu()
    if group.is_main:
        model.save_adapter(out / "adapter")
        write_file_atomic(out / "training.json", json.dumps(result.history, indent=2).encode())
    return Finetuned(model, result, len(samples), len(logs))


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(prog="stplug finetune", description=__doc__.splitlines()[0])
    add_arguments(parser)
    parser.add_argument("--types", nargs="+", default=None, choices=SCENARIO_TYPES, metavar="TYPE",
                        help="scenario types of the fine-tuning logs (default: the backbone's training types)")
    parser.add_argument("--out", type=output_folder(OUTPUT_NAMES), default=Path("stplug-adapter"),
                        help="folder for adapter/, checkpoints/ and training.json (default stplug-adapter)")
    parser.add_argument("--device", default="cpu", metavar="DEVICE",
                        help="where the frozen backbone's passes and the training run: cpu (default), cuda (under "
                             "torchrun each process's LOCAL_RANK GPU), cuda:N, or auto (a GPU where torch sees one, "
                             "else the CPU); the adapter is written from the CPU either way")
    args = parser.parse_args(argv)
    settings = settings_or_exit(parser, args)
    try:
        device = distributed.process_device(args.device)
    except ValueError as err:
        parser.error(f"--device: {err}")
    types = args.types or list(get_backbone(settings.backbone).log_types)
    with distributed.process_group(device) as group:
        done = finetune_adapter(settings, args.out, types, group=group)
    if not group.is_main:
        return
    last = done.result.history[-1]
    print(f"{done.samples} samples from {done.logs} logs, {settings.epochs} epochs: loss {last['loss']:.3f}; "
          f"adapter in {args.out / 'adapter'} (evaluate it: stplug eval --backbone {settings.backbone} "
          f"--adapter {args.out / 'adapter'})")

"""stplug glue for the bundled PGP-like planner (stplug.backbones.pgp).

Importing this module registers TAP for PGPPlanner, so ``stplug.attach(planner)`` needs no tap
argument, and BACKBONE, the record through which ``stplug train-backbone / finetune / demo
--backbone pgp`` train, fine-tune and drive it.

Where the adapter sits, and why. PGP's traversal samples are drawn afresh every frame, so the
sample axis does not correspond from one frame to the next; what does is the target's encoding
after it has attended to the lane graph, ``target_context`` (b, d): one vector per frame that
the policy (which traversals are sampled), the aggregator (its attention query and half of
every sample's encoding) and the latent-variable decoder all read. That is the planning site:
the pool keeps it per frame, the spatio-temporal decoder fuses the present with the past and
cross-attends to the graph's node encodings (the site's ``nodes`` argument, padding
``node_mask``), and its output replaces ``target_context``, so everything downstream plans from
the refined encoding. As the paper does for L-PGP, the latent-variable decoder is retrained
with the adapter (RETRAINED: trained as a copy, the shipped weights untouched) and there is no
comfort term. Identity at init holds exactly: the adapter's output layer starts at zero, the
copy starts equal to the decoder, and sampling draws the same numbers (model.py), so a freshly
attached planner plans exactly as the backbone (tested), and ``disabled()`` is the backbone.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from stplug.backbones.pgp.checkpoint import SHIPPED_SMALL, load_planner, save_planner
from stplug.backbones.pgp.data import collate_logs
from stplug.backbones.pgp.model import PRESETS, PGPPlanner
from stplug.backbones.pgp.planner import PGPSimPlanner
from stplug.backbones.pgp.train import pgp_loss, train_backbone

from stplug.recipes.backbone import Backbone, register_backbone
from stplug.sim.commonroad import COMMONROAD_PROTOCOL_DURATION, INTERSECTION_TYPES
from stplug.tap import Tap
from stplug.tap_registry import register_tap

TAP = Tap(
    planning=("target_context", "b d"),
    scene=("target_context@nodes", "b n d"),
    scene_mask=("target_context@node_mask", "b n"),
    trajectory=("[trajectory]", "b k t c"),
    score=("[probability]", "b k"),
    trajectory_channels="x y",
)
RETRAINED = ("decoder",)  # the latent-variable decoder, retrained with the adapter (the paper's L-PGP)
TRAIN_SEEDS = "100-139"  # the shipped weights' log seeds per intersection type (3 x 40 scenes of 20 s)
TRAIN_EPOCHS = 20

register_tap(PGPPlanner, TAP)


def _own_view_only(past_view: str) -> None:
    if past_view != "own":
        raise ValueError(f"the PGP-like backbone builds past frames in their own frame only (asked for {past_view!r})")


def _samples(
    logs: Sequence[Any], past_offsets: tuple[int, ...], perturbed: int, past_view: str = "own"
) -> list[dict[str, Any]]:
    if perturbed:
        raise ValueError(f"the PGP-like backbone has no perturbed samples (asked for {perturbed} per sample)")
    _own_view_only(past_view)
    return collate_logs(logs, past_offsets=past_offsets)  # type: ignore[return-value]


def _train(
    planner: PGPPlanner, samples: Sequence[Mapping[str, Any]], epochs: int, batch_size: int, lr: float, seed: int
) -> list[dict[str, float]]:
    return train_backbone(planner, samples, epochs, batch_size, lr, seed=seed)


class PGPLoss:
    """Fine-tuning loss: phase 1's (minADE_5 + minADE_10 + MR_5 + MR_10 + 0.5 pi_bc) on the wrapped output."""

    def __call__(
        self, output: Mapping[str, Any], captured: Any, batch: Mapping[str, Any]
    ) -> tuple[Any, dict[str, float]]:
        return pgp_loss(output, batch)


PLAN_TERMS = (("speed_weight", "speed-profile"), ("clearance_weight", "clearance"))  # terms on one supervised plan
# its part of the recipes (stplug.recipes.settings): the paper's L-PGP is fine-tuned without a comfort term, its
# decoder retrained (RETRAINED), past frames in their own frame
RECIPES = {"paper": {"comfort_weight": 0.0, "history": "replay"}}


def _check_settings(settings: Any) -> None:
    if settings.comfort_weight > 0:
        raise ValueError(
            "the PGP-like backbone is fine-tuned without a comfort term, as the paper's L-PGP "
            f"(got comfort_weight {settings.comfort_weight})"
        )
    for field, term in PLAN_TERMS:
        weight = getattr(settings, field)
        if weight > 0:
            raise ValueError(
                "the PGP-like backbone's loss scores trajectories as a set (minADE, miss rate) and has no "
                f"supervised plan to take a {term} term (got {field} {weight})"
            )
    if settings.slot_motion and TAP.ego_pose is None:
        raise ValueError(
            "the PGP-like backbone's features carry no ego pose for motion-aware past slots (got slot_motion)"
        )


def _loss(planner: PGPPlanner, settings: Any) -> PGPLoss:
    _check_settings(settings)
    return PGPLoss()


BACKBONE = Backbone(
    name="pgp",
    weights=SHIPPED_SMALL,
    presets=PRESETS,
    default_preset="small",
    new=PGPPlanner,
    load=load_planner,
    save=save_planner,
    samples=_samples,
    train=_train,
    recipes=RECIPES,
    loss=_loss,
    check_settings=_check_settings,
    drive=PGPSimPlanner,
    retrained=RETRAINED,
    train_seeds=TRAIN_SEEDS,
    train_epochs=TRAIN_EPOCHS,
    train_types=INTERSECTION_TYPES,
    log_duration=COMMONROAD_PROTOCOL_DURATION,
    protocol="commonroad",
)
register_backbone(BACKBONE)

"""History by replay without a backbone pass per epoch: each past frame's planning frame computed once.

With the backbone frozen, the planning embedding of a logged past frame never
changes during fine-tuning, so ``STModel.past_frame`` runs it once per sample
here and the samples carry the result in place of the past inputs
(``STModel.replay`` accepts either). ``with_past_plans`` adds the frozen backbone's plan made at one
past slot, in the present frame, for the consistency term (stplug.losses.consistency).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch.utils.data import default_collate

from stplug.losses.consistency import shift_past_plan
from stplug.model import STModel
from stplug.training.devices import module_device, move_to

PAST_FRAME_BATCH = 64  # past frames run through the frozen backbone at once


def with_past_frames(model: STModel, samples: Sequence[Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Samples whose past inputs are replaced by the frozen backbone's planning frames (in memory);
    the caller's samples are not changed (shallow copies)."""
    device = module_device(model)
    result = [dict(s) for s in samples]
    offsets = sorted({o for s in samples for o in s.get("past", {})})
    for offset in offsets:
        have = [i for i, s in enumerate(samples) if offset in s.get("past", {})]
        for start in range(0, len(have), PAST_FRAME_BATCH):
            rows = have[start : start + PAST_FRAME_BATCH]
            batch = move_to(default_collate([samples[i]["past"][offset] for i in rows]), device)
            frame = {k: v.cpu() for k, v in model.past_frame(batch).items()}  # kept with the samples
            for j, i in enumerate(rows):
                result[i]["past"] = {**result[i]["past"], offset: {k: v[j] for k, v in frame.items()}}
    return result


def with_past_plans(model: STModel, samples: Sequence[Mapping[str, Any]], offset: int) -> list[dict[str, Any]]:
    """Samples with "past_plan" (T, 2) and "past_plan_mask" (T,): the frozen backbone's best plan made at the
    past slot ``offset`` (its raw past inputs, before ``with_past_frames``), moved into the present ego frame by
    the sample's "past_pose" and onto the present's time grid (stplug.losses.consistency.shift_past_plan).
    A sample whose slot is missing (no past frame, or past_valid False) gets an empty mask."""
    channels = model.tap.channels
    if "x" not in channels or "y" not in channels:
        raise ValueError(f"with_past_plans needs 'x' and 'y' among the tap's trajectory channels, got {channels}")
    xy_index = [channels.index("x"), channels.index("y")]
    result = [dict(s) for s in samples]
    have = [i for i, s in enumerate(samples) if offset in s.get("past", {})]
    lacking = [i for i in have if offset not in samples[i].get("past_pose", {})]
    if lacking:
        raise KeyError(f"sample {lacking[0]} has a past frame at offset {offset} but no past_pose[{offset}] "
                       "(the past ego's pose in the present frame, stplug.backbones.past_frames.add_past)")
    device = module_device(model)
    plans: dict[int, np.ndarray] = {}
    for start in range(0, len(have), PAST_FRAME_BATCH):
        rows = have[start : start + PAST_FRAME_BATCH]
        batch = move_to(default_collate([samples[i]["past"][offset] for i in rows]), device)
        best = model.backbone_plan(batch)  # (b, T, C)
        for j, i in enumerate(rows):
            plans[i] = best[j][:, xy_index].cpu().numpy()
    for i, sample in enumerate(result):
        if i in plans:
            xy, valid = shift_past_plan(plans[i], sample["past_pose"][offset].numpy(), offset)
            valid &= bool(sample.get("past_valid", {}).get(offset, True))
        else:
            steps = len(sample["target"])
            xy, valid = np.zeros((steps, 2), np.float32), np.zeros(steps, bool)
        sample["past_plan"], sample["past_plan_mask"] = torch.as_tensor(xy), torch.as_tensor(valid)
    return result

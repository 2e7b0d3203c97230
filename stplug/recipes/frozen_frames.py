"""History by replay without a backbone pass per epoch: each past frame's planning frame computed once.

With the backbone frozen, the planning embedding of a logged past frame never
changes during fine-tuning, so ``STModel.past_frame`` runs it once per sample
here and the samples carry the result in place of the past inputs
(``STModel.replay`` accepts either).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

from torch.utils.data import default_collate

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

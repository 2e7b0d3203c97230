"""A positive control for the memory: when the past frame shows what the present hides, fine-tuning by
replay learns to read it from the past slot (so a memory that adds nothing on a world says something of
that world's logs, not of the adapter)."""

from __future__ import annotations

from typing import Any

import torch
from torch.utils.data import default_collate

import stplug
from stplug.losses import PlanningLoss
from stplug.toys import TINY, TOYS, examples
from stplug.toys.pretrain import pretrain

TOY = TOYS["single"]  # flat inputs: the ego's x, y, speed, yaw rate, then noise
SPEED = 2  # the input channel the present frame hides
PAST = -10  # the past frame: 10 planning steps earlier, its speed within a few per cent of the present's


def _data(n: int, seed: int, past: bool, hide_speed: bool = True) -> list[dict[str, Any]]:
    out = []
    for example in examples(TOY, TINY, n, seed=seed, past_offset=PAST):  # targets from the true present
        inputs = example["inputs"].clone()
        if hide_speed:
            inputs[SPEED] = 0.0
        sample = {"inputs": inputs, "target": example["target"]}
        if past:
            sample["past"] = example["past"]
        out.append(sample)
    return out


def _held_out_loss(
    model: stplug.STModel, data: list[dict[str, Any]], loss: PlanningLoss, past_valid: bool = True
) -> float:
    batch = default_collate(data)
    with torch.no_grad():
        if "past" in batch:
            valid = {PAST: torch.full((len(data),), past_valid)}
            with model.replay(batch["past"], valid):
                model(batch["inputs"])
        else:
            model(batch["inputs"])
        return loss(None, model.captured, batch)[1]["imitation"]


def test_the_adapter_reads_from_its_past_slot_what_the_present_frame_hides() -> None:
    torch.manual_seed(0)
    planner, tap = TOY.build(TINY), TOY.tap(TINY)
    pretrain(planner, tap, _data(1024, 0, past=False, hide_speed=False), epochs=20)  # the backbone sees the speed
    planner.eval()
    loss = PlanningLoss.for_tap(tap, comfort_weight=0.0)
    probe = stplug.attach(planner, tap, stplug.STConfig(interval=20))  # exactly the backbone at init
    full = _held_out_loss(probe, _data(512, 2, past=False, hide_speed=False), loss)
    hidden = _held_out_loss(probe, _data(512, 2, past=False), loss)
    probe.unload()
    assert hidden > 1.3 * full  # the speed matters to the expert's future

    held_out: dict[str, float] = {}
    for name, config, past in (
        ("memory", stplug.STConfig(interval=10), True),
        ("no past slot", stplug.STConfig(interval=20), False),
    ):
        torch.manual_seed(0)
        model = stplug.attach(planner, tap, config)
        stplug.finetune(model, _data(512, 1, past), loss, epochs=15, progress=False)
        held_out[name] = _held_out_loss(model, _data(512, 2, past), loss)
        if past:
            held_out["memory, past slot hidden"] = _held_out_loss(model, _data(512, 2, past), loss, past_valid=False)
        model.unload()
    assert held_out["memory"] < 0.85 * held_out["no past slot"]  # the past slot carries the speed
    assert held_out["memory, past slot hidden"] > held_out["no past slot"]  # ... and it is the slot that does

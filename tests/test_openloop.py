"""`stplug openloop`: open-loop ADE / FDE / loss on held-out logs, with the past slots replayed or hidden."""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path
from typing import Any, Iterator

import pytest
import torch

from stplug.candidates import Candidates
from stplug.recipes.openloop import OpenLoopRow, markdown, open_loop, open_loop_row

T = 6  # steps of the toy targets (the start error reads step START_STEP)


class _Captured(Candidates):
    def best(self) -> torch.Tensor:
        return self.trajectory[torch.arange(self.trajectory.shape[0]), self.score.argmax(1)]


class _StubModel:
    """Two candidates per row: the target shifted by 1 m in y and ``ahead`` m in x (scored higher) and by 3 m in y
    (lower)."""

    def __init__(self, ahead: float = 0.0) -> None:
        self.ahead = ahead
        self.seen_valid: list[dict[int, torch.Tensor] | None] = []
        self.captured: _Captured | None = None

    def eval(self) -> "_StubModel":
        return self

    @contextmanager
    def replay(self, past: dict[int, Any], valid: dict[int, torch.Tensor] | None) -> Iterator[None]:
        self.seen_valid.append(valid)
        yield

    def __call__(self, inputs: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        target = inputs["target_copy"]
        near, far = target.clone(), target.clone()
        near[..., 1] += 1.0
        near[..., 0] += self.ahead
        far[..., 1] += 3.0
        self.captured = _Captured(torch.stack([near, far], 1), torch.tensor([[2.0, 1.0]]).repeat(len(target), 1), None)
        return {}


def _sample(x_end: float, valid_steps: int) -> dict[str, Any]:
    target = torch.zeros(T, 2)
    target[:, 0] = torch.linspace(0.0, x_end, T)
    mask = torch.arange(T) < valid_steps
    return {
        "inputs": {"target_copy": target},
        "target": target,
        "target_mask": mask,
        "past": {-10: {"x": torch.zeros(1)}},
        "past_valid": {-10: torch.tensor(True)},
    }


def test_ade_and_fde_are_of_the_best_scored_candidate_on_valid_steps() -> None:
    model = _StubModel()
    samples = [_sample(3.0, T), _sample(6.0, 2)]
    row = open_loop_row("stub", model, samples, lambda output, captured, batch: (torch.tensor(0.5), {}))
    assert row == OpenLoopRow("stub", 0.5, 1.0, 1.0, 0.0, 2)  # the higher-scored candidate is 1 m off everywhere
    assert model.seen_valid[0][-10].tolist() == [True, True]  # past slots replayed as logged
    open_loop_row("stub", model, samples, lambda *_: (torch.tensor(0.0), {}), hide_past=True)
    assert model.seen_valid[-1][-10].tolist() == [False, False]  # ... or hidden
    assert markdown([row]).splitlines()[2] == "| stub | 0.5000 | 1.0000 | 1.0000 | 0.0000 | 2 |"


def test_the_start_error_is_along_the_heading_at_the_tracker_s_preview_point() -> None:
    """A plan 0.6 m ahead of its target everywhere (and 1 m aside): start error 0.6 m, whatever the valid steps."""
    from stplug.recipes.openloop import START_STEP
    from stplug.sim.ego import PREVIEW_STEPS

    assert START_STEP == PREVIEW_STEPS - 1 and START_STEP < T  # the point 0.5 s ahead
    row = open_loop_row(
        "stub", _StubModel(ahead=0.6), [_sample(3.0, T), _sample(6.0, T)], lambda *_: (torch.tensor(0.0), {})
    )
    assert row.start == pytest.approx(0.6, abs=1e-6)
    short = _sample(6.0, START_STEP)  # its target ends before the preview point: not counted there
    short["inputs"]["target_copy"] = short["target"].clone()  # the plan is made from the true target ...
    short["target"][START_STEP:] = 99.0  # ... and the invalid steps hold anything (98.4 m off, were they read)
    assert open_loop_row(
        "stub", _StubModel(ahead=0.6), [_sample(3.0, T), short], lambda *_: (torch.tensor(0.0), {})
    ).start == pytest.approx(0.6, abs=1e-6)
    assert row.ade == pytest.approx((1.0 + 0.36) ** 0.5, abs=1e-6)


def test_open_loop_rows_of_the_shipped_backbone_and_adapters(tmp_path: Path) -> None:
    from stplug.adapters.pluto import BACKBONE

    from stplug.recipes.finetune import FinetuneSettings, finetune_adapter
    from stplug.recipes.logs import logs_for

    for interval in (10, 20):
        finetune_adapter(
            FinetuneSettings(interval=interval, epochs=1, finetune_seeds="100"),
            tmp_path / f"i{interval}",
            ["following_lane_with_lead"],
            duration=1.0,
            progress=False,
        )
    adapters = [tmp_path / "i10" / "adapter", tmp_path / "i20" / "adapter"]
    rows = open_loop("pluto", None, adapters, ["following_lane_with_lead"], [300], duration=2.0)
    assert [r.planner for r in rows] == [
        "backbone",
        str(adapters[0]),
        f"{adapters[0]}, past slots hidden",
        str(adapters[1]),
    ]  # interval 20 has no past slot to hide
    assert len({r.samples for r in rows}) == 1 and rows[0].samples == 5  # every 0.5 s of 2 s, both ends
    # the backbone's row is the planner's own best candidate, computed here without stplug
    log = logs_for(["following_lane_with_lead"], [300], "log", 2.0)
    samples = BACKBONE.samples(log, (), 0, "own")
    planner = BACKBONE.load(BACKBONE.weights)
    batch = torch.utils.data.default_collate(samples)
    with torch.no_grad():
        out = planner(batch["inputs"])
    score = out["score"].masked_fill(batch["inputs"]["refs_mask"][..., None], float("-inf")).flatten(1)
    trajectory = out["trajectory"].flatten(1, 2)
    best = trajectory[torch.arange(len(score)), score.argmax(1)]
    error = torch.linalg.vector_norm(best[..., :2] - batch["target"][..., :2], dim=-1)
    mask = batch["target_mask"].bool()
    ade = float(((error * mask).sum(-1) / mask.sum(-1)).mean())
    assert rows[0].ade == pytest.approx(ade, abs=1e-5)

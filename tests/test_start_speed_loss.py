"""The start-speed term (stplug.losses.speed.start_speed_loss): the speed-profile term over a plan's first second."""

from __future__ import annotations

import argparse

import pytest
import torch
import torch.nn.functional as F
from hypothesis import given, settings
from hypothesis import strategies as st

from stplug.candidates import Candidates
from stplug.losses import PlanningLoss, speed_profile_loss, start_speed_loss
from stplug.losses.speed import START_HORIZON
from stplug.recipes.ablate import KEYED_FROM_CHANGE
from stplug.recipes.finetune import FinetuneSettings, add_arguments
from stplug.recipes.registry import get_backbone

DT = 0.1  # s between points
T = 40  # points
START_STEPS = round(START_HORIZON / DT)  # steps the term compares


def driven(speeds: torch.Tensor) -> torch.Tensor:
    """(T + 1, 2): the origin, then the points of a straight drive along x at ``speeds`` (T,) m/s per step."""
    x = torch.cat([torch.zeros(1, dtype=torch.float64), (speeds * DT).cumsum(0)])
    return torch.stack([x, torch.zeros_like(x)], -1)


@settings(max_examples=40, deadline=None)
@given(start=st.lists(st.floats(0.0, 20.0), min_size=START_STEPS, max_size=START_STEPS),
       later=st.lists(st.floats(0.0, 20.0), min_size=T - START_STEPS, max_size=T - START_STEPS),
       truth_speed=st.floats(0.0, 20.0))
def test_it_is_the_speed_profile_term_of_the_first_second(start: list[float], later: list[float],
                                                          truth_speed: float) -> None:
    """Equal to the whole-plan term on the plans cut after the first second; blind to every step after it."""
    speeds = torch.tensor(start + later, dtype=torch.float64)
    pred, truth = driven(speeds), driven(torch.full((T,), truth_speed, dtype=torch.float64))
    cut = START_STEPS + 1  # points: the origin and the first second's
    expected = speed_profile_loss(pred[:cut], truth[:cut], dt=DT)
    assert float(start_speed_loss(pred, truth, dt=DT)) == pytest.approx(float(expected), abs=1e-9)
    changed_later = driven(torch.tensor(start + [s + 7.0 for s in later], dtype=torch.float64))
    assert float(start_speed_loss(changed_later, truth, dt=DT)) == pytest.approx(float(expected), abs=1e-9)


def test_a_rushed_start_costs_the_start_term_more_than_the_whole_plan_term() -> None:
    """One first step at 5.4 m/s from an ego at 3.2: 1 of 10 steps for the start term, 1 of 40 for the whole plan."""
    truth = driven(torch.full((T,), 3.2, dtype=torch.float64))
    rushed_speeds = torch.full((T,), 3.2, dtype=torch.float64)
    rushed_speeds[0] = 5.4
    rushed = driven(rushed_speeds)
    step = float(F.smooth_l1_loss(torch.tensor(5.4), torch.tensor(3.2)))
    assert float(start_speed_loss(rushed, truth, dt=DT)) == pytest.approx(step / START_STEPS, abs=1e-6)
    assert float(speed_profile_loss(rushed, truth, dt=DT)) == pytest.approx(step / T, abs=1e-6)


def test_masks_and_horizons() -> None:
    truth = driven(torch.full((T,), 4.0, dtype=torch.float64))[None]
    pred = truth.clone()
    pred[0, 3:] += 50.0  # wild from point 3 on ...
    valid = torch.ones(1, T + 1, dtype=torch.bool)
    valid[0, 3:] = False  # ... where the target does not exist
    assert float(start_speed_loss(pred, truth, valid, DT)) == pytest.approx(0.0, abs=1e-6)
    assert float(start_speed_loss(pred, truth, None, DT)) > 1.0
    with pytest.raises(ValueError, match="at least one step"):
        start_speed_loss(pred, truth, None, DT, horizon=0.01)


def test_planning_loss_adds_it_beside_the_whole_plan_term() -> None:
    truth = driven(torch.full((T,), 3.2, dtype=torch.float64))[1:]  # (T, 2) without the origin, as a target is
    rushed = truth + torch.tensor([2.2 * DT, 0.0], dtype=torch.float64)  # same speeds, first step 5.4 m/s
    trajectory = torch.stack([rushed, rushed])[None].float().requires_grad_(True)  # (1, K=2, T, 2)
    cand = Candidates(trajectory, torch.zeros(1, 2), None)
    batch = {"target": truth[None].float()}
    loss = PlanningLoss(("x", "y"), prepend_origin=True, comfort_weight=0.0, speed_weight=1.0, speed_start_weight=2.0)
    total, logs = loss(None, cand, batch)
    step = float(F.smooth_l1_loss(torch.tensor(5.4), torch.tensor(3.2)))
    assert logs["speed_start"] == pytest.approx(step / START_STEPS, abs=1e-4)
    expected = logs["imitation"] + logs["speed"] + 2.0 * logs["speed_start"]
    assert float(total.detach()) == pytest.approx(expected, abs=1e-6)
    total.backward()
    assert trajectory.grad is not None and trajectory.grad.abs().sum() > 0
    assert "speed_start" not in PlanningLoss(("x", "y"), prepend_origin=True, comfort_weight=0.0)(None, cand, batch)[1]
    with pytest.raises(ValueError, match="speed_start_weight must be"):
        PlanningLoss(("x", "y"), speed_start_weight=-1.0)


def test_settings_cli_and_keys() -> None:
    """Off by default and left out of run keys there (old runs keep theirs); refused below 0 and by the PGP-like
    backbone."""
    assert FinetuneSettings().speed_start_weight == 0.0
    assert KEYED_FROM_CHANGE["speed_start_weight"] == 0.0
    with pytest.raises(ValueError, match="speed_start_weight"):
        FinetuneSettings(speed_start_weight=-0.5)
    pgp = get_backbone("pgp")
    with pytest.raises(ValueError, match="start-speed term"):
        pgp.loss(None, FinetuneSettings(backbone="pgp", speed_start_weight=1.0))
    pluto = get_backbone("pluto")
    loss = pluto.loss(pluto.new(pluto.presets["tiny"]), FinetuneSettings(speed_start_weight=3.0))
    assert (loss.speed_start_weight, loss.speed_weight) == (3.0, 1.0)  # beside the backbone's whole-plan default


def test_the_option_reaches_the_settings() -> None:
    parser = argparse.ArgumentParser()
    add_arguments(parser)
    assert FinetuneSettings.from_args(parser.parse_args(["--speed-start-weight", "2"])).speed_start_weight == 2.0
    assert FinetuneSettings.from_args(parser.parse_args([])).speed_start_weight == 0.0
    with pytest.raises(SystemExit):
        parser.parse_args(["--speed-start-weight", "-1"])

"""Plans re-timed never to start faster than the ego drives (stplug.sim.start_speed)."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from stplug.conventions import DT, NUPLAN_LIMITS
from stplug.sim import Observation, generate_log, make_scenario, run_closed_loop
from stplug.sim.metrics.nuplan import comfort_signals
from stplug.sim.start_speed import StartSpeedAligned, retimed_plan

STEPS = 80


def drive(speeds: np.ndarray, curvature: float = 0.0) -> np.ndarray:
    """A plan (T, 3) driven at ``speeds`` (T,) m/s per step along an arc of ``curvature`` (1/m) from the origin."""
    s = np.cumsum(speeds * DT)
    if abs(curvature) < 1e-9:
        return np.stack([s, np.zeros_like(s), np.zeros_like(s)], 1)
    heading = curvature * s
    return np.stack([np.sin(heading) / curvature, (1 - np.cos(heading)) / curvature, heading], 1)


def step_speeds(plan: np.ndarray) -> np.ndarray:
    return np.linalg.norm(np.diff(np.concatenate([np.zeros((1, 2)), plan[:, :2]]), axis=0), axis=1) / DT


speed_profiles = st.lists(st.floats(0.5, 25.0), min_size=2, max_size=6).map(
    lambda knots: np.interp(np.linspace(0, 1, STEPS), np.linspace(0, 1, len(knots)), knots))


@settings(max_examples=60, deadline=None)
@given(speed_profiles, st.floats(-0.05, 0.05))
def test_a_plan_that_starts_at_the_present_speed_is_unchanged(speeds: np.ndarray, curvature: float) -> None:
    plan = drive(speeds, curvature)
    assert np.allclose(retimed_plan(plan, step_speeds(plan)[0], 2.0), plan, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(speed_profiles, st.floats(-0.05, 0.05), st.floats(0.0, 10.0))
def test_a_plan_that_starts_slower_than_the_ego_is_driven_as_it_is(speeds: np.ndarray, curvature: float,
                                                                  faster: float) -> None:
    """It brakes: the re-timing never delays that."""
    plan = drive(speeds, curvature)
    assert np.allclose(retimed_plan(plan, step_speeds(plan)[0] + faster, 2.0), plan, atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(speed_profiles, st.floats(0.0, 30.0), st.floats(0.3, 5.0))
def test_a_fast_start_is_driven_at_the_present_speed_and_the_plans_own_speeds_after_the_fade(
        speeds: np.ndarray, present: float, blend_s: float) -> None:
    out = retimed_plan(drive(speeds), present, blend_s)  # a straight path: step lengths are arc lengths
    driven = step_speeds(out)
    start = min(present, speeds[0])
    assert driven[0] == pytest.approx(start, abs=1e-6)
    fade = np.clip(1 - DT * np.arange(STEPS) / blend_s, 0, None)
    assert np.allclose(driven, np.maximum(speeds + (start - speeds[0]) * fade, 0), atol=1e-6)
    after = DT * np.arange(STEPS) >= blend_s
    assert np.allclose(driven[after], speeds[after], atol=1e-6)


@settings(max_examples=60, deadline=None)
@given(speed_profiles, st.floats(-0.05, 0.05), st.floats(0.0, 30.0), st.floats(0.3, 5.0))
def test_the_retimed_drive_is_never_ahead_of_the_plans_own(speeds: np.ndarray, curvature: float, present: float,
                                                          blend_s: float) -> None:
    plan = drive(speeds, curvature)
    path = np.concatenate([np.zeros((1, 2)), plan[:, :2]])
    own = np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))  # (T,) the plan's arc length at each step
    _, reached = on_polyline(retimed_plan(plan, present, blend_s)[:, :2], path)  # (T,) the re-timed drive's
    assert np.all(reached <= own + 1e-6)


def on_polyline(points: np.ndarray, polyline: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For each point (N, 2): its distance to the polyline (P, 2) and the arc length of its nearest point there."""
    a, b = polyline[:-1], polyline[1:]
    ab = b - a
    length = np.linalg.norm(ab, axis=1)
    t = np.clip(np.einsum("nsk,sk->ns", points[:, None] - a[None], ab) / np.maximum(length, 1e-12) ** 2, 0, 1)
    nearest = a[None] + t[..., None] * ab[None]
    gap = np.linalg.norm(points[:, None] - nearest, axis=-1)  # (N, segments)
    seg = gap.argmin(1)
    start = np.concatenate([[0.0], np.cumsum(length)])[:-1]
    return gap[np.arange(len(points)), seg], start[seg] + t[np.arange(len(points)), seg] * length[seg]


@settings(max_examples=60, deadline=None)
@given(speed_profiles, st.floats(-0.01, 0.01).filter(lambda c: abs(c) > 1e-4), st.floats(0.0, 30.0))
def test_the_retimed_plan_stays_on_the_path_and_never_goes_back(speeds: np.ndarray, curvature: float,
                                                              present: float) -> None:
    plan = drive(speeds, curvature)
    out = retimed_plan(plan, present, 2.0)
    path = np.concatenate([np.zeros((1, 2)), plan[:, :2]])
    gap, along = on_polyline(out[:, :2], path)
    assert gap.max() < 1e-6  # every point on the plan's path
    assert np.all(np.diff(along) >= -1e-9)  # never back along it
    heading = np.interp(along, np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]),
                        np.concatenate([[0.0], plan[:, 2]]))
    assert np.allclose(out[:, 2], heading, atol=1e-6)  # the path's heading there


def test_a_standing_plan_stays_standing_and_bad_arguments_are_refused() -> None:
    assert np.allclose(retimed_plan(np.zeros((STEPS, 3)), 10.0, 2.0), 0.0)
    with pytest.raises(ValueError, match="blend_s"):
        retimed_plan(np.zeros((STEPS, 3)), 1.0, 0.0)
    with pytest.raises(ValueError, match=r"\(T, 3\)"):
        retimed_plan(np.zeros((STEPS, 2)), 1.0, 2.0)
    with pytest.raises(ValueError, match="blend_s"):
        StartSpeedAligned(object(), float("nan"))  # type: ignore[arg-type]


class TooFast:
    """Plans straight ahead at ``speed`` m/s whatever the ego drives; remembers the streams it was told ended."""

    def __init__(self, speed: float) -> None:
        self.speed = speed
        self.ended: list[str] = []

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        return np.stack([drive(np.full(STEPS, self.speed)) for _ in observations])

    def end(self, stream_ids: Sequence[str]) -> None:
        self.ended.extend(stream_ids)


def test_the_wrapper_retimes_every_plan_and_passes_on_the_end_of_streams() -> None:
    log = generate_log(make_scenario("following_lane_with_lead", 0, duration=2.0))
    inner = TooFast(speed=float(log.ego[log.start].v) + 4.0)
    aligned = StartSpeedAligned(inner, blend_s=2.0)
    obs = log.observation(log.start)
    out = aligned.plan([obs], ["a"])
    assert out.shape == (1, STEPS, 3)
    assert np.allclose(out[0], retimed_plan(inner.plan([obs], ["a"])[0], float(obs.ego_now.v), 2.0))
    aligned.end(["a"])
    assert inner.ended == ["a"]


def test_aligned_plans_keep_the_acceleration_bound_that_a_too_fast_start_breaks() -> None:
    log = generate_log(make_scenario("following_lane_with_lead", 0, duration=2.0))
    speed = float(log.ego[log.start].v) + 4.0  # m/s: 2 m/s^2 above the start speed when spread over 2 s
    peaks = {}
    for name, planner in {"raw": TooFast(speed), "aligned": StartSpeedAligned(TooFast(speed), 2.0)}.items():
        rollout = run_closed_loop([log], planner, reactive=False)[0]
        assert rollout.error is None
        peaks[name] = float(comfort_signals(rollout.ego)["lon_acc"].max())
    assert peaks["raw"] > NUPLAN_LIMITS.lon_acc_max > peaks["aligned"]


class SlowStart(TooFast):
    """Plans straight ahead from ``speed`` m/s, accelerating at 1 m/s^2, whatever the ego drives."""

    def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
        return np.stack([drive(self.speed + DT * np.arange(1, STEPS + 1)) for _ in observations])


def test_a_planner_that_keeps_starting_slow_is_not_driven_faster_in_closed_loop() -> None:
    """Re-timed both ways (the first rule), each replanning kept the present speed and added the plan's
    acceleration: the ego ran away from a planner that asks to drive slowly. Slowing only, it follows as raw."""
    log = generate_log(make_scenario("following_lane_with_lead", 0, duration=4.0))
    slow = 0.5 * float(log.ego[log.start].v)  # m/s: every plan starts at half the logged start speed
    final = {}
    for name, planner in {"raw": SlowStart(slow), "aligned": StartSpeedAligned(SlowStart(slow), 2.0)}.items():
        rollout = run_closed_loop([log], planner, reactive=False)[0]
        assert rollout.error is None
        final[name] = float(rollout.ego.v[-10:].max())
    assert final["aligned"] <= final["raw"] + 0.1


def test_unusable_plans_reach_the_closed_loops_own_check() -> None:
    class Broken(TooFast):
        def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
            return np.full((len(observations), STEPS, 3), np.nan)

    log = generate_log(make_scenario("following_lane_with_lead", 0, duration=1.0))
    rollout = run_closed_loop([log], StartSpeedAligned(Broken(10.0)), reactive=False)[0]
    assert rollout.error is not None and "NaN" in rollout.error

    class Words(TooFast):
        def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
            return [["go"]] * len(observations)  # type: ignore[return-value]

    rollout = run_closed_loop([log], StartSpeedAligned(Words(10.0)), reactive=False)[0]
    assert rollout.error is not None and "not numeric" in rollout.error


def test_one_scenarios_broken_plan_leaves_the_others_retimed() -> None:
    class HalfBroken(TooFast):
        def plan(self, observations: Sequence[Observation], stream_ids: Sequence[str]) -> np.ndarray:
            plans = super().plan(observations, stream_ids)
            plans[0, 5] = np.nan
            return plans

    log = generate_log(make_scenario("following_lane_with_lead", 0, duration=1.0))
    obs = log.observation(log.start)
    inner = HalfBroken(float(obs.ego_now.v) + 4.0)
    out = StartSpeedAligned(inner, 2.0).plan([obs, obs], ["a", "b"])
    raw = inner.plan([obs, obs], ["a", "b"])
    assert np.isnan(out[0, 5]).all() and np.array_equal(out[0], raw[0], equal_nan=True)  # handed on as it was
    assert np.allclose(out[1], retimed_plan(raw[1], float(obs.ego_now.v), 2.0))


def test_a_driven_planner_with_an_alignment_drives_the_backbones_plans_retimed() -> None:
    """stplug eval / ablate --align-start-speed: DrivenPlanner wraps the backbone's driver, and what it drives is
    the driver's plans re-timed."""
    from stplug.recipes.registry import DrivenPlanner, get_backbone

    weights = get_backbone("pluto").weights
    plain, aligned = DrivenPlanner("pluto", weights)(), DrivenPlanner("pluto", weights, None, 2.0)()
    assert isinstance(aligned, StartSpeedAligned) and not isinstance(plain, StartSpeedAligned)
    log = generate_log(make_scenario("starting_left_turn", 0, duration=1.0))
    obs = log.observation(log.start)
    expected = retimed_plan(plain.plan([obs], ["a"])[0], float(obs.ego_now.v), 2.0)
    assert np.allclose(aligned.plan([obs], ["b"])[0], expected, atol=1e-9)


def test_stplug_eval_drives_both_learned_planners_aligned_and_the_expert_as_it_is(monkeypatch: pytest.MonkeyPatch) -> None:
    import stplug.recipes.evaluate as evaluate
    from stplug.recipes.cli import main
    from stplug.sim import ExpertPlanner

    seen: dict[str, object] = {}

    def capture(planners: dict[str, object], *_: object, **__: object) -> list:
        seen.update(planners)
        raise KeyboardInterrupt  # stop before any driving

    monkeypatch.setattr(evaluate, "logs_for", lambda *_, **__: [])
    monkeypatch.setattr(evaluate, "evaluate_in_workers", capture)
    with pytest.raises(KeyboardInterrupt):
        main(["eval", "--seeds", "0", "--align-start-speed", "1.5"])
    assert type(seen["expert"]()) is ExpertPlanner  # type: ignore[operator]  # neither re-timed nor occluded
    assert seen["backbone"].align_start_s == 1.5  # type: ignore[attr-defined]
    with pytest.raises(KeyboardInterrupt):
        main(["eval", "--seeds", "0"])
    assert seen["backbone"].align_start_s is None  # type: ignore[attr-defined]


@pytest.mark.parametrize("module", ["stplug.recipes.demo", "stplug.recipes.demo_commonroad"])
def test_the_demos_drive_their_learned_rows_with_the_alignment_asked_for(module: str,
                                                                         monkeypatch: pytest.MonkeyPatch) -> None:
    import importlib

    from stplug.recipes.registry import get_backbone

    demo = importlib.import_module(module)
    seen: list[object] = []
    monkeypatch.setattr(demo, "evaluate", lambda planners, *_, **__: seen.extend(planners.values()) or [])
    monkeypatch.setattr(demo, "cached_logs" if module.endswith(".demo") else "scene_logs", lambda *_, **__: [])
    weights = str(get_backbone("pluto").weights)
    extra = (1.0, True) if module.endswith(".demo") else ([], 1.0)
    for align in (None, 2.0):
        demo.learned_rows("backbone", "pluto", weights, None, [], *extra, align)
    assert [p.align_start_s for p in seen] == [None, 2.0]  # type: ignore[attr-defined]

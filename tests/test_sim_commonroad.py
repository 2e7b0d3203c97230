"""CommonRoad files in stplug.sim: every shipped file loads, replays its recording exactly and drives in closed loop."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("commonroad", reason="commonroad-io is not installed (pip install 'stplug[commonroad]')")

from stplug.sim import ExpertPlanner, IDMPlanner, LogReplayPlanner, generate_log, run_closed_loop  # noqa: E402
from stplug.sim.commonroad import BUNDLED_FOLDER, CommonRoadError, load_commonroad  # noqa: E402
from stplug.sim.metrics import score_rollout  # noqa: E402
from stplug.sim.observation import HISTORY_STEPS  # noqa: E402
from stplug.sim.state import rear_axle_to_centre  # noqa: E402
from stplug.sim.stv_search import CAPlanner, NCAPlanner  # noqa: E402

FOLDER = BUNDLED_FOLDER  # the real files shipped with the package
FILES = sorted(FOLDER.glob("*.xml")) if FOLDER.is_dir() else []
needs_files = pytest.mark.skipif(not FILES, reason=f"the CommonRoad files are absent ({FOLDER})")


def _xml(path: Path):  # type: ignore[no-untyped-def]
    from stplug.sim.commonroad import _open

    return _open(path)


@needs_files
@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_every_file_loads_with_its_lanelets_recording_and_start(path: Path) -> None:
    (scenario,) = load_commonroad(path)
    xml, problems = _xml(path)
    assert len(scenario.roadmap.lanes) == len(xml.lanelet_network.lanelets)
    assert scenario.source == str(path) and scenario.name.startswith(path.stem)
    # the recording at the file's own time steps, to 1e-6 (DEU_A9 is at 0.2 s: every other world frame)
    states = scenario.recorded.states
    ratio = int(round(xml.dt / 0.1))
    for a, obstacle in enumerate(xml.dynamic_obstacles):
        recorded = [obstacle.initial_state] + list(obstacle.prediction.trajectory.state_list[1:])
        for state in recorded:
            step = int(round(float(getattr(state.time_step, "start", state.time_step))))
            frame = HISTORY_STEPS + step * ratio
            position = getattr(state.position, "center", state.position)
            xy = np.array([position.x, position.y]) if hasattr(position, "x") else np.asarray(position, float)
            assert np.abs(states[frame, a].xy - xy).max() < 1e-6
            assert states[frame, a].valid == 1.0
    # the ego starts at the planning problem's state (CommonRoad gives the centre; the world keeps the rear axle)
    problem = list(problems.planning_problem_dict.values())[0]
    ego = scenario.ego
    centre = rear_axle_to_centre(np.array([ego.x, ego.y]), np.asarray(ego.heading))
    start = getattr(problem.initial_state.position, "center", problem.initial_state.position)
    start = np.array([start.x, start.y]) if hasattr(start, "x") else np.asarray(start, float)
    assert np.abs(centre - start).max() < 1e-6
    # the route is a chain of successors from a lanelet holding the start
    route = list(scenario.route)
    scenario.roadmap.path(route)
    assert route[0] in scenario.roadmap.lanes_containing(start[None], margin=0.5)[0]
    if scenario.goal.lanelets:
        assert route[-1] in scenario.goal.lanelets


@needs_files
@pytest.mark.parametrize("path", FILES, ids=lambda p: p.stem)
def test_closed_loop_on_every_file(path: Path) -> None:
    (scenario,) = load_commonroad(path)
    log = generate_log(scenario)
    assert np.array_equal(log.agents.array[: len(scenario.recorded.states)], scenario.recorded.states.array)
    drives = [(planner, reactive, protocol) for planner in (LogReplayPlanner([log]), ExpertPlanner(), IDMPlanner())
              for reactive in (False, True) for protocol in ("nuplan", "commonroad")]  # fmt: skip
    drives += [(planner, True, "commonroad") for planner in (CAPlanner(), NCAPlanner())]  # the search baselines' own
    for planner, reactive, protocol in drives:
        (rollout,) = run_closed_loop([log], planner, reactive=reactive, protocol=protocol)
        assert rollout.error is None
        assert len(rollout.ego) == int(round(scenario.duration / 0.1)) + 1
        result = score_rollout(rollout)
        assert 0.0 <= result.score <= 1.0 and result.metrics["DIST"] >= 0.0
    (replayed,) = run_closed_loop([log], LogReplayPlanner([log]), reactive=False)
    assert np.array_equal(replayed.agents.array, log.agents.array[log.start : log.start + len(replayed.agents)])


@needs_files
def test_a_file_at_another_time_step_is_resampled_to_the_world_s() -> None:
    path = FOLDER / "DEU_A9-3_1_T-1.xml"
    (scenario,) = load_commonroad(path)
    states = scenario.recorded.states
    a = int(np.argmax(states.valid.sum(0)))
    track = states[HISTORY_STEPS:, a]
    valid = track.valid == 1.0
    step = np.linalg.norm(np.diff(track.xy[valid], axis=0), axis=1)
    # 0.1 s frames between the 0.2 s records: about half a recorded step each, and no jumps
    assert step.max() < 0.1 * track.v[valid].max() * 1.2 + 1e-6
    assert np.all(np.abs(np.diff(track.heading[valid])) < 0.1)


def test_a_missing_or_truncated_file_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(CommonRoadError, match="no such CommonRoad file"):
        load_commonroad(tmp_path / "absent.xml")
    if FILES:
        broken = tmp_path / "broken.xml"
        broken.write_text(FILES[0].read_text()[:3000])
        with pytest.raises(CommonRoadError, match=r"broken.xml: commonroad-io cannot read it"):
            load_commonroad(broken)


@needs_files
def test_a_lanelet_with_one_bound_is_a_clear_error(tmp_path: Path) -> None:
    import re

    text = (FOLDER / "USA_US101-3_3_T-1.xml").read_text()
    first = re.search(r'<lanelet id="(\d+)">', text)
    assert first is not None
    start = first.end()
    right = re.compile(r"<rightBound>.*?</rightBound>", re.S).search(text, start)
    assert right is not None
    broken = tmp_path / "one_bound.xml"
    broken.write_text(
        text[: right.start()] + "<rightBound><point><x>0</x><y>0</y></point></rightBound>" + text[right.end() :]
    )
    with pytest.raises(
        CommonRoadError,
        match=rf"one_bound.xml: (lanelet {first.group(1)} needs a left and a right bound"
        r"|commonroad-io cannot read it)",
    ):
        load_commonroad(broken)


@needs_files
def test_a_commonroad_scene_renders_to_png(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from stplug.sim.render import render_png

    (scenario,) = load_commonroad(FOLDER / "USA_Peach-4_8_T-1.xml")
    log = generate_log(scenario)
    (rollout,) = run_closed_loop([log], ExpertPlanner(), reactive=False)
    path = render_png(rollout, len(rollout.ego) // 2, tmp_path / "peach.png", title=scenario.name)
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and path.stat().st_size > 10_000


@needs_files
def test_sim_eval_runs_the_commonroad_protocol_on_files(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from stplug.sim.baseline_eval import main

    main(["--protocol", "commonroad", "--files", str(FOLDER / "USA_US101-3_3_T-1.xml"), "--out", str(tmp_path)])
    text = (tmp_path / "closed_loop.md").read_text()
    assert "| planner | mode | n | DIST | JERK | FCT | SCT | failures |" in text
    assert "| expert | NR | 1 |" in text and "| log_replay | R | 1 |" in text


@needs_files
def test_the_commonroad_protocol_runs_20_s_past_the_recording() -> None:
    (scenario,) = load_commonroad(FOLDER / "USA_US101-3_3_T-1.xml", duration=20.0)
    assert scenario.duration == 20.0
    log = generate_log(scenario)
    (rollout,) = run_closed_loop([log], ExpertPlanner(), reactive=False, protocol="commonroad")
    assert rollout.error is None and len(rollout.ego) == 201
    assert (rollout.agents.valid[-1] == 0).all()  # the recording (3.1 s) ended long before


@pytest.mark.parametrize("scenario_type", ["starting_left_turn", "traversing_pickup_dropoff", "changing_lane"])
def test_a_generated_scene_round_trips_through_a_commonroad_file(tmp_path: Path, scenario_type: str) -> None:
    from stplug.sim import make_scenario
    from stplug.sim.agents import STATIC
    from stplug.sim.commonroad import lanelet_id, to_commonroad
    from stplug.sim.geometry import wrap_angle
    from stplug.sim.scenarios import AgentSpec

    scenario = make_scenario(scenario_type, 1, duration=4.0)
    cone = AgentSpec(STATIC, (0.5, 0.5), np.array([[30.0, 6.0], [31.0, 6.0]]), 0.0, 0.0, v0=0.0)  # a road object
    scenario = dataclasses.replace(scenario, agents=[*scenario.agents, cone])
    log = generate_log(scenario)
    path = to_commonroad(log, tmp_path / f"{scenario_type}.xml")
    (back,) = load_commonroad(path)
    same = lambda i: None if i is None else lanelet_id(i)  # noqa: E731 - ids are written shifted by one
    assert sorted(back.roadmap.lanes) == sorted(map(lanelet_id, scenario.roadmap.lanes))
    assert back.route == tuple(map(lanelet_id, scenario.route))
    for lane_id, lane in scenario.roadmap.lanes.items():
        other = back.roadmap.lanes[lanelet_id(lane_id)]
        assert np.abs(other.centerline.points - lane.centerline.points).max() < 1e-6
        assert abs(other.width - lane.width) < 1e-6 and abs(other.speed_limit - lane.speed_limit) < 1e-6
        assert (other.successors, other.left, other.right, other.is_connector) == (
            [lanelet_id(i) for i in lane.successors],
            same(lane.left),
            same(lane.right),
            lane.is_connector,
        )
    recorded = back.recorded.states.array[HISTORY_STEPS:]
    logged = log.agents.array[log.start : log.start + len(recorded)]
    valid = logged[..., 4] > 0
    assert np.array_equal(recorded[..., 4] > 0, valid)
    assert np.abs(recorded[..., :2] - logged[..., :2])[valid].max() < 1e-6
    assert np.abs(wrap_angle(recorded[..., 2] - logged[..., 2]))[valid].max() < 1e-6
    assert [a.kind for a in back.agents] == [a.kind for a in scenario.agents]
    ego = back.ego
    assert abs(ego.x - log.ego[log.start].x) < 1e-6 and abs(ego.y - log.ego[log.start].y) < 1e-6


def test_the_generated_intersection_set_is_the_paper_s_54_scenes() -> None:
    from stplug.sim.commonroad import INTERSECTION_TYPES, intersection_scenarios

    scenes = intersection_scenarios()
    assert len(scenes) == 54 and {s.type for s in scenes} == set(INTERSECTION_TYPES)
    assert all(s.duration == 20.0 for s in scenes)
    assert all(any(s.roadmap.lanes[i].is_connector for i in s.route) for s in scenes)  # each crosses the junction


@needs_files
def test_goal_reached_is_reported_for_commonroad_goals_only() -> None:
    from dataclasses import replace

    from stplug.sim import make_scenario
    from stplug.sim.commonroad import Goal

    (scenario,) = load_commonroad(FOLDER / "USA_US101-3_3_T-1.xml")
    log = generate_log(scenario)
    (rollout,) = run_closed_loop([log], LogReplayPlanner([log]), reactive=False)
    reached = score_rollout(rollout).metrics["goal_reached"]
    on_goal = any(
        set(scenario.goal.lanelets) & set(lanes)
        for lanes in scenario.roadmap.lanes_containing(rollout.ego.centre[-2:], margin=0.5)
    )
    assert reached == float(on_goal)
    elsewhere = replace(scenario, goal=Goal(tuple(scenario.route[:1]), None, (0.0, 0.0)))  # the start lanelet at t=0
    (at_start,) = run_closed_loop([replace(log, scenario=elsewhere)], LogReplayPlanner([log]), reactive=False)
    assert score_rollout(at_start).metrics["goal_reached"] == 1.0
    generated = generate_log(make_scenario("changing_lane", 0, duration=1.0))
    (plain,) = run_closed_loop([generated], LogReplayPlanner([generated]), reactive=False)
    assert "goal_reached" not in score_rollout(plain).metrics  # no CommonRoad goal: the metric does not apply


@needs_files
def test_points_given_in_3d_are_read_in_the_plane(tmp_path: Path) -> None:
    """commonroad-io's reader fails on points with a z coordinate; the planar world drops it and reads the rest."""
    import re

    source = FOLDER / "FRA_Anglet-1_1_T-1.xml"
    lifted = tmp_path / source.name
    lifted.write_text(re.sub(r"(<y>[^<]*</y>)", r"\1<z>0.5</z>", source.read_text()))
    assert "<z>" in lifted.read_text()
    (flat,), (read,) = load_commonroad(source), load_commonroad(lifted)
    assert np.array_equal(read.recorded.states.array, flat.recorded.states.array)
    assert sorted(read.roadmap.lanes) == sorted(flat.roadmap.lanes)
    lanes = flat.roadmap.lanes
    assert all(np.array_equal(read.roadmap.lanes[k].centerline.points, lanes[k].centerline.points) for k in lanes)

"""Pictures of scenarios: a PNG of one frame, an animated GIF of rollouts side by side.

Needs matplotlib (``pip install "stplug[plot]"``). Drawn: lanes (boundaries and
centrelines), crosswalks, the route (shaded), other agents (vehicles blue,
pedestrians orange, static objects grey), the ego (red) and its current plan.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..conventions import DT
from .agents import PARKED, PEDESTRIAN, STATIC
from .ego import EgoState, plan_to_world
from .geometry import box_corners
from .metrics.nuplan import ego_boxes
from .roadmap import RoadMap
from .world import Rollout

VIEW_RADIUS = 45.0  # m around the ego
AGENT_COLOURS = {0: "#3b6fb6", PEDESTRIAN: "#e08a1e", STATIC: "#8a8a8a", PARKED: "#6d7f99"}
EGO_COLOUR = "#d62728"
FRAME_INTERVAL_MS = 100  # 10 Hz
FIGURE_INCHES = 5.0


def _pyplot():  # type: ignore[no-untyped-def]
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError as err:  # pragma: no cover - depends on the install
        raise ImportError('rendering needs matplotlib: pip install "stplug[plot]"') from err
    return plt


def draw_map(ax, roadmap: RoadMap, route: Sequence[int]) -> None:  # type: ignore[no-untyped-def]
    for lane in roadmap.lanes.values():
        left, right = lane.boundaries()
        if lane.id in route:
            ax.fill(
                np.concatenate([left[:, 0], right[::-1, 0]]),
                np.concatenate([left[:, 1], right[::-1, 1]]),
                color="#2ca02c",
                alpha=0.12,
                linewidth=0,
            )
        for edge in (left, right):
            ax.plot(edge[:, 0], edge[:, 1], color="#bbbbbb", linewidth=0.6)
        ax.plot(
            lane.centerline.points[:, 0], lane.centerline.points[:, 1], color="#dddddd", linewidth=0.5, linestyle="--"
        )
    for walk in roadmap.crosswalks:
        ax.fill(walk.polygon[:, 0], walk.polygon[:, 1], color="#cccccc", alpha=0.5, hatch="//", linewidth=0)


def draw_frame(ax, rollout: Rollout, frame: int, title: str = "") -> None:  # type: ignore[no-untyped-def]
    """One frame of a rollout on a matplotlib axis."""
    log = rollout.log
    draw_map(ax, log.scenario.roadmap, log.scenario.route)
    agents = rollout.agents[frame]
    boxes = box_corners(agents.x, agents.y, agents.heading, log.size[:, 0], log.size[:, 1])
    for k in np.flatnonzero(agents.valid):
        ax.fill(boxes[k, :, 0], boxes[k, :, 1], color=AGENT_COLOURS.get(int(log.kind[k]), "#3b6fb6"), alpha=0.9)
    centre, corners = ego_boxes(rollout.ego[frame : frame + 1])
    ax.fill(corners[0, :, 0], corners[0, :, 1], color=EGO_COLOUR)
    if frame < len(rollout.plans):
        plan = plan_to_world(rollout.plans[frame], EgoState.from_states(rollout.ego[frame]))
        ax.plot(plan[:, 0], plan[:, 1], color=EGO_COLOUR, linewidth=1.5, alpha=0.8)
    ax.set_xlim(centre[0, 0] - VIEW_RADIUS, centre[0, 0] + VIEW_RADIUS)
    ax.set_ylim(centre[0, 1] - VIEW_RADIUS, centre[0, 1] + VIEW_RADIUS)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    ax.set_title(f"{title} t={frame * DT:.1f} s", fontsize=9)


def render_png(rollout: Rollout, frame: int, path: str | os.PathLike[str], title: str = "") -> Path:
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(FIGURE_INCHES, FIGURE_INCHES))
    draw_frame(ax, rollout, frame, title or rollout.scenario.name)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.png")
    fig.savefig(tmp, dpi=100, bbox_inches="tight")
    plt.close(fig)
    os.replace(tmp, path)
    return path


def render_gif(
    rollouts: Sequence[Rollout], titles: Sequence[str], path: str | os.PathLike[str], stride: int = 2
) -> Path:
    """An animated GIF of rollouts of the same scenario side by side (every ``stride``-th frame)."""
    plt = _pyplot()
    from matplotlib.animation import FuncAnimation, PillowWriter

    fig, axes = plt.subplots(1, len(rollouts), figsize=(FIGURE_INCHES * len(rollouts), FIGURE_INCHES))
    axes = np.atleast_1d(axes)
    frames = list(range(0, min(len(r.ego) for r in rollouts), stride))

    def update(frame: int) -> list:
        for ax, rollout, title in zip(axes, rollouts, titles):
            ax.clear()
            draw_frame(ax, rollout, frame, title)
        return list(axes)

    animation = FuncAnimation(fig, update, frames=frames, interval=FRAME_INTERVAL_MS * stride)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp.gif")
    animation.save(tmp, writer=PillowWriter(fps=max(1, 10 // stride)))
    plt.close(fig)
    os.replace(tmp, path)
    return path


__all__ = ["draw_frame", "draw_map", "render_gif", "render_png"]

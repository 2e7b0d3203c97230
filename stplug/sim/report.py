"""Closed-loop evaluation tables like the paper's (Score, Collisions, Drivable, Progress, Comfort, Speed, Direction).

    results = evaluate({"expert": ExpertPlanner()}, logs)
    print(markdown_table(results))            # one row per planner and mode
    print(markdown_table(results, by_type=True))
    write_csv(results, "report/closed_loop.csv")
"""

from __future__ import annotations

import csv
import io
import os
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from ..conventions import COMFORT_TERMS
from .metrics import score_rollout
from .metrics.nuplan import COMFORT_BOUND_PREFIX
from .observation import Planner
from .world import Log, run_closed_loop

COLUMNS = {  # table column -> metric (x100)
    "Score": "score",
    "Collisions": "no_at_fault_collisions",
    "Drivable": "drivable_area_compliance",
    "Progress": "ego_progress_along_expert_route",
    "Comfort": "ego_is_comfortable",
    "Speed": "speed_limit_compliance",
    "Direction": "driving_direction_compliance",
    "TTC": "time_to_collision_within_bound",
}
COMMONROAD_COLUMNS = ("DIST", "JERK", "FCT", "SCT")


@dataclass(frozen=True)
class Row:
    planner: str
    reactive: bool
    scenario: str
    scenario_type: str
    metrics: Mapping[str, float]
    error: str | None


def evaluate(planners: Mapping[str, Planner | Callable[[], Planner]], logs: Sequence[Log],
             modes: Sequence[bool] = (False, True), duration: float | None = None, progress: bool = True,
             protocol: str = "nuplan") -> list[Row]:
    """Every planner on every log, non-reactive and reactive; a planner factory gives a fresh one per mode.

    With ``progress`` a bar per planner and mode is shown on stderr; ``protocol`` as run_closed_loop's."""
    rows = []
    for name, planner in planners.items():
        for reactive in modes:
            instance = planner if hasattr(planner, "plan") and not isinstance(planner, type) else planner()
            label = f"{name} {'R' if reactive else 'NR'}" if progress else None
            for rollout in run_closed_loop(logs, instance, reactive, duration, label,  # type: ignore[arg-type]
                                           protocol=protocol):
                result = score_rollout(rollout)
                metrics = dict(result.metrics, planning_failures=float(rollout.planning_failures))
                rows.append(Row(name, reactive, rollout.scenario.name, rollout.scenario.type, metrics, rollout.error))
    return rows


def grouped(rows: Sequence[Row], by_type: bool = False) -> dict[tuple[str, ...], list[Row]]:
    """Rows per (planner, mode "R"/"NR"[, scenario type]), in first-seen order."""
    groups: dict[tuple[str, ...], list[Row]] = {}
    for row in rows:
        key = (row.planner, "R" if row.reactive else "NR") + ((row.scenario_type,) if by_type else ())
        groups.setdefault(key, []).append(row)
    return groups


def summarise(rows: Sequence[Row], by_type: bool = False) -> list[dict[str, object]]:
    """Mean metrics per (planner, mode[, scenario type]); nuPlan's columns x100."""
    out = []
    for key, members in grouped(rows, by_type).items():
        entry: dict[str, object] = {"planner": key[0], "mode": key[1]}
        if by_type:
            entry["type"] = key[2]
        entry["n"] = len(members)
        for column, metric in COLUMNS.items():
            entry[column] = 100 * float(np.mean([m.metrics[metric] for m in members]))
        for column in COMMONROAD_COLUMNS:
            entry[column] = float(np.mean([m.metrics[column] for m in members]))
        entry["errors"] = sum(m.error is not None for m in members)
        out.append(entry)
    return out


def markdown_table(rows: Sequence[Row], by_type: bool = False) -> str:
    entries = summarise(rows, by_type)
    if not entries:
        return "(no results)"
    head = list(entries[0])
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for e in entries:
        lines.append("| " + " | ".join(f"{v:.2f}" if isinstance(v, float) else str(v) for v in e.values()) + " |")
    return "\n".join(lines)


def comfort_table(rows: Sequence[Row]) -> str:
    """Per planner and mode, the share of scenarios (x100) that keep each of nuPlan's seven comfort bounds:
    which bound a planner's uncomfortable drives break (ego_is_comfortable needs all seven)."""
    groups = grouped(rows)
    if not groups:
        return "(no results)"
    head = ["planner", "mode", "n", "comfortable", *COMFORT_TERMS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for (planner, mode), members in groups.items():
        cells = [planner, mode, str(len(members)),
                 f"{100 * np.mean([m.metrics['ego_is_comfortable'] for m in members]):.2f}",
                 *(f"{100 * np.mean([m.metrics[COMFORT_BOUND_PREFIX + t] for m in members]):.2f}" for t in COMFORT_TERMS)]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _goal_share(values: Sequence[float]) -> str:
    """'k / n' over the scenarios that have a goal; '-' when none has."""
    known = [v for v in values if not np.isnan(v)]
    return f"{int(sum(known))} / {len(known)}" if known else "-"


def commonroad_table(rows: Sequence[Row], by_type: bool = False) -> str:
    """The CommonRoad protocol's table, as LHPF reports it: mean DIST (m) and JERK, FCT and SCT counted over
    all scenarios, and the planning failures braked through."""
    groups = grouped(rows, by_type)
    if not groups:
        return "(no results)"
    head = ["planner", "mode"] + (["type"] if by_type else []) + ["n", "DIST", "JERK", "FCT", "SCT", "failures",
                                                                  "goal reached"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for key, members in groups.items():
        cells = [*key, str(len(members)), f"{np.mean([m.metrics['DIST'] for m in members]):.2f}",
                 f"{np.mean([m.metrics['JERK'] for m in members]):.2f}",
                 str(int(sum(m.metrics["FCT"] for m in members))), str(int(sum(m.metrics["SCT"] for m in members))),
                 str(int(sum(m.metrics.get("planning_failures", 0.0) for m in members))),
                 _goal_share([m.metrics.get("goal_reached", float("nan")) for m in members])]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def write_csv(rows: Sequence[Row], path: str | os.PathLike[str]) -> None:
    """Per-scenario rows with every metric, written atomically."""
    from ..utils import write_file_atomic

    metric_names = sorted({k for r in rows for k in r.metrics})
    buffer = io.StringIO()
    writer = csv.writer(buffer)
    writer.writerow(["planner", "mode", "scenario", "type", *metric_names, "error"])
    for r in rows:
        writer.writerow([r.planner, "R" if r.reactive else "NR", r.scenario, r.scenario_type,
                         *(f"{r.metrics.get(k, float('nan')):.6g}" for k in metric_names), r.error or ""])
    write_file_atomic(path, buffer.getvalue().encode())

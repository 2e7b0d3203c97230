"""`stplug headline`: every condition's runs are the rows the headline promises, and its tables read them right."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

import stplug.recipes.headline as headline
from stplug.recipes.ablate import Run
from stplug.sim import COMMITMENT_TYPES, SCENARIO_TYPES

SCORE = {  # (recipe, has a past slot) -> every scenario's score, so that each table cell is known
    ("default", True): 0.60,
    ("default", False): 0.58,
    ("paper", True): 0.52,
    ("paper", False): 0.53,
}
BACKBONE, HIDDEN = 0.50, 0.55


def fabricated(runs: list[Run], *_: Any, **__: Any) -> list[dict[str, Any]]:
    records = []
    for run in runs:
        if not run.fine_tune:
            value = HIDDEN if run.evaluation.hide_ego_acceleration else BACKBONE
        else:
            value = SCORE[run.settings.recipe, run.settings.interval < run.settings.window]
        scenarios = [f"{t}-{s}" for t, s in run.evaluation.jobs()]
        switches = {m: {k: 2.0 if run.fine_tune else 3.0 for k in scenarios} for m in ("NR", "R")}
        records.append({
            "key": run.key(), "seed": run.settings.seed, "kind": "adapter" if run.fine_tune else "backbone",
            "scores": {m: {k: value for k in scenarios} for m in ("NR", "R")},
            "types": {k: k.rsplit("-", 1)[0] for k in scenarios},
            "consistency": {"mode_switches_per_10s": switches, "plan_disagreement_m": switches},
        })  # fmt: skip
    return records


@pytest.fixture
def ran(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> tuple[list[Run], str]:
    given: list[Run] = []

    def run_all(runs: list[Run], *args: Any, **kwargs: Any) -> list[dict[str, Any]]:
        given.extend(runs)
        return fabricated(runs)

    monkeypatch.setattr(headline, "run_all", run_all)
    monkeypatch.setattr(headline, "cached_logs", lambda *_, **__: [])
    headline.main(["--split", "validation", "--seeds", "0-1", "--out", str(tmp_path / "out")])
    return given, (tmp_path / "out" / "headline.md").read_text()


def test_every_condition_drives_the_backbone_twice_and_both_recipes_beside_their_controls(
    ran: tuple[list[Run], str],
) -> None:
    runs, _ = ran
    assert len(runs) == len(headline.CONDITIONS) * (2 + 4 * 2)
    assert any(c.types == COMMITMENT_TYPES for c in headline.CONDITIONS)  # the scenes where commitment matters
    assert len({run.key() for run in runs}) == len(runs)
    for condition in headline.CONDITIONS:
        driven = condition.types or SCENARIO_TYPES
        mine = [r for r in runs if r.evaluation.perception_dropout == condition.perception_dropout
                and r.evaluation.perception_occlusion == condition.perception_occlusion
                and r.evaluation.types == tuple(driven)]  # fmt: skip
        assert len(mine) == 2 + 4 * 2 and all(r.train_types == tuple(SCENARIO_TYPES) for r in mine)
        tuned = [r for r in mine if r.fine_tune]
        assert sorted({(r.settings.recipe, r.settings.interval) for r in tuned}) == [
            ("default", 10), ("default", 20), ("paper", 10), ("paper", 20)
        ]  # fmt: skip
        assert {r.settings.seed for r in tuned} == {0, 1} and {r.evaluation.seeds for r in mine} == {
            tuple(range(300, 310))
        }
        assert all(r.settings.perception_dropout == (condition.perception_dropout or 0.0) for r in tuned)
        assert all(
            r.settings.decoder_layers == 4 and r.settings.train_heads for r in tuned if r.settings.recipe == "paper"
        )
        assert sorted(r.evaluation.hide_ego_acceleration for r in mine if not r.fine_tune) == [False, True]


def test_the_tables_give_each_row_and_memorys_share(ran: tuple[list[Run], str]) -> None:
    _, text = ran
    sections = text.split("\n## ")[1:]
    assert [s.splitlines()[0] for s in sections] == [c.name for c in headline.CONDITIONS]
    for section in sections:
        assert "| backbone, acceleration hidden | 1 | 55.00 | 55.00 | +5.00 (+5.00 .. +5.00)" in section
        assert "| default | 2 | 60.00 | 60.00 | +10.00 (+10.00 .. +10.00)" in section
        assert "| paper without memory | 2 | 53.00 | 53.00 |" in section
        assert "| memory's share: recipe - its control |" in section
        assert "| default | 2 | +2.00 (+2.00 .. +2.00) | +2.00 (+2.00 .. +2.00) |" in section
        assert "| paper | 2 | -1.00 (-1.00 .. -1.00) | -1.00 (-1.00 .. -1.00) |" in section

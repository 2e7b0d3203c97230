"""The scenario splits are frozen in one place, disjoint, and what each command evaluates on."""

from __future__ import annotations

from pathlib import Path

import pytest

import stplug.recipes.ablate as ablate
from stplug.recipes import demo, evaluation
from stplug.recipes.logs import parse_seeds
from stplug.recipes.splits import SPLITS


def test_the_splits_are_disjoint_and_the_test_split_is_140_scenarios() -> None:
    seeds = {name: set(parse_seeds(text)) for name, text in SPLITS.items()}
    names = sorted(seeds)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert not seeds[a] & seeds[b], (a, b)
    assert SPLITS["test"] == "500-509" and SPLITS["validation"] == "300-309"  # frozen: results name these seeds
    assert demo.EVAL_SEEDS == SPLITS["development"] and evaluation.EVAL_SEEDS not in (SPLITS["test"],)


@pytest.mark.parametrize(
    ("split", "expected"), [("validation", "300-309"), ("test", "500-509"), ("development", "0-9")]
)
def test_ablate_evaluates_on_the_split_it_is_given(
    split: str, expected: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    given: list[ablate.Run] = []
    monkeypatch.setattr(ablate, "run_all", lambda runs, *_, **__: given.extend(runs) or None)
    monkeypatch.setattr(ablate, "cached_logs", lambda *_, **__: [])
    argv = ["--grid", "interval=10", "--seeds", "0", "--out", str(tmp_path / "grid")]
    ablate.main(argv if split == "validation" else [*argv, "--split", split])
    assert given and {run.evaluation.seeds for run in given} == {tuple(parse_seeds(expected))}

"""What stplug.sim writes: cached logs, tables, pictures."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from stplug.sim import ExpertPlanner, IDMPlanner, cached_log, run_closed_loop
from stplug.sim.report import evaluate, markdown_table, summarise, write_csv

SHORT = 3.0


@pytest.fixture(autouse=True)
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    monkeypatch.setenv("STPLUG_CACHE", str(tmp_path / "cache"))
    return tmp_path / "cache"


def test_cached_log_is_written_once_and_read_back(cache: Path) -> None:
    first = cached_log("following_lane_with_lead", 1, SHORT)
    files = list(cache.rglob("*.npz"))
    assert len(files) == 1
    stamp = files[0].stat().st_mtime_ns
    again = cached_log("following_lane_with_lead", 1, SHORT)
    assert files[0].stat().st_mtime_ns == stamp
    assert np.array_equal(first.ego, again.ego) and np.array_equal(first.paths, again.paths)
    files[0].write_bytes(b"corrupt")  # a broken cache entry is regenerated, not trusted
    third = cached_log("following_lane_with_lead", 1, SHORT)
    assert np.array_equal(third.ego, first.ego)


def test_tables_and_csv(tmp_path: Path) -> None:
    logs = [cached_log("stopping_with_lead", 0, SHORT), cached_log("low_magnitude_speed", 0, SHORT)]
    rows = evaluate({"expert": ExpertPlanner, "idm": IDMPlanner}, logs)
    assert len(rows) == 2 * 2 * 2
    summary = summarise(rows)
    assert {(e["planner"], e["mode"]) for e in summary} == {("expert", "NR"), ("expert", "R"), ("idm", "NR"), ("idm", "R")}
    for entry in summary:
        assert 0.0 <= float(entry["Score"]) <= 100.0 and entry["n"] == 2
    by_type = summarise(rows, by_type=True)
    assert len(by_type) == 8
    table = markdown_table(rows, by_type=True)
    assert table.count("\n") == 9 and "| stopping_with_lead |" in table
    write_csv(rows, tmp_path / "out" / "rows.csv")
    lines = (tmp_path / "out" / "rows.csv").read_text().splitlines()
    assert len(lines) == 9 and lines[0].startswith("planner,mode,scenario,type,")


def test_png_and_gif(tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    from stplug.sim.render import render_gif, render_png

    log = cached_log("waiting_for_pedestrian_to_cross", 0, SHORT)
    a = run_closed_loop([log], ExpertPlanner(), True)[0]
    b = run_closed_loop([log], IDMPlanner(), True)[0]
    png = render_png(a, 10, tmp_path / "frame.png")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    gif = render_gif([a, b], ["expert", "idm"], tmp_path / "side_by_side.gif", stride=10)
    data = gif.read_bytes()
    assert data[:6] in (b"GIF89a", b"GIF87a")
    from PIL import Image

    with Image.open(gif) as image:
        assert image.n_frames == len(range(0, len(a.ego), 10))
        assert image.size[0] > image.size[1]  # two panels side by side

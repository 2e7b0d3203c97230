"""What stplug.sim writes: cached logs, tables, pictures."""

from __future__ import annotations

import warnings
from pathlib import Path

import numpy as np
import pytest

from stplug.sim import ExpertPlanner, IDMPlanner, cached_log, run_closed_loop
from stplug.sim.report import evaluate, markdown_table, summarise, write_csv
from stplug.sim.world import LogCacheWarning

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
    with pytest.warns(LogCacheWarning, match=str(files[0])):
        third = cached_log("following_lane_with_lead", 1, SHORT)
    assert np.array_equal(third.ego, first.ego)


@pytest.mark.parametrize("keep", [50_000, 2_000, 100])
def test_a_truncated_cached_log_is_reported_with_its_path_and_rewritten(cache: Path, keep: int) -> None:
    good = cached_log("changing_lane", 0, SHORT)
    (path,) = cache.rglob("*.npz")
    whole = path.read_bytes()
    assert len(whole) > keep
    path.write_bytes(whole[:keep])  # as `head -c KEEP good.npz > path` does
    with pytest.warns(LogCacheWarning, match=f"{path}.*regenerating"):
        again = cached_log("changing_lane", 0, SHORT)
    assert np.array_equal(again.ego, good.ego) and np.array_equal(again.agents, good.agents)
    assert path.read_bytes() == whole  # rewritten whole; the next read trusts it silently
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        cached_log("changing_lane", 0, SHORT)


def test_a_flipped_byte_in_a_cached_log_is_caught_by_its_checksum(cache: Path) -> None:
    good = cached_log("changing_lane", 0, SHORT)
    (path,) = cache.rglob("*.npz")
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the stored arrays, not the zip directory
    path.write_bytes(bytes(data))
    with pytest.warns(LogCacheWarning, match="unreadable"):
        again = cached_log("changing_lane", 0, SHORT)
    assert np.array_equal(again.ego, good.ego)


def test_a_cached_log_of_another_scenario_under_this_name_is_caught(cache: Path) -> None:
    cached_log("changing_lane", 0, SHORT)
    other = cached_log("changing_lane", 1, SHORT)
    first, second = sorted(cache.rglob("*.npz"))
    assert first.name.endswith("-0-3s.npz")
    first.write_bytes(second.read_bytes())  # seed 1's log under seed 0's name
    with pytest.warns(LogCacheWarning, match="'seed': 1"):
        log = cached_log("changing_lane", 0, SHORT)
    assert log.scenario.seed == 0 and not np.array_equal(log.ego, other.ego)


@pytest.mark.parametrize(
    ("seed", "duration", "message"),
    [
        (-3, SHORT, "seed is a non-negative integer, got -3"),
        (0, 0.0, "duration is a positive number of seconds, got 0.0"),
        (0, -5.0, "duration is a positive number of seconds, got -5.0"),
    ],
)
def test_cached_log_rejects_bad_seeds_and_durations(cache: Path, seed: int, duration: float, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        cached_log("changing_lane", seed, duration)
    assert not list(cache.rglob("*.npz"))


def test_tables_and_csv(tmp_path: Path) -> None:
    logs = [cached_log("stopping_with_lead", 0, SHORT), cached_log("low_magnitude_speed", 0, SHORT)]
    rows = evaluate({"expert": ExpertPlanner, "idm": IDMPlanner}, logs)
    assert len(rows) == 2 * 2 * 2
    summary = summarise(rows)
    assert {(e["planner"], e["mode"]) for e in summary} == {
        ("expert", "NR"),
        ("expert", "R"),
        ("idm", "NR"),
        ("idm", "R"),
    }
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

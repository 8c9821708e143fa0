"""``bench navigation`` end to end on one tiny procedure and its external-surface twin: real rendering,
real perception, every row scored, the JSON in the shape other tools read."""

from __future__ import annotations

import json

import numpy as np
import pytest

from evaluation import bench_navigation
from shared.airway_map import AirwayMap
from sim.tree import generate_tree
from tests.helpers import run_cli


@pytest.mark.timeout(120)
def test_every_row_is_scored_in_the_map_frame(tmp_path, monkeypatch):
    monkeypatch.setenv("BRONCHOVO_CACHE", str(tmp_path / "cache"))
    out = tmp_path / "nav.json"
    # A 3-generation tree (7 branches) meshes in a second; 2 s at 96 px keeps the perception short.
    done = run_cli(
        "bench", "navigation", "--seeds", "300", "--durations", "2", "--width", "96", "--generations", "3",
        "--filter-seeds", "2", "--json", str(out),
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    result = json.loads(out.read_text())
    assert set(result["mean"]) == {"vo", "observer", "map", "map_unknown_roll"}
    for row in result["mean"].values():
        for key in ("ate_mm", "within_5mm", "within_10mm", "branch_top1", "fps"):
            assert key in row
        for key in ("within_5mm", "within_10mm", "branch_top1"):
            assert 0.0 <= row[key] <= 1.0
        misses = row["branch_early"] + row["branch_late"] + row["branch_off_path"]
        assert misses == pytest.approx(1.0 - row["branch_top1"])
        assert row["ate_mm"] >= 0.0 and row["fps"] > 0.0
    assert [s["external"] for s in result["per_sequence"]] == [False, True]
    assert all(s["frames"] == 20 for s in result["per_sequence"])
    # On a 2 s straight run in the trachea the map-aided estimate stays close.
    assert result["mean"]["map"]["ate_mm"] < 5.0
    assert "| **mean** | **map** |" in done.stdout
    # Each map row ran with two filter seeds and reports their mean.
    for procedure in result["per_sequence"]:
        for row in ("map", "map_unknown_roll"):
            runs = procedure["rows"][row]["ate_mm_runs"]
            assert len(runs) == 2
            assert procedure["rows"][row]["ate_mm"] == pytest.approx(sum(runs) / 2)
    assert result["filter_seeds"] == 2


def test_a_wrong_branch_is_told_early_late_or_off_the_path():
    """Top-1 misses split by kind: past a carina too soon, still before it, or another way."""
    airway = AirwayMap.from_tree(generate_tree(7))
    trachea = airway[airway.root]
    right, left = trachea.children
    below_right = airway[right].children[0]
    truth = np.array([right, right, right, right, right, airway.root, right, right])
    tops = [[right], [below_right], [below_right], [airway.root], [left], [airway.root], [], [right]]
    misses = bench_navigation.top1_misses(airway, tops, truth)
    assert misses == pytest.approx({"branch_early": 2 / 8, "branch_late": 1 / 8, "branch_off_path": 2 / 8})


def test_each_blackout_lasts_its_seconds_where_it_is_centred_and_stays_in_the_run():
    from evaluation.bench_navigation import BLACKOUT_S, FPS, blackout_mask

    n, k = 600, int(round(BLACKOUT_S * FPS))
    for at in (0.25, 0.5, 0.75):
        mask = blackout_mask(n, at=at)
        on = np.flatnonzero(mask)
        assert mask.sum() == k and on[-1] - on[0] == k - 1  # one run of frames
        assert abs(on.mean() - at * n) <= 1.0
    assert blackout_mask(n, at=1.0)[-1] and blackout_mask(n, at=1.0).sum() == k
    assert blackout_mask(n, at=0.0)[0] and blackout_mask(n, at=0.0).sum() == k


def test_seed_ranges_parse_as_the_cli_gives_them():
    assert bench_navigation.parse_seeds("3-5") == [3, 4, 5]
    assert bench_navigation.parse_seeds("7,9") == [7, 9]
    assert bench_navigation.parse_seeds("300") == [300]


def test_the_recording_cache_key_follows_the_weights_not_the_model_cards(tmp_path, monkeypatch):
    monkeypatch.setenv("BRONCHOVO_MODELS", str(tmp_path))
    (tmp_path / "depth_unet.pt").write_bytes(b"weights")
    (tmp_path / "README.md").write_text("a model card")
    key = bench_navigation._cache_key(300, 60.0, False, 256, 7)
    (tmp_path / "README.md").write_text("a model card, reworded")
    (tmp_path / "depth_unet.json").write_text("{}")
    assert bench_navigation._cache_key(300, 60.0, False, 256, 7) == key
    (tmp_path / "depth_unet.pt").write_bytes(b"other weights")
    assert bench_navigation._cache_key(300, 60.0, False, 256, 7) != key


def test_the_recording_cache_key_follows_the_perception_code_not_its_docstrings(tmp_path, monkeypatch):
    monkeypatch.setenv("BRONCHOVO_MODELS", str(tmp_path))
    code = tmp_path / "stage.py"
    code.write_text('def f(x):\n    """Doubles."""\n    return 2 * x\n')
    monkeypatch.setattr(bench_navigation, "_perception_files", lambda: [code])
    key = bench_navigation._cache_key(300, 60.0, False, 256, 7)
    code.write_text('def f(x):\n    """Twice x, the documentation reworded."""\n    return 2 * x  # why\n')
    assert bench_navigation._cache_key(300, 60.0, False, 256, 7) == key
    code.write_text('def f(x):\n    """Doubles."""\n    return 3 * x\n')
    assert bench_navigation._cache_key(300, 60.0, False, 256, 7) != key

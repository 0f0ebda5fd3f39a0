"""`fuseloc demo`: the whole chain on the smallest rendered city (tiny, 256 SIFT keypoints), its
outputs (the table with its precision column, the query map, Figure 2, the 3D view), and which
query the Figure-2 picture shows."""
from __future__ import annotations

import json

import numpy as np
import pycolmap

from fuseloc.jobs.demo import figure_query, format_demo_table, run_demo
from fuseloc.pipeline.evaluation import evaluate
from fuseloc.pipeline.query_outcomes import RIGHT, query_outcomes
from fuseloc.storage.poses import read_poses
from fuseloc.storage.records import read_records


def _pose(x: float) -> pycolmap.Rigid3d:
    return pycolmap.Rigid3d(pycolmap.Rotation3d(np.array([0.0, 0.0, 0.0, 1.0])), np.array([x, 0.0, 0.0]))


def test_demo_writes_the_table_the_map_and_figure_2(tmp_path):
    presets = ("vanilla", "fuseloc-heavy")
    comparison = run_demo(tmp_path, scene="tiny", presets=presets, feature_overrides={"max_keypoints": 256})
    lines = comparison.read_text().splitlines()
    assert lines[0].startswith("scene tiny seed 0") and lines[0].endswith("8 queries")
    heads = lines[1].split("  ")
    assert "precision" in [h.strip() for h in heads if h.strip()]
    assert [line.split("  ")[0].strip() for line in lines[3:5]] == ["local-only", "FuseLoc heavy"]

    # the precision column holds what the evaluation says: right poses over returned poses
    summary = json.loads((tmp_path / "fuseloc-heavy" / "summary.json").read_text())
    start = lines[1].index("precision")
    cell = lines[4][start:start + len("precision")].strip()
    assert cell == ("n/a" if summary["precision"] is None else f"{100 * summary['precision']:.1f}")
    assert "cm" not in "\n".join(lines[:5])  # medians in metres

    for name in ("query_map.png", "error_cdf.png", "view_3d.html"):
        assert (tmp_path / name).stat().st_size > 10_000, name
    gt = read_poses(tmp_path / "scene" / "queries_gt.txt")
    outcomes = {p: query_outcomes(gt, records=read_records(tmp_path / p / json.loads(
        (tmp_path / p / "summary.json").read_text())["records"])) for p in presets}
    chosen = figure_query(outcomes, "vanilla")
    drawn = sorted(p.name for p in tmp_path.glob("matches-*.png"))
    if chosen is None:  # no day query on which the two differ: no picture
        assert drawn == []
    else:
        assert "/day/" in chosen[0] and drawn == sorted({"matches-vanilla.png", f"matches-{chosen[1]}.png"})


def test_figure_query_prefers_a_day_query_local_only_gets_wrong():
    names = ["query/day/q0000.png", "query/day/q0001.png", "query/night/q0000.png", "query/day/q0002.png"]
    gt = {n: _pose(0.0) for n in names}
    local_only = query_outcomes(gt, {names[0]: _pose(0.1), names[1]: None, names[2]: _pose(60.0), names[3]: _pose(40.0)})
    fuseloc = query_outcomes(gt, {names[0]: _pose(0.1), names[1]: _pose(0.5), names[2]: _pose(0.1), names[3]: _pose(0.2)})
    # night q0000 differs too, but the picture is of a day query; q0002 (wrong -> right) beats
    # q0001 (no pose -> right)
    assert figure_query({"vanilla": local_only, "fuseloc-heavy": fuseloc}, "vanilla") == (names[3], "fuseloc-heavy")
    assert figure_query({"vanilla": local_only, "fuseloc-heavy": local_only}, "vanilla") is None
    assert fuseloc.kinds[3] == RIGHT


def test_demo_table_prints_metres_degrees_and_precision():
    names = [f"query/day/q{i:04d}.png" for i in range(4)]
    gt = {n: _pose(0.0) for n in names}
    e = evaluate({names[0]: _pose(0.1), names[1]: _pose(0.1), names[2]: _pose(30.0), names[3]: None}, gt)
    table = format_demo_table({"local-only": e}).splitlines()
    row = dict(zip([h.strip() for h in table[0].split("  ") if h.strip()],
                   [c.strip() for c in table[2].split("  ") if c.strip()]))
    assert row["precision"] == "66.7" and row["returned"] == "3/4" and row["wrong"] == "1"
    assert row["recall 0.25m/2°"] == "50.0" and row["median error (returned)"] == "0.10 m / 0.0°"

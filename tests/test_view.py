"""The interactive 3D view (pipeline/view_3d.py) and the commands that write it (`fuseloc view`,
`fuseloc evaluate --3d`), on fountain-P11's real cameras with one query of each outcome (right,
wrong far outside the scene, wrong by rotation, refused by verification, no pose;
test_viz.outcome_fixture). The HTML is read back as a browser would get it: the figure passed to
`Plotly.newPlot`, its arrays decoded from plotly's base64 typed arrays."""
from __future__ import annotations

import base64
import json
import re
import sys

import numpy as np
import pytest
from test_viz import outcome_fixture

from fuseloc.core.errors import FuseLocError
from fuseloc.jobs.cli import build_parser, iter_parsers, main
from fuseloc.pipeline.query_outcomes import query_outcomes
from fuseloc.pipeline.view_3d import MAX_VIEW_POINTS, ROLES, write_view_3d
from fuseloc.storage.colmap import write_model
from fuseloc.storage.poses import write_poses
from fuseloc.storage.records import write_records
from fuseloc.storage.strecha import scene_cameras

FRUSTUM_VERTICES = 12  # two strokes over a frustum's 8 edges, each ended by a gap


@pytest.fixture(scope="module")
def scene(strecha_root):
    cams = {n: (c.colmap_camera(), c.cam_from_world()) for n, c in scene_cameras(strecha_root / "fountain-P11")}
    return outcome_fixture(cams)


@pytest.fixture(scope="module")
def files(scene, tmp_path_factory):
    """The fixture on disk: model/, results.txt, records.parquet, gt.txt."""
    rec, gt, est, records = scene
    d = tmp_path_factory.mktemp("view")
    return {"model": write_model(rec, d / "model"), "results": write_poses(est, d / "results.txt"),
            "records": write_records(records, d / "records.parquet"), "gt": write_poses(gt, d / "gt.txt")}


def _array(value) -> np.ndarray:
    """A trace array as plotly embeds it: a list, or {"dtype", "bdata"} (base64 typed array)."""
    if isinstance(value, dict) and "bdata" in value:
        return np.frombuffer(base64.b64decode(value["bdata"]), dtype=np.dtype(value["dtype"])).astype(np.float64)
    return np.array([np.nan if v is None else v for v in value], dtype=object if value and
                    isinstance(value[0], str) else np.float64)


def read_view(path) -> tuple[dict[str, dict], dict, str]:
    """({role: trace}, layout, html) of a view written by write_view_3d."""
    html = path.read_text()
    start = html.index("Plotly.newPlot(") + len("Plotly.newPlot(")
    decoder, args, pos = json.JSONDecoder(), [], start
    for _ in range(3):  # the div id, the traces, the layout
        while html[pos] in " \n\t,":
            pos += 1
        value, pos = decoder.raw_decode(html, pos)
        args.append(value)
    _, traces, layout = args
    return {t["meta"]["role"]: t for t in traces}, layout, html


def _xyz(trace) -> np.ndarray:
    return np.stack([_array(trace[k]) for k in "xyz"], axis=1)


def test_view_is_self_contained_and_holds_the_scene(tmp_path, scene):
    rec, gt, est, records = scene
    outcomes = query_outcomes(gt, est, records)
    path = write_view_3d(tmp_path / "view.html", model=rec, outcomes=outcomes, max_points=500)
    traces, layout, html = read_view(path)
    # Offline: plotly's JavaScript is inside, no script is fetched from anywhere.
    assert not re.search(r"<script[^>]*\bsrc\s*=", html, re.IGNORECASE)
    assert "Plotly.newPlot" in html and len(html) > 3_000_000  # plotly.min.js embedded
    assert set(traces) == set(ROLES)

    points = _xyz(traces["points"])
    assert points.shape == (500, 3) and traces["points"]["name"] == f"map points (500 of {rec.num_points3D()})"
    all_points = np.array([p.xyz for p in rec.points3D.values()])
    assert np.abs(points[:, None, :] - all_points[None]).max(axis=2).min(axis=1).max() < 1e-5  # map points, float32
    assert len(traces["points"]["marker"]["color"]) == 500
    assert len(_array(traces["database"]["x"])) == FRUSTUM_VERTICES * rec.num_reg_images()
    assert len(_array(traces["true"]["x"])) == FRUSTUM_VERTICES * len(gt)
    assert len(_array(traces["estimated"]["x"])) == FRUSTUM_VERTICES * len(est)
    # Estimates are where the results put them, named in customdata.
    centres = traces["estimate-centres"]
    names = list(centres["customdata"])
    assert sorted(names) == sorted(est)
    got = _xyz(centres)
    for i, n in enumerate(names):
        want = outcomes.estimated_centres[outcomes.names.index(n)]
        assert np.allclose(got[i], want, rtol=1e-6, atol=1e-3), n
    assert "500 m" not in json.dumps(centres["hovertext"])  # errors written with their decimals
    far = outcomes.names[1]
    assert "wrong" in centres["hovertext"][names.index(far)] and "500.00 m" in centres["hovertext"][names.index(far)]
    assert list(traces["refused"]["customdata"][::FRUSTUM_VERTICES]) == [outcomes.names[3]]
    assert list(traces["no-pose"]["customdata"]) == [outcomes.names[4]]
    assert "verification score 0.10" in traces["refused"]["hovertext"][0]
    # The box is the scene's: the 500 m estimate lies outside it.
    box = np.array([layout["scene"][f"{a}axis"]["range"] for a in "xyz"])
    assert (np.ptp(box, axis=1) < 60).all()
    inside = lambda p: bool(((box[:, 0] <= p) & (p <= box[:, 1])).all())
    assert not inside(outcomes.estimated_centres[1]) and all(inside(c) for c in outcomes.true_centres)
    assert "3 localized / 1 right / 5" in layout["title"]["text"]
    # The subsample is seeded: the same file again.
    again = write_view_3d(tmp_path / "again.html", model=rec, outcomes=outcomes, max_points=500)
    assert np.array_equal(_xyz(read_view(again)[0]["points"]), points)


def test_view_without_ground_truth_or_queries(tmp_path, scene):
    rec, _, est, _ = scene
    traces, _, _ = read_view(write_view_3d(tmp_path / "bare.html", outcomes=query_outcomes(None, est), model=rec))
    assert {"points", "database", "estimated", "estimate-centres"} == set(traces)
    assert traces["estimated"]["name"] == f"estimated query cameras ({len(est)})"
    traces, _, _ = read_view(write_view_3d(tmp_path / "map.html", model=rec))
    assert set(traces) == {"points", "database"}
    assert len(_xyz(traces["points"])) == rec.num_points3D()  # below the default limit: all of them
    with pytest.raises(FuseLocError, match="nothing to draw"):
        write_view_3d(tmp_path / "x.html")


def test_fuseloc_view(tmp_path, files, capsys):
    out = tmp_path / "view.html"
    assert main(["view", str(files["model"]), "--results", str(files["results"]), "--records", str(files["records"]),
                 "--ground-truth", str(files["gt"]), "--max-points", "300", "--label", "fountain",
                 "--out", str(out)]) == 0
    assert capsys.readouterr().out.strip() == str(out)
    traces, layout, _ = read_view(out)
    assert len(_xyz(traces["points"])) == 300 and set(traces) == set(ROLES)
    assert layout["title"]["text"].startswith("fountain — map: 1800 points, 6 database cameras; queries: 3 localized / 1 right / 5")
    view = dict(iter_parsers(build_parser()))[("view",)]
    (max_points,) = [a for a in view._actions if a.dest == "max_points"]
    assert max_points.help.endswith(f"default: {MAX_VIEW_POINTS})")  # the help states the real default
    # The map alone.
    assert main(["view", str(files["model"]), "--out", str(tmp_path / "map.html")]) == 0
    assert set(read_view(tmp_path / "map.html")[0]) == {"points", "database"}


def test_fuseloc_view_bad_input(tmp_path, files, capsys):
    assert main(["view", str(tmp_path / "missing"), "--out", str(tmp_path / "v.html")]) == 2
    assert "COLMAP model: no such folder" in capsys.readouterr().err
    # Results naming an image the ground truth does not know: nothing is written.
    stranger = tmp_path / "stranger.txt"
    stranger.write_text(files["results"].read_text() + "not-a-query.jpg 1 0 0 0 0 0 0\n")
    out = tmp_path / "v.html"
    assert main(["view", str(files["model"]), "--results", str(stranger), "--ground-truth", str(files["gt"]),
                 "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert "fuseloc: error:" in err and "not in the ground truth: 'not-a-query.jpg'" in err and not out.exists()
    assert main(["view", str(files["model"]), "--out", str(tmp_path)]) == 2
    assert "is a folder" in capsys.readouterr().err


def test_missing_plotly_names_the_extra(tmp_path, files, monkeypatch, capsys):
    for module in [m for m in sys.modules if m == "plotly" or m.startswith("plotly.")]:
        monkeypatch.delitem(sys.modules, module)
    monkeypatch.setitem(sys.modules, "plotly", None)  # import plotly -> ModuleNotFoundError
    monkeypatch.setitem(sys.modules, "plotly.graph_objects", None)
    assert main(["view", str(files["model"]), "--out", str(tmp_path / "v.html")]) == 2
    assert "pip install 'fuseloc[viz]'" in capsys.readouterr().err
    assert main(["evaluate", str(files["results"]), str(files["gt"]), "--3d", "--out", str(tmp_path / "e")]) == 2
    assert "pip install 'fuseloc[viz]'" in capsys.readouterr().err and not (tmp_path / "e").exists()


def test_fuseloc_evaluate_3d(tmp_path, files, scene, capsys):
    _, gt, _, _ = scene
    out = tmp_path / "eval"
    assert main(["evaluate", str(files["results"]), str(files["gt"]), "--records", str(files["records"]),
                 "--model", str(files["model"]), "--3d", "--out", str(out)]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["plots"]["view_3d"] == str(out / "view_3d.html")
    assert {"error_cdf", "query_map", "pr_curve"} <= set(summary["plots"])
    assert (out / "query_map.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    traces, layout, _ = read_view(out / "view_3d.html")
    assert set(traces) == set(ROLES) and layout["title"]["text"].startswith("results — map:")
    assert sorted(traces["true"]["customdata"][::FRUSTUM_VERTICES]) == sorted(gt)
    # --no-plots --3d: the view without the PNGs.
    assert main(["evaluate", str(files["results"]), str(files["gt"]), "--no-plots", "--3d",
                 "--out", str(tmp_path / "only3d")]) == 0
    assert sorted(p.name for p in (tmp_path / "only3d").iterdir()) == ["summary.json", "view_3d.html"]
    assert "query_map" not in json.loads((tmp_path / "only3d" / "summary.json").read_text())["plots"]

"""Evaluation harness: pose errors on constructed poses, recall/medians with failures, the JSON
summary, Parquet records, and `fuseloc evaluate` end to end on Strecha ground-truth poses."""
from __future__ import annotations

import json
import math
from dataclasses import replace

import numpy as np
import pycolmap
import pytest
from scipy.spatial.transform import Rotation

from fuseloc.core.errors import FormatError, FuseLocError
from fuseloc.core.geometry import camera_center, pose_error, rigid
from fuseloc.core.results import LocalizationResult
from fuseloc.jobs.cli import main
from fuseloc.pipeline.evaluation import (
    DEFAULT_THRESHOLDS,
    Evaluation,
    estimates_from_records,
    evaluate,
    format_comparison,
)
from fuseloc.storage.poses import write_poses
from fuseloc.storage.records import read_records, write_records
from fuseloc.storage.strecha import scene_cameras

AXIS = np.array([2.0, -1.0, 3.0]) / np.linalg.norm([2.0, -1.0, 3.0])


def _gt(seed: int = 0) -> pycolmap.Rigid3d:
    rng = np.random.default_rng(seed)
    return rigid(Rotation.from_rotvec(rng.normal(size=3)).as_matrix(), rng.normal(size=3) * 10)


def _perturbed(gt: pycolmap.Rigid3d, angle_deg: float = 0.0, offset=(0.0, 0.0, 0.0), R_gt=None) -> pycolmap.Rigid3d:
    """The camera of `gt` turned by `angle_deg` about AXIS (in the camera frame, so R_est R_gt^T
    has exactly that angle) and moved by `offset` in world coordinates: errors (|offset|, angle)."""
    D = Rotation.from_rotvec(np.radians(angle_deg) * AXIS).as_matrix()
    R = D @ (gt.rotation.matrix() if R_gt is None else R_gt)
    c = camera_center(gt) + np.asarray(offset)
    return pycolmap.Rigid3d(pycolmap.Rotation3d(R), -R @ c)


def test_pose_error_identity_and_known_offsets():
    gt = _gt()
    assert pose_error(gt, gt) == pytest.approx((0.0, 0.0), abs=1e-12)
    for offset in ([0.001, 0, 0], [0.3, -0.4, 0.0], [0, 0, 12.5]):
        t, r = pose_error(_perturbed(gt, offset=offset), gt)
        assert t == pytest.approx(np.linalg.norm(offset), rel=1e-9, abs=1e-12)
        assert r == pytest.approx(0.0, abs=1e-9)
    # The error is the distance of the centres, not of the translation vectors: a rotation about
    # the camera centre changes t but not the centre.
    est = _perturbed(gt, angle_deg=30.0)
    assert np.linalg.norm(est.translation - gt.translation) > 1.0
    assert pose_error(est, gt)[0] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("angle", [0.01, 1.0, 90.0, 179.9])
def test_pose_error_rotation_angles_exact(angle):
    gt = _gt(1)
    t, r = pose_error(_perturbed(gt, angle, offset=[0.1, 0.2, 0.2]), gt)
    assert r == pytest.approx(angle, rel=1e-9)
    assert t == pytest.approx(0.3, rel=1e-9)


def test_pose_error_non_orthonormal_input():
    """Strecha-like matrices orthonormal only to ~1e-6: a naive acos would be off by ~0.1 deg
    at 0.01 deg; projected to SO(3) with atan2 the error stays within 1e-4 deg."""
    gt0 = _gt(2)
    R_noisy = gt0.rotation.matrix() + 1e-6 * np.random.default_rng(3).normal(size=(3, 3))
    gt = pycolmap.Rigid3d(pycolmap.Rotation3d(R_noisy), gt0.translation)
    assert np.abs(gt.rotation.matrix() @ gt.rotation.matrix().T - np.eye(3)).max() > 1e-7  # really not orthonormal
    est = _perturbed(gt, 0.01, R_gt=R_noisy)
    naive = math.degrees(math.acos(min(1.0, (np.trace(est.rotation.matrix() @ gt.rotation.matrix().T) - 1) / 2)))
    assert abs(naive - 0.01) > 1e-3  # the failure mode this guards against
    assert pose_error(est, gt)[1] == pytest.approx(0.01, abs=1e-4)
    assert pose_error(gt, gt)[1] == pytest.approx(0.0, abs=1e-4)
    # cam_from_world matrices [3 x 4] are accepted too (projected to SO(3)).
    m = np.c_[R_noisy, gt0.translation]
    assert pose_error(m, gt0) == pytest.approx((0.0, 0.0), abs=1e-4)


def _constructed_set():
    gt = {f"q{i}.jpg": _gt(10 + i) for i in range(6)}
    est = {
        "q0.jpg": gt["q0.jpg"],  # exact
        "q1.jpg": _perturbed(gt["q1.jpg"], 1.0, [0.1, 0, 0]),  # inside all thresholds
        "q2.jpg": _perturbed(gt["q2.jpg"], 3.0, [0, 0.4, 0]),  # fails (0.25, 2)
        "q3.jpg": _perturbed(gt["q3.jpg"], 8.0, [0, 0, 3.0]),  # only (5, 10)
        "q4.jpg": None,  # not localized
        # q5.jpg missing: not localized either
    }
    return est, gt


def test_evaluate_recall_and_medians_count_failures():
    est, gt = _constructed_set()
    ev = evaluate(est, gt)
    assert ev.names == tuple(sorted(gt))
    assert ev.num_queries == 6 and ev.num_localized == 4
    assert ev.localized.tolist() == [True, True, True, True, False, False]
    assert np.isinf(ev.translation_errors_m[4:]).all() and np.isinf(ev.rotation_errors_deg[4:]).all()
    assert ev.recall == pytest.approx((2 / 6, 3 / 6, 4 / 6))
    assert ev.recall_percent == pytest.approx((100 / 3, 50.0, 200 / 3))
    # sorted translations: 0, 0.1, 0.4, 3, inf, inf; rotations 0, 1, 3, 8, inf, inf
    assert ev.median_translation_error_m == pytest.approx(1.7)
    assert ev.median_rotation_error_deg == pytest.approx(5.5)
    assert ev.median_translation_error_localized_m == pytest.approx(0.25)
    assert ev.median_rotation_error_localized_deg == pytest.approx(2.0)
    assert ev.error_of("q3.jpg") == pytest.approx((3.0, 8.0))

    # A failure is never some other pose: giving q4 q0's (perfect) pose is just wrong, not "close".
    wrong = evaluate({**est, "q4.jpg": gt["q0.jpg"]}, gt)
    assert wrong.error_of("q4.jpg")[0] > 1.0

    # Most queries failing makes the all-queries median infinite.
    ev2 = evaluate({"q0.jpg": gt["q0.jpg"]}, gt)
    assert math.isinf(ev2.median_translation_error_m) and ev2.median_translation_error_localized_m == 0.0
    none = evaluate({}, gt)
    assert none.recall == (0.0, 0.0, 0.0) and math.isnan(none.median_translation_error_localized_m)


def test_table_shows_cm_deg_and_recall_row():
    est, gt = _constructed_set()
    table = evaluate(est, gt).format_table("fuseloc-light")
    assert "0.25m/2°  0.5m/5°  5m/10°" in table
    assert "1.70 m / 5.50°" in table and "25.0 cm / 2.00°" in table  # metres from one up
    assert "4/6" in table and "33.3" in table and "66.7" in table
    both = format_comparison({"fuseloc": evaluate(est, gt), "local-only": evaluate({}, gt)})
    assert "local-only" in both and "inf / inf°" in both and "n/a" in both


def test_unknown_names_and_bad_inputs_are_errors():
    est, gt = _constructed_set()
    with pytest.raises(FuseLocError, match="not in the ground truth: 'db/q9.jpg'"):
        evaluate({**est, "db/q9.jpg": gt["q0.jpg"]}, gt)
    with pytest.raises(FuseLocError, match="empty"):
        evaluate({}, {})
    with pytest.raises(FuseLocError, match="positive"):
        evaluate(est, gt, thresholds=[(0.25, -2.0)])
    with pytest.raises(FuseLocError, match="pair"):
        evaluate(est, gt, thresholds=[(0.25,)])
    with pytest.raises(FuseLocError, match="not finite"):
        evaluate({"q0.jpg": pycolmap.Rigid3d(pycolmap.Rotation3d(), [np.nan, 0, 0])}, gt)
    with pytest.raises(FuseLocError, match="no pose.*'q1.jpg'"):
        evaluate(est, {**gt, "q1.jpg": None})
    rec = [LocalizationResult("q0.jpg", None), LocalizationResult("q0.jpg", None)]
    with pytest.raises(FuseLocError, match="more than once: 'q0.jpg'"):
        estimates_from_records(rec)
    with pytest.raises(FuseLocError, match="record.*not in the ground truth: 'x.jpg'"):
        evaluate(est, gt, records=[LocalizationResult("x.jpg", None)])


def _records(est) -> list[LocalizationResult]:
    out = []
    for i, (name, pose) in enumerate(sorted(est.items())):
        timings = {"extract": 0.05 + 0.01 * i, "match": 0.02}
        if pose is not None:
            timings["pose"] = 0.005
        out.append(LocalizationResult(
            name, pose, num_matches=100 + i, num_inliers=0 if pose is None else 40 + i, timings=timings,
            variant="light", reason="" if pose is not None else "too few inliers",
            info={"retrieved": f"db{i}.jpg", "scores": np.array([0.5, 0.25])}))
    return out


def test_record_stats_and_json_round_trip():
    est, gt = _constructed_set()
    ev = evaluate(est, gt, thresholds=(*DEFAULT_THRESHOLDS, (1.0, 3.0)), records=_records(est))
    s = ev.record_stats
    assert s["num_inliers"]["mean"] == pytest.approx((40 + 41 + 42 + 43) / 5)
    assert s["time_pose"]["total"] == pytest.approx(4 * 0.005)  # only the queries that timed it
    assert s["time_extract"]["median"] == pytest.approx(0.07)

    text = json.dumps(ev.to_dict(), allow_nan=False)  # strictly JSON-safe
    d = json.loads(text)
    assert d["median_translation_error_m"] == pytest.approx(1.7)
    assert d["queries"][4] == {"name": "q4.jpg", "localized": False, "translation_error_m": "inf",
                               "rotation_error_deg": "inf"}
    assert json.loads(json.dumps(evaluate({}, gt).to_dict()))["median_rotation_error_localized_deg"] is None
    back = Evaluation.from_dict(d)
    assert back.names == ev.names and back.thresholds == ev.thresholds
    np.testing.assert_array_equal(back.translation_errors_m, ev.translation_errors_m)
    np.testing.assert_array_equal(back.rotation_errors_deg, ev.rotation_errors_deg)
    assert back.recall == ev.recall and back.record_stats == ev.record_stats
    with pytest.raises(FuseLocError, match="not an evaluation summary"):
        Evaluation.from_dict({"queries": []})


def test_parquet_records_round_trip(tmp_path):
    est, _ = _constructed_set()
    recs = _records(est)
    path = write_records(recs, tmp_path / "out" / "records.parquet")
    assert path == tmp_path / "out" / "records.parquet"
    assert [p.name for p in path.parent.iterdir()] == ["records.parquet"]  # no temp file left
    back = read_records(path)
    assert [r.name for r in back] == [r.name for r in recs]
    for a, b in zip(recs, back):
        assert b.localized == a.localized
        if a.localized:
            assert pose_error(a.cam_from_world, b.cam_from_world) == pytest.approx((0.0, 0.0), abs=1e-9)
            np.testing.assert_allclose(b.cam_from_world.translation, a.cam_from_world.translation, rtol=0, atol=0)
        assert (b.num_matches, b.num_inliers, b.variant, b.reason) == (a.num_matches, a.num_inliers, a.variant, a.reason)
        assert b.timings == a.timings  # the stages each query timed, no more
        assert b.info == {"retrieved": a.info["retrieved"], "scores": [0.5, 0.25]}

    import pyarrow.parquet as pq

    cols = pq.read_schema(path).names
    assert {"name", "localized", "qvec", "tvec", "time_extract", "time_match", "time_pose"} <= set(cols)
    (tmp_path / "bad.parquet").write_text("name qw qx\n")
    with pytest.raises(FormatError, match="bad.parquet.*not a Parquet"):
        read_records(tmp_path / "bad.parquet")
    with pytest.raises(FormatError, match="not found"):
        read_records(tmp_path / "missing.parquet")


def _is_png(path) -> bool:
    return path.is_file() and path.stat().st_size > 1000 and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_evaluate_end_to_end(tmp_path, strecha_root, capsys):
    poses = {name: c.cam_from_world() for name, c in scene_cameras(strecha_root / "fountain-P11")}
    gt = {n: p for i, (n, p) in enumerate(sorted(poses.items())) if i % 3 == 1}  # the README's query split
    names = sorted(gt)
    assert len(names) == 4
    est = {names[0]: _perturbed(gt[names[0]], 0.5, [0.02, 0, 0]),
           names[1]: _perturbed(gt[names[1]], 4.0, [0, 0.3, 0]),
           names[2]: None}  # names[3] missing
    write_poses(gt, tmp_path / "gt.txt")
    write_poses(est, tmp_path / "results.txt")
    write_records(_records(est), tmp_path / "records.parquet")
    out = tmp_path / "eval"

    rc = main(["evaluate", str(tmp_path / "results.txt"), str(tmp_path / "gt.txt"), "--records",
               str(tmp_path / "records.parquet"), "--threshold", "0.1", "1", "--out", str(out)])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "0.1m/1°  0.25m/2°  0.5m/5°  5m/10°" in printed and "2/4" in printed

    summary = json.loads((out / "summary.json").read_text())
    assert summary["num_queries"] == 4 and summary["num_localized"] == 2
    assert [t["label"] for t in summary["thresholds"]] == ["0.1m/1°", "0.25m/2°", "0.5m/5°", "5m/10°"]
    assert summary["recall"] == pytest.approx([0.25, 0.25, 0.5, 0.5])
    assert summary["median_translation_error_m"] == "inf"
    assert summary["median_translation_error_localized_m"] == pytest.approx(0.16, rel=1e-6)
    assert summary["record_stats"]["num_matches"]["mean"] == pytest.approx(101.0)
    assert summary["model"] is None
    assert summary["plots"] == {"error_cdf": str(out / "error_cdf.png"), "query_map": str(out / "query_map.png")}
    assert _is_png(out / "error_cdf.png") and _is_png(out / "query_map.png")

    # Default output folder: beside RESULTS. Python entry point returns the summary path.
    from fuseloc.jobs.evaluate_cli import evaluate_files

    path = evaluate_files(tmp_path / "results.txt", tmp_path / "gt.txt", plots=False)
    assert path == tmp_path / "summary.json" and json.loads(path.read_text())["plots"] == {}

    # A result for an image the ground truth does not have: exit 2 with the name.
    write_poses({**est, "9999.jpg": gt[names[0]]}, tmp_path / "bad.txt")
    assert main(["evaluate", str(tmp_path / "bad.txt"), str(tmp_path / "gt.txt"), "--no-plots"]) == 2
    assert "'9999.jpg'" in capsys.readouterr().err
    # A map model that is not there fails before anything is written.
    assert main(["evaluate", str(tmp_path / "results.txt"), str(tmp_path / "gt.txt"), "--model",
                 str(tmp_path / "nomodel"), "--out", str(tmp_path / "never")]) == 2
    assert "nomodel" in capsys.readouterr().err and not (tmp_path / "never").exists()


# ----------------------------------------------------------------------------- precision and scores


def _precision_set():
    """Hand-made estimates with known errors: two right poses (within 5 m, 10 deg), two wrong
    ones (30 m off; 15 deg off), one refused by verification (its pose kept in info), one not
    localized."""
    gt = {f"p{i}.jpg": _gt(30 + i) for i in range(6)}
    est = {
        "p0.jpg": gt["p0.jpg"],                                   # exact: right at every threshold
        "p1.jpg": _perturbed(gt["p1.jpg"], 8.0, [0, 3.0, 0]),     # right (coarse only)
        "p2.jpg": _perturbed(gt["p2.jpg"], 1.0, [30.0, 0, 0]),    # wrong: 30 m
        "p3.jpg": _perturbed(gt["p3.jpg"], 15.0, [0.1, 0, 0]),    # wrong: 15 deg
        "p4.jpg": None,                                           # refused (below)
        "p5.jpg": None,                                           # no pose at all
    }
    refused = _perturbed(gt["p4.jpg"], 0.5, [0.05, 0, 0])        # a right pose that was refused
    from fuseloc.pipeline.localize import pose_to_info

    scores = {"p0.jpg": 0.9, "p1.jpg": 0.6, "p2.jpg": 0.3, "p3.jpg": 0.7, "p4.jpg": 0.2}
    records = [LocalizationResult(n, est[n], num_matches=100, num_inliers=50, variant="light",
                                  score=scores.get(n),
                                  info={} if n == "p5.jpg" else {"verification": {
                                      "score": scores[n], "threshold": 0.25, "passed": n != "p4.jpg",
                                      **({"pose": pose_to_info(refused)} if n == "p4.jpg" else {})}})
               for n in sorted(gt)]
    return est, gt, records


def test_precision_on_hand_made_estimates():
    est, gt, records = _precision_set()
    ev = evaluate(est, gt, records=records)
    assert ev.num_localized == 4 and ev.num_wrong == 2
    assert ev.precision == pytest.approx(2 / 4)
    assert ev.precision_per_threshold == pytest.approx((1 / 4, 1 / 4, 2 / 4))
    assert ev.recall == pytest.approx((1 / 6, 1 / 6, 2 / 6))
    assert math.isnan(evaluate({}, gt).precision)  # nothing returned: precision undefined, not 0 or 1
    assert evaluate({"p0.jpg": gt["p0.jpg"]}, gt).precision == 1.0
    np.testing.assert_array_equal(ev.scores[:5], [0.9, 0.6, 0.3, 0.7, 0.2])
    assert math.isnan(ev.scores[5]) and evaluate(est, gt).scores is None

    table = ev.format_table("m")
    assert "precision" in table.splitlines()[0] and "  50.0  " in table
    d = json.loads(json.dumps(ev.to_dict(), allow_nan=False))
    assert d["precision"] == pytest.approx(0.5) and d["num_wrong"] == 2
    assert d["precision_threshold"]["label"] == "5m/10°"
    assert [q["score"] for q in d["queries"]] == [0.9, 0.6, 0.3, 0.7, 0.2, None]
    back = Evaluation.from_dict(d)
    assert back.precision == ev.precision
    np.testing.assert_array_equal(back.scores, ev.scores)
    assert json.loads(json.dumps(evaluate({}, gt).to_dict()))["precision"] is None


def test_score_curve_counts_refused_poses():
    from fuseloc.pipeline.evaluation import score_curve

    _, gt, records = _precision_set()
    curve = score_curve(records, gt)
    assert curve.operating_threshold == 0.25 and curve.num_queries == 6
    assert curve.score_thresholds.tolist() == [0.0, 0.2, 0.3, 0.6, 0.7, 0.9]
    p, r, n = curve.at(0.0)  # every scored pose, the refused right one included
    assert (p, n) == (pytest.approx(3 / 5), 5) and r == pytest.approx((2 / 6, 2 / 6, 3 / 6))
    assert curve.at(0.25)[:3:2] == (pytest.approx(2 / 4), 4)  # the run's own operating point
    assert curve.at(0.6)[0] == pytest.approx(2 / 3)  # p0, p1 right; p3 wrong
    assert curve.at(0.8) == (1.0, pytest.approx((1 / 6, 1 / 6, 1 / 6)), 1)
    assert math.isnan(curve.at(0.95)[0]) and curve.at(0.95)[2] == 0
    assert curve.threshold_for_precision(0.95) == 0.9
    assert curve.threshold_for_precision(0.6) == 0.0
    d = json.loads(json.dumps(curve.to_dict(), allow_nan=False))
    assert d["num_returned"] == [5, 5, 4, 3, 2, 1] and d["precision"][-1] == 1.0
    assert score_curve([LocalizationResult("p0.jpg", gt["p0.jpg"])], gt) is None  # no scores, no curve


def test_score_reaches_records_and_summary(tmp_path, capsys):
    est, gt, records = _precision_set()
    path = write_records(records, tmp_path / "records.parquet")
    back = read_records(path)
    assert [r.score for r in back] == [0.9, 0.6, 0.3, 0.7, 0.2, None]
    assert back[4].info["verification"]["pose"] == records[4].info["verification"]["pose"]

    # A table written before the score column existed reads back with score None.
    import pyarrow.parquet as pq

    pq.write_table(pq.read_table(path).drop_columns(["score"]), tmp_path / "old.parquet")
    assert all(r.score is None for r in read_records(tmp_path / "old.parquet"))

    write_poses(gt, tmp_path / "gt.txt")
    write_poses(est, tmp_path / "results.txt")
    out = tmp_path / "eval"
    assert main(["evaluate", str(tmp_path / "results.txt"), str(tmp_path / "gt.txt"), "--records", str(path),
                 "--out", str(out)]) == 0
    assert "precision" in capsys.readouterr().out
    summary = json.loads((out / "summary.json").read_text())
    assert summary["precision"] == pytest.approx(0.5)
    assert summary["precision_per_threshold"] == pytest.approx([0.25, 0.25, 0.5])
    assert [q["score"] for q in summary["queries"]] == [0.9, 0.6, 0.3, 0.7, 0.2, None]
    assert summary["score_curve"]["operating_threshold"] == 0.25
    assert summary["score_curve"]["num_returned"][0] == 5
    assert summary["plots"]["pr_curve"] == str(out / "pr_curve.png") and _is_png(out / "pr_curve.png")
    # Without scores in the records there is no curve, and no plot of one.
    write_records([replace(r, score=None) for r in records], tmp_path / "noscore.parquet")
    assert main(["evaluate", str(tmp_path / "results.txt"), str(tmp_path / "gt.txt"), "--records",
                 str(tmp_path / "noscore.parquet"), "--out", str(tmp_path / "e2"), "--no-plots"]) == 0
    assert json.loads((tmp_path / "e2" / "summary.json").read_text())["score_curve"] is None

"""Pose verification on real data: the fountain-P11 map of tests/test_localize.py (four real
database photographs, SIFT, points triangulated from the ground-truth poses) and its held-out
query 0004, localized right; and known-wrong poses made from real photographs:

- a query of another Strecha site (Herz-Jesus-P25) matched against the fountain map, the
  cross-site case of the merged Strecha map;
- the fountain query's own 2D-3D matches with the 3D points shuffled among them.

RANSAC alone refuses both at min_inliers = 12, so their poses are drawn with min_inliers = 5
(RANSAC's best wrong pose): verification must refuse them, and keep the right one.
"""
from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import pytest
from test_localize import DATABASE, POSE, QUERY, assert_accurate, codebook_for, fountain  # noqa: F401

from fuseloc.core.configs import config_from_dict, config_to_dict
from fuseloc.core.errors import ConfigError
from fuseloc.core.geometry import pose_error
from fuseloc.pipeline.evaluation import evaluate, scored_pose
from fuseloc.pipeline.hloc_baseline import HierarchicalConfig, HierarchicalLocalizer
from fuseloc.pipeline.localize import Localizer, LocalizerConfig
from fuseloc.pipeline.pose import estimate_pose
from fuseloc.pipeline.verification import CUES, DEFAULT_VERIFICATION, VerificationConfig, verify_pose
from fuseloc.storage.feature_store import FeatureStore
from fuseloc.storage.images import read_image
from fuseloc.storage.records import read_records, write_records
from fuseloc.storage.strecha import scene_cameras

OTHER_SITE, OTHER_QUERY = "Herz-Jesus-P25", "0004.jpg"
LOOSE = replace(POSE, min_inliers=5, max_iterations=10_000)  # RANSAC returns its best wrong pose


@pytest.fixture(scope="module")
def other_site(fountain, strecha_root):  # noqa: F811
    """A real photograph of another Strecha site: local and global features, camera, truth."""
    cameras = dict(scene_cameras(strecha_root / OTHER_SITE))
    image = read_image(strecha_root / OTHER_SITE / "images" / OTHER_QUERY)
    local = fountain["extractor"].extract(image)
    return {"local": local, "global": fountain["global_extractor"].extract(image, local),
            "camera": cameras[OTHER_QUERY].colmap_camera()}


def _wrong_site(fountain, other_site, verification):  # noqa: F811
    localizer = Localizer(codebook_for(fountain, 1.0),
                          LocalizerConfig(pose=LOOSE, verification=verification))
    return localizer.localize_features(other_site["local"], other_site["global"], other_site["camera"], "other")


def test_right_pose_is_kept_with_its_score(fountain):  # noqa: F811
    localizer = Localizer(codebook_for(fountain, 1.0), LocalizerConfig(pose=POSE))
    assert localizer.config.verification == DEFAULT_VERIFICATION  # on by default
    result = localizer.localize_features(fountain["query_local"], fountain["query_global"], fountain["camera"], QUERY)
    assert_accurate(result, fountain["truth"])
    v = result.info["verification"]
    assert result.score == v["score"] and DEFAULT_VERIFICATION.threshold <= result.score <= 1 and v["passed"]
    assert set(v["cues"]) == set(CUES) and v["cues"]["inliers"] == result.num_inliers
    assert 0 < v["cues"]["inlier_ratio"] <= 1 and 0 < v["cues"]["coverage"] <= 1 and 0 <= v["cues"]["reprojection"] < 1
    assert "pose" not in v and result.reason == "" and "verify" in result.timings
    json.dumps(v)  # what the service sends in result.info: JSON as it is

    off = Localizer(codebook_for(fountain, 1.0), LocalizerConfig(pose=POSE, verification=None), index=localizer.index)
    unverified = off.localize_features(fountain["query_local"], fountain["query_global"], fountain["camera"], QUERY)
    assert unverified.score is None and "verification" not in unverified.info
    np.testing.assert_array_equal(unverified.cam_from_world.matrix(), result.cam_from_world.matrix())


def test_wrong_site_pose_is_refused(fountain, other_site):  # noqa: F811
    # Without verification RANSAC's best pose is returned, and it is far off: there is no
    # right pose of a Herz-Jesus photograph in a map of the fountain.
    unverified = _wrong_site(fountain, other_site, None)
    assert unverified.localized and unverified.num_inliers >= LOOSE.min_inliers

    result = _wrong_site(fountain, other_site, DEFAULT_VERIFICATION)
    assert not result.localized and result.cam_from_world is None
    assert result.score is not None and result.score < DEFAULT_VERIFICATION.threshold
    assert result.reason.startswith(f"verification: score {result.score:.2f} < {DEFAULT_VERIFICATION.threshold:g} (")
    assert f"{result.num_inliers} inliers" in result.reason and "% of the image" in result.reason
    # The refused pose is kept (precision-recall curves), and it is RANSAC's pose.
    kept = scored_pose(result)
    np.testing.assert_allclose(kept.matrix(), unverified.cam_from_world.matrix(), atol=1e-9)
    # At threshold 0 every pose is returned, with the same score.
    scored = _wrong_site(fountain, other_site, VerificationConfig(threshold=0.0))
    assert scored.localized and scored.score == pytest.approx(result.score)


def test_shuffled_correspondences_are_refused(fountain):  # noqa: F811
    localizer = Localizer(codebook_for(fountain, 1.0), LocalizerConfig(pose=POSE))
    points2D, points3D = localizer.matches(fountain["query_local"], fountain["query_global"], fountain["camera"])
    rng = np.random.default_rng(0)
    refused = 0
    for trial in range(3):
        shuffled = points3D[rng.permutation(len(points3D))]
        estimate = estimate_pose(points2D, shuffled, fountain["camera"], LOOSE)
        if estimate is None:
            continue
        t, r = pose_error(estimate.cam_from_world, fountain["truth"])
        assert t > 5.0 or r > 10.0, (t, r)  # known wrong: outside (5 m, 10 deg)
        verdict = verify_pose(estimate, points2D, shuffled, fountain["camera"], LOOSE.max_reproj_error,
                              DEFAULT_VERIFICATION)
        assert not verdict.passed and verdict.reason.startswith("verification: score"), verdict.cues
        refused += 1
    assert refused >= 2  # RANSAC did find wrong poses to refuse
    # The same matches, unshuffled: a right pose, kept.
    estimate = estimate_pose(points2D, points3D, fountain["camera"], LOOSE)
    assert verify_pose(estimate, points2D, points3D, fountain["camera"], LOOSE.max_reproj_error,
                       DEFAULT_VERIFICATION).passed


def test_hloc_goes_through_the_same_verification(fountain, other_site, tmp_path):  # noqa: F811
    store = FeatureStore(tmp_path / "features")
    for name, f in fountain["features"].items():
        store.put(name, f)
    db_global = np.stack([fountain["globals"][n] for n in DATABASE])
    hloc = HierarchicalLocalizer(fountain["rec"], store, db_global, DATABASE, matcher=fountain["matcher"],
                                 config=HierarchicalConfig(num_retrieved=2, pose=LOOSE))
    assert hloc.config.verification == DEFAULT_VERIFICATION
    right = hloc.localize_features(fountain["query_local"], fountain["query_global"], fountain["camera"], QUERY)
    assert_accurate(right, fountain["truth"])
    assert right.score >= DEFAULT_VERIFICATION.threshold and right.info["verification"]["passed"]
    wrong = hloc.localize_features(other_site["local"], other_site["global"], other_site["camera"], "other")
    assert not wrong.localized
    if wrong.score is not None:  # RANSAC found a pose: verification refused it
        assert wrong.reason.startswith("verification:") and wrong.score < DEFAULT_VERIFICATION.threshold


def test_score_reaches_records_and_evaluation(fountain, other_site, tmp_path):  # noqa: F811
    localizer = Localizer(codebook_for(fountain, 1.0), LocalizerConfig(pose=LOOSE))
    right = localizer.localize_features(fountain["query_local"], fountain["query_global"], fountain["camera"], QUERY)
    wrong = localizer.localize_features(other_site["local"], other_site["global"], other_site["camera"], "other")
    path = write_records([right, wrong], tmp_path / "records.parquet")
    back = read_records(path)
    assert [r.score for r in back] == [right.score, wrong.score] and back[1].reason == wrong.reason
    assert back[1].info["verification"]["cues"] == wrong.info["verification"]["cues"]
    ev = evaluate({QUERY: right.cam_from_world}, {QUERY: fountain["truth"], "other": fountain["truth"]},
                  records=back)
    assert ev.precision == 1.0 and ev.scores.tolist() == [right.score, wrong.score]  # names sorted: 0004, other


def test_verification_config():
    with pytest.raises(ConfigError, match="threshold"):
        VerificationConfig(threshold=1.5)
    with pytest.raises(ConfigError, match="weights"):
        VerificationConfig(weights=(1.0, 2.0))
    config = LocalizerConfig(verification=VerificationConfig(threshold=0.3))
    assert config_from_dict(LocalizerConfig, json.loads(json.dumps(config_to_dict(config)))) == config
    off = LocalizerConfig(verification=None)
    assert config_from_dict(LocalizerConfig, json.loads(json.dumps(config_to_dict(off)))) == off


def test_verification_threshold_flag():
    from fuseloc.jobs.cli_options import add_localizer_args, localizer_config

    p = argparse.ArgumentParser()
    add_localizer_args(p)
    assert localizer_config(p.parse_args([])).verification == DEFAULT_VERIFICATION
    assert localizer_config(p.parse_args(["--verification-threshold", "0"])).verification.threshold == 0.0
    with pytest.raises(ConfigError, match="threshold"):
        localizer_config(p.parse_args(["--verification-threshold", "2"]))

"""Heavy over several retrieved candidates, on real photographs of two places in one map:
four database images of Strecha fountain-P11 and two of Herz-Jesus-P25, each site triangulated
(DLT, as in tests/test_localize.py) from its own ground-truth poses, SIFT at 640 px and VLAD-16
fitted on the fountain images. A query of either site (its held-out image 0004), heavy with
every database image as a candidate, fuses and matches once per candidate; the other site's
candidates are wrong places.

The codebook's fusion gives the global part the weight of lambda 0.5 on a unit-norm global:
enough that a wrong-place candidate's fused query descriptors match that place's points and
give a wrong pose (with the default lambda 0.7 the local part still finds the right site's
points on these very distinct sites, and every candidate's pose is right). RANSAC runs with
min_inliers = 5 (as in tests/test_verification.py), so the wrong-place candidates return
RANSAC's best wrong pose instead of none: there is a wrong pose that could win.
"""
from __future__ import annotations

import argparse
from dataclasses import replace

import numpy as np
import pycolmap
import pytest
from test_localize import assert_accurate, triangulate_tracks

from fuseloc.core.configs import config_from_dict, config_to_dict
from fuseloc.core.errors import ConfigError, UnknownNameError
from fuseloc.core.features import FeatureConfig
from fuseloc.core.geometry import pose_error, rotation_from_wxyz
from fuseloc.pipeline.codebook import build_codebook_from, codebook_fuser
from fuseloc.pipeline.features.registry import get_extractor
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.global_features.base import GlobalConfig
from fuseloc.pipeline.global_features.registry import get_global_extractor
from fuseloc.pipeline.localize import Localizer, LocalizerConfig, localizer_preset
from fuseloc.pipeline.matchers import MatcherConfig, get_matcher
from fuseloc.pipeline.pose import PoseConfig, estimate_pose
from fuseloc.pipeline.verification import verify_pose
from fuseloc.storage.colmap import add_posed_image
from fuseloc.storage.images import read_image
from fuseloc.storage.strecha import scene_cameras

SITES = {"fountain-P11": ["0002.jpg", "0003.jpg", "0005.jpg", "0006.jpg"], "Herz-Jesus-P25": ["0003.jpg", "0005.jpg"]}
QUERY = "0004.jpg"  # of each site: i % 3 == 1, never in the map
FEATURES = FeatureConfig(name="sift", max_keypoints=1024, resize_max=640)
GLOBAL = GlobalConfig(name="vlad", num_clusters=16, local="sift", local_max_keypoints=1024, resize_max=640)
FUSION = FusionConfig(lambda_=0.5, global_scale="unit")
LOOSE = PoseConfig(max_reproj_error=8.0, min_inliers=5, max_iterations=10_000)
WRONG = (5.0, 10.0)  # a pose this far off (m, deg) is a wrong place's


@pytest.fixture(scope="module")
def two_sites(strecha_root):
    extractor = get_extractor(FEATURES)
    features, cameras, images = {}, {}, {}
    for site, names in SITES.items():
        site_cameras = dict(scene_cameras(strecha_root / site))
        for n in [*names, QUERY]:
            key = f"{site}/{n}"
            images[key] = read_image(strecha_root / site / "images" / n)
            features[key], cameras[key] = extractor.extract(images[key]), site_cameras[n]
    database = [f"{site}/{n}" for site, names in SITES.items() for n in names]
    vlad = get_global_extractor(GLOBAL).fit(local=[features[f"fountain-P11/{n}"] for n in SITES["fountain-P11"]])
    globals_ = {k: vlad.extract(images[k], f) for k, f in features.items()}
    rec = pycolmap.Reconstruction()
    ids = {k: add_posed_image(rec, k, cameras[k].colmap_camera(), cameras[k].cam_from_world(), features[k].keypoints)
           for k in database}
    matcher = get_matcher(MatcherConfig(name="mnn", ratio=0.8))
    for site in SITES:  # each site on its own: no track joins the two places
        assert triangulate_tracks(rec, [i for k, i in ids.items() if k.startswith(site)], features, matcher) > 200
    codebook = build_codebook_from(rec, {k: features[k] for k in database}, {k: globals_[k] for k in database},
                                   FUSION, progress=False, feature=FEATURES, global_=GLOBAL, global_state=vlad.state())
    queries = {site: (features[f"{site}/{QUERY}"], globals_[f"{site}/{QUERY}"], cameras[f"{site}/{QUERY}"].colmap_camera(),
                      f"{site}/{QUERY}", cameras[f"{site}/{QUERY}"].cam_from_world(),
                      {f"{site}/{n}" for n in names}) for site, names in SITES.items()}
    return {"codebook": codebook, "queries": queries}


def _localizer(two_sites, index=None, **changes) -> Localizer:
    config = LocalizerConfig(variant="heavy", pose=LOOSE, **changes)
    return Localizer(two_sites["codebook"], config, index=index)


def test_one_candidate_is_the_papers_heavy(two_sites):
    """k = 1 against an independent reference: the nearest database image by brute-force
    cosine similarity, its global fused in, brute-force nearest codebook point, RANSAC, score."""
    codebook = two_sites["codebook"]
    assert localizer_preset("heavy").candidates == 1 and LocalizerConfig().candidates == 1
    localizer = _localizer(two_sites)
    for local, global_desc, camera, name, truth, right in two_sites["queries"].values():
        result = localizer.localize_features(local, global_desc, camera, name)
        db = codebook.db_global / np.linalg.norm(codebook.db_global, axis=1, keepdims=True)
        j = int(np.argmax(db @ (global_desc / np.linalg.norm(global_desc))))
        assert result.info["retrieved"] == codebook.db_image_names[j] and "candidates" not in result.info
        fused = codebook_fuser(codebook)(local.descriptors, codebook.db_global[j])
        cb = codebook.descriptors.astype(np.float32)
        nearest = ((fused**2).sum(1)[:, None] - 2 * fused @ cb.T + (cb**2).sum(1)[None]).argmin(1)
        reference = estimate_pose(local.keypoints, codebook.xyz[nearest], camera, LOOSE)
        verdict = verify_pose(reference, local.keypoints, codebook.xyz[nearest], camera, LOOSE.max_reproj_error,
                              localizer.config.verification)
        assert result.num_matches == len(local) and result.num_inliers == reference.num_inliers
        np.testing.assert_allclose(result.cam_from_world.matrix(), reference.cam_from_world.matrix(), atol=1e-9)
        assert result.score == pytest.approx(verdict.score)
        assert_accurate(result, truth)


@pytest.mark.parametrize(("site", "mode"), [("fountain-P11", "best"), ("Herz-Jesus-P25", "best"),
                                            ("fountain-P11", "merged")])
def test_wrong_place_candidates_do_not_win(two_sites, site, mode):
    """Every database image a candidate: the other site's are among them, and the pose is the
    query's own site's, accurate. best: the wrong-place candidates did get (wrong) poses and
    they lost on the verification score; merged: their matches are outliers of one RANSAC
    (where they are most of the candidates, 4 of 6 for the Herz-Jesus query, they dilute the
    inliers below what 10^4 iterations find: merged is not the default mode)."""
    local, global_desc, camera, name, truth, right = two_sites["queries"][site]
    k = len(two_sites["codebook"].db_image_names)
    result = _localizer(two_sites, candidates=k, candidate_mode=mode).localize_features(local, global_desc, camera,
                                                                                        name)
    assert len(result.info["candidates"]) == k and set(result.info["candidates"]) > right
    assert result.info["retrieved"] == result.info["candidates"][0]
    assert_accurate(result, truth)
    if mode == "merged":
        assert "candidate_poses" not in result.info and result.info["merged_matches"] > len(local)
        return
    assert result.info["winner"] in right
    poses = {c["image"]: c for c in result.info["candidate_poses"]}
    for image, c in poses.items():
        if image not in right:  # a wrong place's candidate: a wrong pose, which lost
            assert c["inliers"] >= LOOSE.min_inliers and c["pose"] is not None, c
            pose = pycolmap.Rigid3d(rotation_from_wxyz(c["pose"]["qvec"]), np.asarray(c["pose"]["tvec"]))
            dt, dr = pose_error(pose, truth)
            assert dt > WRONG[0] or dr > WRONG[1], (image, dt, dr)
            assert c["score"] < result.score
    assert result.score == max(c["score"] for c in poses.values() if c["score"] is not None)
    assert result.num_matches == poses[result.info["winner"]]["matches"] == len(local)


@pytest.mark.parametrize("site", list(SITES))
def test_right_place_wins_when_retrieval_ranks_a_wrong_place_first(two_sites, site):
    """The query's own local features with the other site's query's global descriptor: the
    nearest database images, the first candidates, are the wrong place's. The paper's heavy
    (k = 1) then has no right pose to give; over every candidate the right place's wins."""
    local, _, camera, name, truth, right = two_sites["queries"][site]
    other = next(s for s in SITES if s != site)
    wrong_global = two_sites["queries"][other][1]
    k = len(two_sites["codebook"].db_image_names)
    first = _localizer(two_sites).localize_features(local, wrong_global, camera, name)
    assert first.info["retrieved"] not in right
    if first.localized:
        dt, dr = pose_error(first.cam_from_world, truth)
        assert dt > WRONG[0] or dr > WRONG[1], (dt, dr)
    result = _localizer(two_sites, candidates=k).localize_features(local, wrong_global, camera, name)
    assert result.info["candidates"][0] not in right and result.info["winner"] in right
    assert_accurate(result, truth)


def test_candidates_one_query_or_a_batch_and_light_ignores_them(two_sites):
    """The batch path (one index call for several queries, as the service and batch jobs run
    it) gives each query what it gets alone; light has one candidate, its own global."""
    heavy = _localizer(two_sites, candidates=3)
    qs = list(two_sites["queries"].values())
    fused = [heavy.fuse_query(local, g, camera, name) for local, g, camera, name, *_ in qs]
    assert all(q.candidates == 3 and len(q.fused) == 3 * len(q.keypoints) for q in fused)
    for batched, (local, g, camera, name, *_) in zip(heavy.localize_fused(fused), qs):
        alone = heavy.localize_features(local, g, camera, name)
        assert batched.info["candidate_poses"] == alone.info["candidate_poses"]
        np.testing.assert_array_equal(batched.cam_from_world.matrix(), alone.cam_from_world.matrix())
    light = Localizer(two_sites["codebook"], LocalizerConfig(variant="light", pose=LOOSE), index=heavy.index)
    light3 = Localizer(two_sites["codebook"], LocalizerConfig(variant="light", pose=LOOSE, candidates=3),
                       index=heavy.index)
    local, g, camera, name, *_ = qs[0]
    one, three = light.localize_features(local, g, camera, name), light3.localize_features(local, g, camera, name)
    assert three.num_inliers == one.num_inliers and "candidates" not in three.info
    np.testing.assert_array_equal(one.cam_from_world.matrix(), three.cam_from_world.matrix())


def test_bad_candidates_are_refused(two_sites):
    for k in (0, -1, 2.5, True, "3"):
        with pytest.raises(ConfigError, match="candidates must be an integer >= 1"):
            LocalizerConfig(variant="heavy", candidates=k)
    with pytest.raises(UnknownNameError):
        LocalizerConfig(variant="heavy", candidates=2, candidate_mode="vote")
    k = len(two_sites["codebook"].db_image_names)
    with pytest.raises(ConfigError, match=f"{k + 1} candidates asked for, but the codebook holds only {k} database images"):
        _localizer(two_sites, candidates=k + 1)
    # the shared flags and the configuration files (run's config.json, serve's YAML) carry it
    from fuseloc.jobs.cli_options import add_localizer_args, localizer_config

    p = argparse.ArgumentParser()
    add_localizer_args(p)
    config = localizer_config(p.parse_args(["--localizer", "heavy", "--candidates", "3"]))
    assert config.variant == "heavy" and config.candidates == 3
    assert config_from_dict(LocalizerConfig, config_to_dict(config)) == config
    from fuseloc.serving.config import ServeConfig  # the service nests the LocalizerConfig

    served = ServeConfig.from_dict(ServeConfig(localizer=config).to_dict())
    assert served.localizer == config and served.localizer_config("heavy").candidates == 3
    with pytest.raises(ConfigError, match="candidates"):
        ServeConfig.from_dict({"localizer": {"variant": "heavy", "candidates": -1}})
    with pytest.raises(ConfigError, match="got 0"):
        localizer_config(p.parse_args(["--localizer", "heavy", "--candidates", "0"]))

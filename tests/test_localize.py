"""End to end on real data: a map of fountain-P11 built here from SIFT features of real database
images, with 3D points triangulated (DLT) from the ground-truth poses, then the held-out real
query image 0004 localized by the light and heavy FUSELOC variants and the hloc baseline, and
checked against its ground-truth pose (0.25 m, 2 deg).

The global descriptor is VLAD (16 words) over the same SIFT features, fitted on the database:
the real offline extractor, chosen for speed; published VPR weights cannot be had here.
"""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from fuseloc.core.errors import ConfigError, ShapeError, UnknownNameError
from fuseloc.core.features import FeatureConfig, LocalFeatures
from fuseloc.core.geometry import pose_error
from fuseloc.pipeline.codebook import build_codebook_from
from fuseloc.pipeline.covisibility import CovisibilityFilterConfig, PointVisibility
from fuseloc.pipeline.features.registry import get_extractor
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.global_features.base import GlobalConfig
from fuseloc.pipeline.global_features.registry import get_global_extractor
from fuseloc.pipeline.hloc_baseline import HierarchicalConfig, HierarchicalLocalizer
from fuseloc.pipeline.index import IndexConfig, build_index
from fuseloc.pipeline.localize import Localizer, LocalizerConfig
from fuseloc.pipeline.matchers import MatcherConfig, get_matcher
from fuseloc.pipeline.pose import PoseConfig, estimate_pose
from fuseloc.pipeline.query_encoder import QueryEncoder
from fuseloc.storage.colmap import add_posed_image
from fuseloc.storage.feature_store import FeatureStore
from fuseloc.storage.images import read_image
from fuseloc.storage.strecha import scene_cameras

DATABASE = ["0002.jpg", "0003.jpg", "0005.jpg", "0006.jpg"]  # i % 3 != 1, around the query
QUERY = "0004.jpg"  # i % 3 == 1: a query of the project's split, never in the map
FEATURES = FeatureConfig(name="sift", max_keypoints=2048, resize_max=800)
# VLAD over exactly FEATURES, so database and query globals aggregate the same keypoints
GLOBAL = GlobalConfig(name="vlad", num_clusters=16, local="sift", local_max_keypoints=2048, resize_max=800)
POSE = PoseConfig(max_reproj_error=8.0)
MAX_TRIANGULATION_ERROR_PX = 2.0


def triangulate_tracks(rec: pycolmap.Reconstruction, image_ids: list[int], features: dict, matcher) -> int:
    """Match every database pair, merge matches into tracks (union-find), DLT-triangulate each
    track from the ground-truth poses and keep it where every observation reprojects within
    MAX_TRIANGULATION_ERROR_PX. Returns the number of 3D points added."""
    parent: dict[tuple[int, int], tuple[int, int]] = {}

    def find(a):
        while parent.setdefault(a, a) != a:
            parent[a] = parent[parent[a]]
            a = parent[a]
        return a

    names = {i: rec.image(i).name for i in image_ids}
    for a in range(len(image_ids)):
        for b in range(a + 1, len(image_ids)):
            ia, ib = image_ids[a], image_ids[b]
            for k0, k1 in matcher.match(features[names[ia]], features[names[ib]]):
                parent[find((ia, int(k0)))] = find((ib, int(k1)))
    tracks: dict[tuple[int, int], list[tuple[int, int]]] = {}
    for node in list(parent):
        tracks.setdefault(find(node), []).append(node)

    added = 0
    for obs in tracks.values():
        if len(obs) < 2 or len({i for i, _ in obs}) != len(obs):  # one keypoint per image
            continue
        rows = []
        for image_id, k in obs:
            image = rec.image(image_id)
            xy = rec.camera(image.camera_id).cam_from_img(features[image.name].keypoints[k][None])[0]
            P = image.cam_from_world().matrix()  # [3 x 4], normalized camera
            rows += [xy[0] * P[2] - P[0], xy[1] * P[2] - P[1]]
        X = np.linalg.svd(np.array(rows))[2][-1]
        X = X[:3] / X[3]
        ok = True
        for image_id, k in obs:
            image = rec.image(image_id)
            pc = image.cam_from_world() * X
            px = rec.camera(image.camera_id).img_from_cam(pc[None])[0]
            ok &= pc[2] > 0 and np.linalg.norm(px - features[image.name].keypoints[k]) < MAX_TRIANGULATION_ERROR_PX
        if not ok:
            continue
        track = pycolmap.Track()
        for image_id, k in obs:
            track.add_element(image_id, k)
        rec.add_point3D(X, track, np.zeros(3, np.uint8))
        added += 1
    return added


@pytest.fixture(scope="module")
def fountain(strecha_root):
    cameras = dict(scene_cameras(strecha_root / "fountain-P11"))
    extractor = get_extractor(FEATURES)
    images = {n: read_image(strecha_root / "fountain-P11" / "images" / n) for n in [*DATABASE, QUERY]}
    features = {n: extractor.extract(images[n]) for n in DATABASE}
    rec = pycolmap.Reconstruction()
    ids = [add_posed_image(rec, n, cameras[n].colmap_camera(), cameras[n].cam_from_world(), features[n].keypoints)
           for n in DATABASE]
    matcher = get_matcher(MatcherConfig(name="mnn", ratio=0.8))
    num_points = triangulate_tracks(rec, ids, features, matcher)
    assert num_points > 1000, num_points
    global_extractor = get_global_extractor(GLOBAL).fit(local=[features[n] for n in DATABASE])
    globals_ = {n: global_extractor.extract(images[n], features[n]) for n in DATABASE}
    query_local = extractor.extract(images[QUERY])
    return {
        "rec": rec, "features": features, "globals": globals_, "extractor": extractor, "matcher": matcher,
        "global_extractor": global_extractor, "query_image": images[QUERY], "query_local": query_local,
        "query_global": global_extractor.extract(images[QUERY], query_local),
        "camera": cameras[QUERY].colmap_camera(), "truth": cameras[QUERY].cam_from_world(),
    }


def codebook_for(fountain, lambda_: float):
    """The map's codebook for one lambda (built once per module)."""
    cache = fountain.setdefault("codebooks", {})
    if lambda_ not in cache:
        cache[lambda_] = build_codebook_from(fountain["rec"], fountain["features"], fountain["globals"],
                                             FusionConfig(lambda_=lambda_), progress=False, feature=FEATURES,
                                             global_=GLOBAL, global_state=fountain["global_extractor"].state())
    return cache[lambda_]


def assert_accurate(result, truth):
    assert result.localized, result.reason
    dt, dr = pose_error(result.cam_from_world, truth)
    print(f"{result.variant}: {dt * 1000:.1f} mm, {dr:.3f} deg, {result.num_inliers}/{result.num_matches} inliers")
    assert dt < 0.25 and dr < 2.0, (dt, dr)
    return dt, dr


def test_lambda_one_is_local_only_for_both_variants(fountain):
    codebook = codebook_for(fountain, 1.0)
    q = fountain["query_local"]
    # Local-only matching, computed independently: brute-force nearest codebook descriptor.
    db = codebook.descriptors.astype(np.float32)
    d2 = (q.descriptors**2).sum(1)[:, None] - 2 * q.descriptors @ db.T + (db**2).sum(1)[None]
    reference = estimate_pose(q.keypoints, codebook.xyz[d2.argmin(1)], fountain["camera"], POSE)
    assert reference is not None
    index = build_index(codebook.descriptors, IndexConfig(kind="flat"))
    for variant in ("light", "heavy"):
        localizer = Localizer(codebook, config=LocalizerConfig(variant=variant, pose=POSE), index=index)
        result = localizer.localize_features(q, fountain["query_global"], fountain["camera"], QUERY)
        assert result.variant == variant and result.num_matches == len(q)
        assert result.num_inliers == reference.num_inliers
        np.testing.assert_allclose(result.cam_from_world.matrix(), reference.cam_from_world.matrix(), atol=1e-9)
        assert_accurate(result, fountain["truth"])
        assert set(result.timings) >= {"fuse", "search", "pose"}
    assert result.info["retrieved"] in DATABASE


@pytest.mark.parametrize("variant", ["light", "heavy"])
def test_fused_codebook_localizes_real_query(fountain, variant):
    """lambda = 0.5 (the paper's formula): the full path, extraction included."""
    codebook = codebook_for(fountain, 0.5)
    # the encoder the codebook records, with the fixture's already loaded SIFT
    encoder = QueryEncoder.from_codebook(codebook, local_cache={FEATURES: fountain["extractor"]})
    localizer = Localizer(codebook, LocalizerConfig(variant=variant, ratio=0.95, pose=POSE), encoder=encoder)
    if variant == "light":
        result = localizer.localize(fountain["query_image"], fountain["camera"], QUERY)
        assert {"extract", "global", "fuse", "search", "pose"} <= set(result.timings)
    else:
        result = localizer.localize_features(fountain["query_local"], fountain["query_global"],
                                             fountain["camera"], QUERY)
        # Its nearest database image by VLAD is one of the two neighbours of image 4.
        assert result.info["retrieved"] in ("0003.jpg", "0005.jpg"), result.info
        assert "retrieval" in result.timings
    assert_accurate(result, fountain["truth"])
    assert result.num_inliers >= 50


@pytest.mark.parametrize("variant", ["light", "heavy"])
def test_covisibility_vote_keeps_the_inliers(fountain, variant):
    """The vote drops matches before RANSAC, not the pose: the filtered matches still give an
    accurate pose, the unfiltered count is still reported, diagnostics follow the same path."""
    codebook = codebook_for(fountain, 0.5)
    visibility = PointVisibility.from_reconstruction(fountain["rec"], codebook.point_ids, codebook.db_image_names)
    assert len(visibility.images) == int(codebook.counts.sum())  # one image per observation
    config = LocalizerConfig(variant=variant, pose=POSE, covisibility=CovisibilityFilterConfig(top_images=2))
    plain = Localizer(codebook, config=LocalizerConfig(variant=variant, pose=POSE))
    voted = Localizer(codebook, config=config, index=plain.index, visibility=visibility)
    args = fountain["query_local"], fountain["query_global"], fountain["camera"], QUERY
    result = voted.localize_features(*args)
    assert_accurate(result, fountain["truth"])
    kept = result.info["covisibility_kept"]
    assert 50 <= kept < result.num_matches == plain.localize_features(*args).num_matches
    assert len(voted.matches(*args)[0]) == kept  # diagnostics take the localization's path
    with pytest.raises(ConfigError, match="records no map model"):
        Localizer(codebook, config=config)  # built in memory: no model recorded, none passed
    with pytest.raises(ShapeError, match="does not belong"):
        Localizer(codebook, config=config, visibility=PointVisibility(np.zeros(2, np.int64), np.zeros(0), 4))


def test_hloc_baseline_localizes_real_query(fountain, tmp_path):
    store = FeatureStore(tmp_path / "features")
    for name, f in fountain["features"].items():
        store.put(name, f)
    db_global = np.stack([fountain["globals"][n] for n in DATABASE])
    hloc = HierarchicalLocalizer(fountain["rec"], store, db_global, DATABASE, matcher=fountain["matcher"],
                                 config=HierarchicalConfig(num_retrieved=2, pose=POSE))
    result = hloc.localize_features(fountain["query_local"], fountain["query_global"], fountain["camera"], QUERY)
    assert set(result.info["retrieved"]) == {"0003.jpg", "0005.jpg"}
    assert_accurate(result, fountain["truth"])
    assert result.variant == "hloc" and result.num_inliers >= 50
    with pytest.raises(UnknownNameError):
        HierarchicalLocalizer(fountain["rec"], store, db_global, ["0000.jpg", *DATABASE[1:]],
                              matcher=fountain["matcher"])
    # Features that are not the ones the map's observations index are refused, not matched.
    f = fountain["features"]["0003.jpg"]
    store.put("0003.jpg", LocalFeatures(f.keypoints[:100], f.descriptors[:100], f.scores[:100], f.image_size))
    hloc = HierarchicalLocalizer(fountain["rec"], store, db_global, DATABASE, matcher=fountain["matcher"],
                                 config=HierarchicalConfig(num_retrieved=2, pose=POSE))
    with pytest.raises(ShapeError, match="do not belong together"):
        hloc.localize_features(fountain["query_local"], fountain["query_global"], fountain["camera"], QUERY)


def test_failures_and_bad_input(fountain):
    codebook = codebook_for(fountain, 0.5)
    localizer = Localizer(codebook, config=LocalizerConfig(variant="light", pose=POSE))
    q, g, camera = fountain["query_local"], fountain["query_global"], fountain["camera"]
    few = LocalFeatures(q.keypoints[:8], q.descriptors[:8], q.scores[:8], q.image_size)
    result = localizer.localize_features(few, g, camera, QUERY)
    assert not result.localized and result.cam_from_world is None and "too few" in result.reason
    empty = LocalFeatures(q.keypoints[:0], q.descriptors[:0], q.scores[:0], q.image_size)
    assert "no keypoints" in localizer.localize_features(empty, g, camera, QUERY).reason

    other_dim = LocalFeatures(q.keypoints, q.descriptors[:, :64].copy(), q.scores, q.image_size)
    with pytest.raises(ShapeError, match="dimension 64"):
        localizer.localize_features(other_dim, g, camera, QUERY)
    with pytest.raises(ShapeError):
        localizer.localize_features(q, g[:100], camera, QUERY)
    nan = q.descriptors.copy()
    nan[3, 5] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        localizer.localize_features(LocalFeatures(q.keypoints, nan, q.scores, q.image_size), g, camera, QUERY)
    with pytest.raises(ShapeError, match="NaN"):
        localizer.localize_features(q, np.full_like(g, np.nan), camera, QUERY)
    with pytest.raises(UnknownNameError):
        LocalizerConfig(variant="medium")

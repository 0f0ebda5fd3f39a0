"""The reference codebook on a small real model: three fountain-P11 database images with their
ground-truth cameras, pycolmap SIFT, mutual-NN matches, DLT triangulation (tracks of 2 and 3
views), VLAD global descriptors fitted on those images. Checked against brute-force loops."""
from __future__ import annotations

import logging

import numpy as np
import pycolmap
import pytest

from fuseloc.core.codebook import Codebook, CodebookError
from fuseloc.core.errors import FormatError, ShapeError
from fuseloc.core.features import FeatureConfig, LocalFeatures
from fuseloc.core.geometry import project
from fuseloc.pipeline.codebook import (
    build_codebook,
    build_codebook_from,
    codebook_fuser,
    iter_fused_observations,
    observations_by_image,
)
from fuseloc.pipeline.features.registry import default_config, get_extractor
from fuseloc.pipeline.fusion import (
    Fuser,
    FusionConfig,
    TruncationConfig,
    make_truncation,
)
from fuseloc.pipeline.global_features.base import GlobalConfig
from fuseloc.pipeline.global_features.registry import get_global_extractor
from fuseloc.pipeline.matchers import MatcherConfig, MutualNearestNeighbour
from fuseloc.storage.codebook_file import (
    load_codebook,
    read_global_descriptors,
    save_codebook,
    write_global_descriptors,
)
from fuseloc.storage.colmap import add_posed_image, write_model
from fuseloc.storage.feature_store import FeatureStore
from fuseloc.storage.images import read_image
from fuseloc.storage.strecha import read_strecha_camera

NAMES = ["0000.jpg", "0002.jpg", "0003.jpg"]  # database images (i % 3 != 1)
HUB = "0002.jpg"  # tracks are chained through the middle image: 2 or 3 views each


def _triangulate(P: list[np.ndarray], xy: list[np.ndarray]) -> np.ndarray:
    """Linear (DLT) triangulation of one point from `[3 x 4]` projections and pixels."""
    A = np.concatenate([[x * p[2] - p[0], y * p[2] - p[1]] for p, (x, y) in zip(P, xy)])
    X = np.linalg.svd(A)[2][-1]
    return X[:3] / X[3]


@pytest.fixture(scope="module")
def scene(strecha_root):
    root = strecha_root / "fountain-P11"
    extractor = get_extractor(default_config("sift", max_keypoints=512, resize_max=640))
    feats = {n: extractor.extract(read_image(root / "images" / n)) for n in NAMES}
    cams = {n: read_strecha_camera(root / "gt_dense_cameras" / f"{n}.camera") for n in NAMES}

    rec = pycolmap.Reconstruction()
    ids = {n: add_posed_image(rec, n, cams[n].colmap_camera(), cams[n].cam_from_world(), feats[n].keypoints)
           for n in NAMES}
    proj = {}
    for n in NAMES:
        image = rec.image(ids[n])
        proj[n] = rec.camera(image.camera_id).calibration_matrix() @ image.cam_from_world().matrix()

    matcher = MutualNearestNeighbour(MatcherConfig(ratio=0.8))
    tracks: dict[int, dict[str, int]] = {}
    for other in NAMES:
        if other != HUB:
            for i, j in matcher.match(feats[HUB], feats[other]):
                tracks.setdefault(int(i), {HUB: int(i)})[other] = int(j)
    for obs in tracks.values():
        X = _triangulate([proj[n] for n in obs], [feats[n].keypoints[k] for n, k in obs.items()])
        consistent = True
        for n, k in obs.items():
            image = rec.image(ids[n])
            pix, depth = project(rec.camera(image.camera_id), image.cam_from_world(), X[None])
            consistent &= bool(depth[0] > 0 and np.linalg.norm(pix[0] - feats[n].keypoints[k]) < 2.0)
        if consistent:  # wrong matches do not triangulate consistently with the true cameras
            track = pycolmap.Track()
            for n, k in obs.items():
                track.add_element(ids[n], k)
            rec.add_point3D(X, track)

    lengths = [p.track.length() for p in rec.points3D.values()]
    assert rec.num_points3D() > 100 and {2, 3} <= set(lengths), "a real model with mixed track lengths"

    vlad = get_global_extractor(GlobalConfig(name="vlad", num_clusters=8, local="sift")).fit(local=feats.values())
    globals_ = {n: vlad.extract(None, local=feats[n]) for n in NAMES}
    return {"rec": rec, "feats": feats, "globals": globals_, "vlad_state": vlad.state()}


def brute_force_means(rec, feats, globals_, lam, truncation):
    """Per point, the float64 mean over its track of lam * local + (1 - lam) * trunc(global)."""
    means = {}
    for pid, point in rec.points3D.items():
        acc = []
        for el in point.track.elements:
            name = rec.image(el.image_id).name
            local = feats[name].descriptors[el.point2D_idx].astype(np.float64)
            acc.append(lam * local + (1 - lam) * truncation.apply(globals_[name]).astype(np.float64))
        means[pid] = np.mean(acc, axis=0)
    return means


def test_codebook_equals_brute_force(scene):
    rec, feats, globals_ = scene["rec"], scene["feats"], scene["globals"]
    config = FusionConfig(lambda_=0.3)
    cb = build_codebook_from(rec, feats, globals_, config, progress=False,
                             feature=FeatureConfig("sift", 512, 640), global_state=scene["vlad_state"])
    P, D, G = rec.num_points3D(), 128, 8 * 128
    assert cb.num_points == P and cb.dim == D and cb.db_global.shape == (3, G)
    assert np.array_equal(cb.point_ids, sorted(rec.point3D_ids()))
    assert cb.counts.dtype == np.int32 and cb.descriptors.dtype == np.float16 and cb.xyz.dtype == np.float64

    truncation = make_truncation(TruncationConfig("random-0"), G, D)
    expected = brute_force_means(rec, feats, globals_, 0.3, truncation)
    for row, pid in enumerate(cb.point_ids):
        point = rec.point3D(int(pid))
        assert cb.counts[row] == point.track.length()
        assert np.array_equal(cb.xyz[row], point.xyz)
        np.testing.assert_allclose(cb.mean_descriptors()[row], expected[int(pid)], atol=1e-6)
    # fp16 storage: the float32 mean rounded to half precision (relative 2^-11, subnormals 2^-24)
    np.testing.assert_allclose(cb.descriptors.astype(np.float32), cb.sums / cb.counts[:, None],
                               rtol=2.0**-11, atol=2.0**-24)
    assert np.array_equal(cb.descriptors, (cb.sums / cb.counts[:, None]).astype(np.float16))

    assert cb.db_image_names.tolist() == NAMES  # pycolmap image-id order
    assert np.array_equal(cb.db_global, np.stack([globals_[n] for n in NAMES]))
    assert cb.meta["fusion"] == config.to_dict() and cb.meta["truncation"]["name"] == "random-0"
    assert cb.meta["num_observations"] == sum(p.track.length() for p in rec.points3D.values())
    assert cb.meta["local_features"]["tag"] == "sift-k512-r640"
    assert np.array_equal(cb.global_state["vlad_centroids"], scene["vlad_state"]["vlad_centroids"])


def test_vanilla_codebook_is_the_mean_of_local_descriptors(scene):
    rec, feats, globals_ = scene["rec"], scene["feats"], scene["globals"]
    cb = build_codebook_from(rec, feats, globals_, FusionConfig(lambda_=1.0), progress=False)
    other_globals = {n: np.roll(g, 5) for n, g in globals_.items()}
    cb2 = build_codebook_from(rec, feats, other_globals, FusionConfig(lambda_=1.0), progress=False)
    assert np.array_equal(cb.sums, cb2.sums), "lambda = 1 ignores the global descriptors"
    for row, pid in enumerate(cb.point_ids):
        elements = rec.point3D(int(pid)).track.elements
        local = [feats[rec.image(e.image_id).name].descriptors[e.point2D_idx] for e in elements]
        np.testing.assert_allclose(cb.mean_descriptors()[row], np.mean(local, axis=0), atol=1e-6)


def test_fused_observation_blocks(scene):
    rec, feats, globals_ = scene["rec"], scene["feats"], scene["globals"]
    config = FusionConfig(lambda_=0.5, global_scale="unit", normalize="after")
    fuser = Fuser(config, make_truncation(config.truncation, 1024, 128))
    blocks = list(iter_fused_observations(rec, feats, globals_, fuser, block_size=50))
    assert all(1 <= len(b) <= 50 for b in blocks) and all(len(b) == 50 for b in blocks[:-1])
    seen = [(int(p), int(i)) for b in blocks for p, i in zip(b.point_ids, b.image_ids)]
    expected = [(pid, el.image_id) for pid, pt in rec.points3D.items() for el in pt.track.elements]
    assert len(seen) == len(set(seen)) and set(seen) == set(expected)
    by_obs = {(pid, el.image_id): el.point2D_idx for pid, pt in rec.points3D.items() for el in pt.track.elements}
    for b in blocks[:3]:
        for p, i, d in zip(b.point_ids, b.image_ids, b.descriptors):
            name = rec.image(int(i)).name
            local = feats[name].descriptors[by_obs[(int(p), int(i))]][None]
            assert np.array_equal(d, fuser(local, globals_[name])[0])
    # the block size does not change the result
    small = build_codebook_from(rec, feats, globals_, config, block_size=7, progress=False)
    large = build_codebook_from(rec, feats, globals_, config, progress=False)
    np.testing.assert_allclose(small.sums, large.sums, atol=1e-6)
    assert np.array_equal(small.counts, large.counts)


def test_save_load_round_trip_and_query_side(scene, tmp_path, caplog):
    rec, feats, globals_ = scene["rec"], scene["feats"], scene["globals"]
    config = FusionConfig(lambda_=0.4, truncation=TruncationConfig("pca"), global_scale="unit")
    with caplog.at_level(logging.WARNING):  # 3 database images: only 2 principal directions
        cb = build_codebook_from(rec, feats, globals_, config, progress=False, global_state=scene["vlad_state"],
                                 global_=GlobalConfig(name="vlad", num_clusters=8, local="sift"))
    assert "only 2 directions of variance" in caplog.text
    path = save_codebook(cb, tmp_path / "map" / "codebook.npz")
    save_codebook(cb, path)  # overwriting is atomic too
    assert sorted(p.name for p in path.parent.iterdir()) == ["codebook.npz"], "no temporary files left"
    back = load_codebook(path)
    for name in ("point_ids", "xyz", "descriptors", "sums", "counts", "db_image_names", "db_global"):
        a, b = getattr(cb, name), getattr(back, name)
        assert a.dtype == b.dtype and np.array_equal(a, b), name
    assert back.meta == cb.meta
    assert cb.truncation_state.keys() == back.truncation_state.keys()
    assert all(np.array_equal(cb.truncation_state[k], back.truncation_state[k]) for k in cb.truncation_state)
    assert np.array_equal(back.global_state["vlad_centroids"], scene["vlad_state"]["vlad_centroids"])

    # the query side rebuilds exactly the transform the map was built with
    fuser = codebook_fuser(back)
    assert fuser.config == config and fuser.truncation.name == "pca"
    query = feats["0003.jpg"].descriptors[:20]
    built_with = Fuser(config, make_truncation(config.truncation, 1024, 128).fit(cb.db_global))
    assert np.array_equal(fuser(query, globals_["0000.jpg"]), built_with(query, globals_["0000.jpg"]))


def test_build_codebook_stage(scene, tmp_path):
    rec, feats, globals_ = scene["rec"], scene["feats"], scene["globals"]
    model = write_model(rec, tmp_path / "model")
    store = FeatureStore(tmp_path / "sift-k512-r640")
    for name, f in feats.items():
        store.put(name, f)
    gpath = write_global_descriptors(tmp_path / "global.npz", NAMES, np.stack([globals_[n] for n in NAMES]),
                                     meta={"name": "vlad", "tag": "vlad-sift-8"}, state=scene["vlad_state"])
    config = FusionConfig(lambda_=0.5)
    out = build_codebook(model, store.root, gpath, config, tmp_path / "codebook.npz", progress=False)
    assert out == tmp_path / "codebook.npz"
    cb = load_codebook(out)
    direct = build_codebook_from(rec, feats, globals_, config, progress=False)
    assert np.array_equal(cb.sums, direct.sums) and np.array_equal(cb.point_ids, direct.point_ids)
    # what is known is recorded (the map model, the feature store); the descriptors' configs
    # were not given, so the query encoder will ask for them instead of guessing
    assert cb.meta["local_features"] == {"model": str(model.resolve()), "store": str(store.root.resolve())}
    assert cb.meta["global_descriptor"] == {}
    assert np.array_equal(cb.global_state["vlad_centroids"], scene["vlad_state"]["vlad_centroids"])
    # the plain name -> vector npz is accepted too
    np.savez(tmp_path / "plain.npz", **globals_)
    plain = read_global_descriptors(tmp_path / "plain.npz")
    assert plain.names == NAMES and np.array_equal(plain.as_dict()[HUB], globals_[HUB])


def test_input_errors(scene):
    rec, feats, globals_ = scene["rec"], scene["feats"], scene["globals"]
    config = FusionConfig()
    with pytest.raises(CodebookError, match="no 3D points"):
        build_codebook_from(pycolmap.Reconstruction(), feats, globals_, config)

    lonely = pycolmap.Reconstruction(rec)
    pid = lonely.add_point3D(np.zeros(3), pycolmap.Track())
    with pytest.raises(CodebookError, match=f"3D point {pid} has no observations"):
        build_codebook_from(lonely, feats, globals_, config)

    with pytest.raises(ShapeError, match="local descriptors 128"):
        build_codebook_from(rec, feats, globals_, config, truncation=make_truncation(config.truncation, 1024, 64))
    with pytest.raises(ShapeError, match="global descriptors have 1024"):
        build_codebook_from(rec, feats, globals_, config, truncation=make_truncation(config.truncation, 512, 128))

    f = feats["0003.jpg"]
    half = dict(feats, **{"0003.jpg": LocalFeatures(f.keypoints, f.descriptors[:, :64], f.scores, f.image_size)})
    with pytest.raises(ShapeError, match="0003.jpg: local descriptors have dimension 64"):
        build_codebook_from(rec, half, globals_, config)

    nan = dict(globals_, **{"0002.jpg": globals_["0002.jpg"].copy()})
    nan["0002.jpg"][7] = np.nan
    with pytest.raises(ShapeError, match="global descriptor of 0002.jpg: contains NaN"):
        build_codebook_from(rec, feats, nan, config)
    with pytest.raises(CodebookError, match="no global descriptor for database image 0000.jpg"):
        build_codebook_from(rec, feats, {n: globals_[n] for n in NAMES[1:]}, config)
    with pytest.raises(CodebookError, match="no local features for database image 0000.jpg"):
        build_codebook_from(rec, {n: feats[n] for n in NAMES[1:]}, globals_, config)

    # features that are not the model's: keypoints moved by half a pixel, or too few keypoints
    shifted = dict(feats, **{HUB: LocalFeatures(feats[HUB].keypoints + 0.5, feats[HUB].descriptors,
                                                feats[HUB].scores, feats[HUB].image_size)})
    with pytest.raises(CodebookError, match="features and model do not match"):
        build_codebook_from(rec, shifted, globals_, config)
    assert build_codebook_from(rec, shifted, globals_, config, keypoint_tolerance_px=None, progress=False).num_points
    n = int(observations_by_image(rec)[rec.find_image_with_name(HUB).image_id].point2D_idxs.max())
    few = dict(feats, **{HUB: LocalFeatures(f.keypoints[:n], f.descriptors[:n], f.scores[:n], f.image_size)})
    with pytest.raises(CodebookError, match=f"observes keypoint {n}"):
        build_codebook_from(rec, few, globals_, config)


def test_file_errors(tmp_path, scene):
    bad = tmp_path / "bad.npz"
    bad.write_text("not a zip")
    with pytest.raises(FormatError, match="bad.npz"):
        load_codebook(bad)
    with pytest.raises(FormatError, match="no such file"):
        load_codebook(tmp_path / "missing.npz")
    np.savez(tmp_path / "partial.npz", point_ids=np.arange(3))
    with pytest.raises(FormatError, match="missing arrays"):
        load_codebook(tmp_path / "partial.npz")

    cb = build_codebook_from(scene["rec"], scene["feats"], scene["globals"], FusionConfig(), progress=False)
    arrays = {k: getattr(cb, k) for k in ("point_ids", "xyz", "descriptors", "sums", "db_image_names", "db_global")}
    np.savez(tmp_path / "short.npz", **arrays, counts=cb.counts[:-1], meta=np.array(['{"format": "fuseloc-codebook", "version": 1}']))
    with pytest.raises(FormatError, match="inconsistent codebook: counts"):
        load_codebook(tmp_path / "short.npz")
    with pytest.raises(ShapeError, match="descriptors: expected float16"):
        Codebook(**{**arrays, "descriptors": cb.descriptors.astype(np.float32)}, counts=cb.counts)

    g = np.ones((2, 4), np.float32)
    g[1, 2] = np.inf
    write_global_descriptors(tmp_path / "g.npz", ["a.jpg", "b.jpg"], g)
    with pytest.raises(FormatError, match="global descriptor of b.jpg contains NaN"):
        read_global_descriptors(tmp_path / "g.npz")

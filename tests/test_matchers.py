"""2D-2D matchers on a real fountain-P11 pair, checked against the ground-truth epipolar geometry."""
from __future__ import annotations

import numpy as np
import pytest

from fuseloc.core.errors import ShapeError, UnknownNameError
from fuseloc.pipeline.features import FeatureConfig, LocalFeatures, get_extractor
from fuseloc.pipeline.matchers import (
    LIGHTGLUE_WEIGHTS,
    LightGlueMatcher,
    MatcherConfig,
    get_matcher,
)
from fuseloc.storage.images import read_image
from fuseloc.storage.strecha import read_strecha_camera

PAIR = ("0000", "0001")


def fundamental_from_gt(scene, a: str, b: str) -> np.ndarray:
    """F with x_b^T F x_a = 0, from x ~ K R^T (X - C) (K in Strecha's pixel convention)."""
    cam0 = read_strecha_camera(scene / "gt_dense_cameras" / f"{a}.jpg.camera")
    cam1 = read_strecha_camera(scene / "gt_dense_cameras" / f"{b}.jpg.camera")
    (K0, R0, C0), (K1, R1, C1) = (cam0.K, cam0.R, cam0.C), (cam1.K, cam1.R, cam1.C)
    R = R1.T @ R0  # cam1_from_cam0
    t = R1.T @ (C0 - C1)
    t_cross = np.array([[0, -t[2], t[1]], [t[2], 0, -t[0]], [-t[1], t[0], 0]])
    return np.linalg.inv(K1).T @ t_cross @ R @ np.linalg.inv(K0)


def sampson_error(F: np.ndarray, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """`[M]` first-order geometric distance (pixels) of correspondences `[M x 2]` to F."""
    h0 = np.c_[x0, np.ones(len(x0))]
    h1 = np.c_[x1, np.ones(len(x1))]
    Fx0, Ftx1 = h0 @ F.T, h1 @ F
    num = np.sum(h1 * Fx0, axis=1) ** 2
    return np.sqrt(num / (Fx0[:, 0] ** 2 + Fx0[:, 1] ** 2 + Ftx1[:, 0] ** 2 + Ftx1[:, 1] ** 2))


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def scene(strecha_root):
    return strecha_root / "fountain-P11"


@pytest.fixture(scope="module")
def pair_features(scene):
    cache = {}

    def get(name: str) -> tuple[LocalFeatures, LocalFeatures]:
        if name not in cache:
            extractor = get_extractor(FeatureConfig(name, max_keypoints=512, resize_max=512))
            cache[name] = tuple(extractor.extract(read_image(scene / "images" / f"{i}.jpg")) for i in PAIR)
        return cache[name]

    return get


@pytest.fixture(scope="module")
def lightglue() -> LightGlueMatcher:
    """One matcher for the module: it loads each feature's network once (47 MB checkpoints)."""
    return get_matcher(MatcherConfig("lightglue"))


def check_epipolar(matches, f0, f1, F, min_matches):
    assert matches.dtype == np.int64 and matches.ndim == 2 and matches.shape[1] == 2
    assert len(matches) >= min_matches
    assert matches[:, 0].max() < len(f0) and matches[:, 1].max() < len(f1) and matches.min() >= 0
    assert len(np.unique(matches[:, 0])) == len(matches) and len(np.unique(matches[:, 1])) == len(matches)
    err = sampson_error(F, f0.keypoints[matches[:, 0]], f1.keypoints[matches[:, 1]])
    # 4 px at 3072 x 2048 is under one pixel of the 512 px images the features came from
    assert np.mean(err < 4.0) > 0.85, np.mean(err < 4.0)
    assert np.median(err) < 2.0
    # the check can fail: the same keypoints paired at random are almost never consistent with F
    shuffled = np.random.default_rng(0).permutation(matches[:, 1])
    assert np.mean(sampson_error(F, f0.keypoints[matches[:, 0]], f1.keypoints[shuffled]) < 4.0) < 0.3


@pytest.mark.parametrize("feature", ["sift", "aliked-n16"])
def test_mnn_agrees_with_ground_truth_geometry(feature, pair_features, scene):
    f0, f1 = pair_features(feature)
    matches = get_matcher(MatcherConfig("mnn", ratio=0.8)).match(f0, f1)
    check_epipolar(matches, f0, f1, fundamental_from_gt(scene, *PAIR), min_matches=150)
    assert np.all(np.diff(matches[:, 0]) > 0)
    # a looser ratio keeps more matches, and turning it off more still
    loose = get_matcher(MatcherConfig("mnn", ratio=0.95)).match(f0, f1)
    plain = get_matcher(MatcherConfig("mnn", ratio=None)).match(f0, f1)
    assert len(matches) < len(loose) < len(plain)
    assert set(map(tuple, matches)) <= set(map(tuple, plain))


def test_lightglue_agrees_with_ground_truth_geometry(pair_features, scene, lightglue):
    f0, f1 = pair_features("aliked-n16")
    matches = lightglue.match(f0, f1)  # weights picked from meta["feature"]
    check_epipolar(matches, f0, f1, fundamental_from_gt(scene, *PAIR), min_matches=200)
    assert np.all(np.diff(matches[:, 0]) > 0)


@pytest.mark.parametrize("feature", sorted(LIGHTGLUE_WEIGHTS))
def test_every_shipped_lightglue_loads(feature, lightglue):
    model = lightglue._model(feature)
    assert not model.training and model.conf.input_dim == get_extractor_dim(feature)


def get_extractor_dim(feature: str) -> int:
    from fuseloc.pipeline.features import FEATURES

    return FEATURES[feature].dim


def _unit(x: np.ndarray) -> np.ndarray:
    return (x / np.linalg.norm(x, axis=1, keepdims=True)).astype(np.float32)


def _features(desc: np.ndarray, feature: str = "aliked-n16") -> LocalFeatures:
    n = len(desc)
    return LocalFeatures(np.zeros((n, 2), np.float32), desc, np.zeros(n, np.float32), (10, 10), {"feature": feature})


def test_mnn_logic():
    rng = np.random.default_rng(0)
    d0 = _unit(rng.normal(size=(300, 32)))
    perm = rng.permutation(300)
    d1 = _unit(d0[perm] + 0.05 * rng.normal(size=(300, 32)))
    matcher = get_matcher(MatcherConfig("mnn"))
    matcher.chunk = 64  # exercise the chunked column maxima
    m = matcher.match(_features(d0), _features(d1))
    assert len(m) == 300 and np.array_equal(perm[m[:, 1]], m[:, 0])
    # a near-duplicate in image 1 makes that match ambiguous: the ratio test drops it
    d1_dup = np.vstack([d1, _unit(d1[:1] + 1e-3)])
    m = matcher.match(_features(d0), _features(d1_dup))
    assert perm[0] not in m[:, 0] and len(m) == 299
    # a distance cap
    assert len(get_matcher(MatcherConfig("mnn", ratio=None, max_distance=0.01)).match(_features(d0), _features(d1))) == 0
    # one candidate: no second neighbour, the ratio test passes
    assert get_matcher(MatcherConfig("mnn")).match(_features(d0[:1]), _features(d0[:1])).tolist() == [[0, 0]]
    empty = _features(np.zeros((0, 32), np.float32))
    assert get_matcher(MatcherConfig("mnn")).match(empty, _features(d1)).shape == (0, 2)
    with pytest.raises(ShapeError, match="32 vs 16"):
        get_matcher(MatcherConfig("mnn")).match(_features(d0), _features(_unit(rng.normal(size=(5, 16)))))


def test_bad_matcher_names():
    with pytest.raises(UnknownNameError, match="matcher 'superglue'"):
        get_matcher(MatcherConfig("superglue"))
    with pytest.raises(UnknownNameError, match="LightGlue.*'sift'.*aliked-n16"):
        get_matcher(MatcherConfig("lightglue", features="sift"))
    d = _unit(np.random.default_rng(1).normal(size=(4, 128)))
    with pytest.raises(UnknownNameError, match="MatcherConfig.features"):
        get_matcher(MatcherConfig("lightglue")).match(_features(d, ""), _features(d, ""))

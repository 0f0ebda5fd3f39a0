"""Local feature extractors on real Strecha photographs, and the feature store / stage function."""
from __future__ import annotations

import os

import numpy as np
import pytest
import torch
from scipy.spatial import cKDTree

from fuseloc.core.errors import (
    FormatError,
    ImageReadError,
    MissingDependencyError,
    UnknownNameError,
)
from fuseloc.pipeline.features import (
    FEATURES,
    FeatureConfig,
    LocalFeatures,
    default_config,
    get_extractor,
)
from fuseloc.pipeline.features.extract import extract_features, feature_store_path
from fuseloc.pipeline.features.resize import resize_max_side
from fuseloc.pipeline.features.weights import ShippedWeights
from fuseloc.storage.feature_store import (
    FeatureStore,
    InvalidImageNameError,
    MissingFeaturesError,
)
from fuseloc.storage.images import read_image

# Small budgets: the CPU is shared and the whole file must stay well under a minute.
RESIZE, KEYPOINTS = 512, 256


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def image(strecha_image) -> np.ndarray:
    return read_image(strecha_image)  # 3072 x 2048, read once


@pytest.fixture(scope="module")
def extractors():
    cache = {}

    def get(name: str, **kw):
        key = (name, tuple(sorted(kw.items())))
        if key not in cache:
            cache[key] = get_extractor(FeatureConfig(name, **{"max_keypoints": KEYPOINTS, "resize_max": RESIZE, **kw}))
        return cache[key]

    return get


@pytest.mark.parametrize("name", sorted(FEATURES))
def test_extractor_on_real_image(name, image, extractors):
    extractor = extractors(name)
    first = extractor.extract(image)
    h, w = image.shape[:2]
    assert first.image_size == (w, h)
    assert 0.5 * KEYPOINTS <= len(first) <= KEYPOINTS  # capped (SIFT's duplicate orientations too)
    assert first.keypoints.dtype == first.descriptors.dtype == first.scores.dtype == np.float32
    assert first.descriptors.shape == (len(first), FEATURES[name].dim) and extractor.dim == FEATURES[name].dim
    np.testing.assert_allclose(np.linalg.norm(first.descriptors, axis=1), 1.0, atol=1e-5)
    # original-image pixels, COLMAP convention: the image spans [0, W] x [0, H]
    assert first.keypoints.min() >= 0 and np.all(first.keypoints.max(0) <= [w, h])
    assert first.keypoints[:, 0].max() > w / 2 and first.keypoints[:, 1].max() > h / 2  # not left at 640 px scale
    assert np.all(np.diff(first.scores) <= 0)  # sorted by score
    assert first.meta["feature"] == name
    again = extractor.extract(image)
    np.testing.assert_array_equal(first.keypoints, again.keypoints)
    np.testing.assert_array_equal(first.descriptors, again.descriptors)
    np.testing.assert_array_equal(first.scores, again.scores)


def test_batch_matches_single_images(image, extractors):
    extractor = extractors("xfeat", resize_max=320)
    small, _ = resize_max_side(image, 256)  # a second size: the batch groups images by size
    single = [extractor.extract(image), extractor.extract(small)]
    batch = extractor.extract_batch([image, small, image])
    for got, want in zip(batch, [single[0], single[1], single[0]]):
        assert got.image_size == want.image_size and len(got) == len(want)
        np.testing.assert_allclose(got.keypoints, want.keypoints, atol=1e-3)
        np.testing.assert_allclose(got.descriptors, want.descriptors, atol=1e-4)


@pytest.mark.parametrize("name", ["sift", "aliked-n16"])
def test_resized_keypoints_map_back_to_full_size(name, image):
    """A 640 x 427 image, extracted as is and after the extractor's own (anisotropic) 2x
    downscale, agrees in original pixels. A forgotten half-pixel shift shows as a ~0.5 px mean
    offset (measured without the +0.5 for ALIKED: 0.5-0.7 px; with it: under 0.2 px)."""
    base, _ = resize_max_side(image, 640)
    full = get_extractor(FeatureConfig(name, max_keypoints=1024, resize_max=640)).extract(base)
    half = get_extractor(FeatureConfig(name, max_keypoints=1024, resize_max=320)).extract(base)
    assert half.image_size == full.image_size == (640, 427)
    dist, idx = cKDTree(full.keypoints).query(half.keypoints)
    close = dist < 2.0
    assert close.mean() > 0.4  # most half-resolution detections reappear at full resolution
    offset = (full.keypoints[idx[close]] - half.keypoints[close]).mean(axis=0)
    assert np.all(np.abs(offset) < 0.35), offset
    assert np.median(dist[close]) < 1.3  # one half-resolution pixel is two of these


def test_unknown_feature_name():
    with pytest.raises(UnknownNameError, match="superpoint.*known: aliked-n16"):
        get_extractor(FeatureConfig("superpoint"))


def test_presets_take_the_table_budget():
    assert default_config("xfeat").max_keypoints == FEATURES["xfeat"].max_keypoints
    assert default_config("disk", max_keypoints=100).max_keypoints == 100
    with pytest.raises(UnknownNameError):
        default_config("nope")


def test_missing_weights(tmp_path):
    with pytest.raises(MissingDependencyError, match="does not exist"):
        get_extractor(FeatureConfig("aliked-n16", weights=str(tmp_path / "missing.pth")))
    with pytest.raises(MissingDependencyError, match="pip install --no-deps no-such-wheel"):
        ShippedWeights("no_such_package_fuseloc", "w.pth", "no-such-wheel").locate()


def test_user_weights_override_the_shipped_ones(tmp_path):
    bad = tmp_path / "other.pth"
    torch.save({"not.a.layer": torch.zeros(3)}, bad)
    with pytest.raises(FormatError, match="other.pth.*do not fit"):
        get_extractor(FeatureConfig("aliked-t16", weights=str(bad)))
    garbage = tmp_path / "garbage.pth"
    garbage.write_bytes(b"not a checkpoint")
    with pytest.raises(FormatError, match="garbage.pth"):
        get_extractor(FeatureConfig("disk", weights=str(garbage)))


def test_unreadable_image(tmp_path):
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8\xff\xe0 definitely not a jpeg")
    with pytest.raises(ImageReadError, match="broken.jpg"):
        read_image(broken)


def _features(n: int, dim: int = 8, seed: int = 0) -> LocalFeatures:
    rng = np.random.default_rng(seed)
    d = rng.normal(size=(n, dim)).astype(np.float32)
    return LocalFeatures(
        keypoints=rng.uniform(0, 100, (n, 2)).astype(np.float32),
        descriptors=d / np.linalg.norm(d, axis=1, keepdims=True),
        scores=np.sort(rng.uniform(size=n).astype(np.float32))[::-1].copy(),
        image_size=(100, 80),
        meta={"feature": "aliked-n16"},
    )


def test_feature_store_round_trip(tmp_path):
    store = FeatureStore(tmp_path / "store")
    assert store.names() == [] and "a.jpg" not in store
    written = {"a.jpg": _features(5), "sub/dir/b.png": _features(0, seed=1), "c.jpg": _features(3, seed=2)}
    for name, f in written.items():
        store.put(name, f)
    assert store.names() == sorted(written) and "sub/dir/b.png" in store and len(store) == 3
    assert (tmp_path / "store" / "sub" / "dir" / "b.png.npz").is_file()
    for name, f in written.items():
        got = store.get(name)
        for key in ("keypoints", "descriptors", "scores"):
            np.testing.assert_array_equal(getattr(got, key), getattr(f, key))
            assert getattr(got, key).dtype == np.float32
        assert got.image_size == (100, 80) and got.meta == {"feature": "aliked-n16"}
    with pytest.raises(MissingFeaturesError, match="nope.jpg"):
        store.get("nope.jpg")
    for bad in ("../escape.jpg", "/abs.jpg", "a/./b.jpg", ""):
        with pytest.raises(InvalidImageNameError):
            store.put(bad, _features(1))


def test_feature_store_rejects_bad_files(tmp_path):
    store = FeatureStore(tmp_path)
    (tmp_path / "trunc.jpg.npz").write_bytes(b"PK\x03\x04 truncated")
    with pytest.raises(FormatError, match="trunc.jpg.npz"):
        store.get("trunc.jpg")
    np.savez(tmp_path / "short.jpg.npz", keypoints=np.zeros((2, 2), np.float32))
    with pytest.raises(FormatError, match="missing arrays"):
        store.get("short.jpg")
    np.savez(tmp_path / "obj.jpg.npz", keypoints=np.array([{"a": 1}], dtype=object),
             descriptors=np.zeros((1, 2)), scores=np.zeros(1), image_size=np.array([1, 1]))
    with pytest.raises(FormatError, match="obj.jpg.npz"):  # allow_pickle=False refuses object arrays
        store.get("obj.jpg")


def test_feature_store_write_is_atomic(tmp_path, monkeypatch):
    """A write that dies half-way leaves the old entry intact and no partial `.npz` behind."""
    store = FeatureStore(tmp_path)
    store.put("x.jpg", _features(4))

    def dying_savez(f, **arrays):
        f.write(b"PK\x03\x04 half a file")
        raise KeyboardInterrupt  # like Ctrl-C in the middle of the write

    monkeypatch.setattr(np, "savez", dying_savez)
    with pytest.raises(KeyboardInterrupt):
        store.put("x.jpg", _features(7, seed=3))
    with pytest.raises(KeyboardInterrupt):
        store.put("y.jpg", _features(7, seed=3))
    monkeypatch.undo()
    assert store.names() == ["x.jpg"] and len(store.get("x.jpg")) == 4
    assert sorted(os.listdir(tmp_path)) == ["x.jpg.npz"]


def test_extract_features_resumes(tmp_path, strecha_root):
    images = tmp_path / "images"
    (images / "sub").mkdir(parents=True)
    src = strecha_root / "fountain-P11" / "images"
    (images / "0000.jpg").symlink_to(src / "0000.jpg")
    (images / "sub" / "0001.jpg").symlink_to(src / "0001.jpg")
    names = ["0000.jpg", "sub/0001.jpg"]
    config = FeatureConfig("xfeat", max_keypoints=64, resize_max=256)

    out = extract_features(images, names, config, tmp_path / "features")
    assert out == feature_store_path(tmp_path / "features", config) and out.name == "xfeat-k64-r256"
    store = FeatureStore(out)
    assert store.names() == sorted(names) and len(store.get("sub/0001.jpg")) > 30

    # a killed run: one image never written, a stray temporary file left behind
    kept = out / "0000.jpg.npz"
    stamp = kept.stat().st_mtime_ns
    (out / "sub" / "0001.jpg.npz").unlink()
    (out / "sub" / ".0001.jpg.npz.abc.tmp").write_bytes(b"partial")
    assert store.names() == ["0000.jpg"]
    assert extract_features(images, names, config, tmp_path / "features") == out
    assert store.names() == sorted(names) and kept.stat().st_mtime_ns == stamp  # only the missing one redone

    extract_features(images, names, config, tmp_path / "features", overwrite=True)
    assert kept.stat().st_mtime_ns != stamp

    (images / "bad.jpg").write_bytes(b"not an image")
    with pytest.raises(ImageReadError, match="bad.jpg"):
        extract_features(images, names + ["bad.jpg"], config, tmp_path / "features")
    assert "bad.jpg" not in store and store.names() == sorted(names)

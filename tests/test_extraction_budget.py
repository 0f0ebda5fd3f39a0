"""The extraction memory budget (pipeline/features/budget.py): batch sizes, tiles and the
resolution cap it implies, the same features where it does not bind, tiles that agree with the
untiled features where it does, and a clear error where it cannot run a network at all.

The memory figures themselves are measured in bench/extraction.py (docs/extraction.md), not here.
"""
from __future__ import annotations

import argparse
import logging

import numpy as np
import pytest
from scipy.spatial import cKDTree

from fuseloc.core.configs import config_from_dict, config_to_dict
from fuseloc.core.errors import ConfigError
from fuseloc.core.features import DEFAULT_MEMORY_BUDGET_MB
from fuseloc.pipeline.features import FEATURES, FeatureConfig, get_extractor
from fuseloc.pipeline.features.budget import (
    BudgetError,
    MemoryCost,
    batch_size,
    capped_size,
    check_budget,
    plan_tiles,
)
from fuseloc.pipeline.features.resize import resize_max_side
from fuseloc.storage.images import read_image

pytestmark = pytest.mark.usefixtures("one_torch_thread")

COST = MemoryCost(fixed_mb=300, mb_per_megapixel=2000, over_budget="tiles")


@pytest.fixture(scope="module")
def image(strecha_image) -> np.ndarray:
    return read_image(strecha_image)  # 3072 x 2048


def test_batch_size_follows_the_budget():
    # 1024 x 683 = 0.7 MP: 1400 MB an image on top of 300 MB
    assert batch_size(COST, None, 683, 1024, most=4) == 4  # unbounded: the extractor's own batch
    assert batch_size(COST, 2048, 683, 1024, most=4) == 1
    assert batch_size(COST, 300 + 2 * 1400 + 1, 683, 1024, most=4) == 2
    assert batch_size(COST, 100_000, 683, 1024, most=4) == 4  # never above the extractor's own
    assert batch_size(COST, 1500, 683, 1024, most=4) == 0  # not even one: tiles


@pytest.mark.parametrize("budget", [700, 1200, 2048])
def test_tiles_partition_the_image_and_each_fits(budget):
    h, w = 2048, 3072
    tiles = plan_tiles(COST, budget, h, w)
    assert len(tiles) > 1
    covered = np.zeros((h, w), np.int32)
    for t in tiles:
        covered[t.cy0 : t.cy1, t.cx0 : t.cx1] += 1
        assert (t.x1 - t.x0) * (t.y1 - t.y0) <= COST.max_pixels(budget)  # each crop within the budget
        assert 0 <= t.x0 <= t.cx0 < t.cx1 <= t.x1 <= w and 0 <= t.y0 <= t.cy0 < t.cy1 <= t.y1 <= h
        assert t.x0 % COST.align == 0 and t.y0 % COST.align == 0  # the whole image's pooling grid
        # the crop reaches `margin` past its core wherever the image goes on
        assert t.cx0 - t.x0 == min(COST.margin, t.cx0) and t.y1 - t.cy1 == min(COST.margin, h - t.cy1)
    assert np.all(covered == 1)  # the cores partition the image: each keypoint has one owner
    smaller = plan_tiles(COST, budget - 200, h, w)
    assert len(smaller) >= len(tiles)  # less memory, more tiles


def test_capped_size_fits():
    cost = MemoryCost(fixed_mb=300, mb_per_megapixel=400, over_budget="cap")
    side = capped_size(cost, 1000, 2048, 3072)
    assert side < 3072 and cost.fixed_mb + cost.image_mb(side * 2048 // 3072, side) <= 1000
    assert capped_size(cost, 100_000, 2048, 3072) == 3072  # never enlarges


def test_budget_too_small_is_a_clear_error():
    with pytest.raises(BudgetError, match=r"200 MB is too small for aliked-n16.*at least \d+ MB"):
        get_extractor(FeatureConfig("aliked-n16", memory_budget_mb=200))
    assert issubclass(BudgetError, ConfigError)  # the CLI reports it and exits non-zero
    check_budget("sift", FEATURES["sift"].memory, None)  # unbounded always runs
    with pytest.raises(BudgetError, match="no tile grid"):
        plan_tiles(COST, COST.fixed_mb + 1, 2048, 3072)


def test_budget_is_how_not_which():
    """The budget does not change a config's identity (stores, map records) and survives JSON."""
    a, b = FeatureConfig("disk"), FeatureConfig("disk", memory_budget_mb=None)
    assert a.memory_budget_mb == DEFAULT_MEMORY_BUDGET_MB and a == b and a.tag == b.tag == "disk-k1024-r1024"
    d = config_to_dict(FeatureConfig("disk", memory_budget_mb=900))
    assert config_from_dict(FeatureConfig, d).memory_budget_mb == 900
    d.pop("memory_budget_mb")  # a record written before the budget existed
    assert config_from_dict(FeatureConfig, d).memory_budget_mb == DEFAULT_MEMORY_BUDGET_MB
    # a killed build resumes under another budget (the shards' content does not depend on it)
    from dataclasses import replace

    from fuseloc.jobs.build import BuildConfig

    build = BuildConfig(feature=FeatureConfig("disk"))
    assert replace(build, feature=FeatureConfig("disk", memory_budget_mb=900)).fingerprint() == build.fingerprint()
    assert replace(build, feature=FeatureConfig("disk", max_keypoints=512)).fingerprint() != build.fingerprint()


def test_memory_budget_flag():
    from fuseloc.jobs.cli_options import add_local_feature_args, feature_overrides

    p = argparse.ArgumentParser()
    add_local_feature_args(p, feature=None, resize_max=None)
    assert "memory_budget_mb" not in feature_overrides(p.parse_args([]))
    assert feature_overrides(p.parse_args(["--memory-budget", "900"]))["memory_budget_mb"] == 900
    assert feature_overrides(p.parse_args(["--memory-budget", "0"]))["memory_budget_mb"] is None
    with pytest.raises(ConfigError, match="--memory-budget"):
        feature_overrides(p.parse_args(["--memory-budget", "-1"]))


def _assert_same(got, want):
    assert got.image_size == want.image_size and len(got) == len(want)
    np.testing.assert_allclose(got.keypoints, want.keypoints, atol=1e-3)
    np.testing.assert_allclose(got.descriptors, want.descriptors, atol=1e-4)
    np.testing.assert_allclose(got.scores, want.scores, atol=1e-5)


def test_same_features_where_the_budget_does_not_bind(image):
    """A budget that only shrinks the batch gives the unbounded features (to float rounding:
    a batch of four and four batches of one run the same convolutions)."""
    small, _ = resize_max_side(image, 400)
    images = [image, small, image[::-1].copy(), image]
    unbounded = get_extractor(FeatureConfig("aliked-t16", max_keypoints=256, resize_max=256, memory_budget_mb=None))
    # 256 x 171 px (0.044 MP at 1150 MB/MP, 50 MB): 400 MB holds one image at a time
    one_at_a_time = get_extractor(FeatureConfig("aliked-t16", max_keypoints=256, resize_max=256, memory_budget_mb=400))
    assert batch_size(one_at_a_time.memory, 400, 171, 256, most=4) == 1
    for got, want in zip(one_at_a_time.extract_batch(images), unbounded.extract_batch(images)):
        _assert_same(got, want)


@pytest.mark.parametrize("name, resize, budget, near_share, cos_median", [
    ("aliked-t16", 512, 480, 0.85, 0.95),  # measured 0.95 within one pixel (1024 keypoints), cosine 0.976
    ("disk", 384, 480, 0.8, 0.97),         # measured 0.88 (and as many bit-identical), cosine 0.983
])
def test_tiles_agree_with_the_whole_image(image, name, resize, budget, near_share, cos_median):
    """Where one image exceeds the budget, two overlapping tiles give (nearly) the untiled
    features. DISK's are the whole image's away from the seam; ALIKED's upsampling (bilinear,
    align_corners=True) depends on the input's size, so its crops' maps differ slightly
    everywhere (docs/extraction.md has the same at 1024 px)."""
    config = dict(max_keypoints=512, resize_max=resize)
    whole = get_extractor(FeatureConfig(name, **config, memory_budget_mb=None)).extract(image)
    tiled_extractor = get_extractor(FeatureConfig(name, **config, memory_budget_mb=budget))
    h = round(image.shape[0] * resize / image.shape[1])
    padded = h + -h % tiled_extractor.pad_multiple
    assert len(plan_tiles(tiled_extractor.memory, budget, padded, resize)) == 2
    tiled = tiled_extractor.extract(image)
    assert tiled.image_size == whole.image_size and len(tiled) == len(whole) == 512
    assert np.all(np.diff(tiled.scores) <= 0)
    assert tiled.keypoints.min() >= 0 and np.all(tiled.keypoints.max(0) <= whole.image_size)
    dist, idx = cKDTree(whole.keypoints).query(tiled.keypoints)
    near = dist < image.shape[1] / resize  # one resized pixel in original pixels
    assert near.mean() > near_share
    cos = np.sum(tiled.descriptors[near] * whole.descriptors[idx[near]], axis=1)
    assert np.median(cos) > cos_median


def test_sift_is_capped_where_one_image_does_not_fit(image, caplog):
    """SIFT's scale space is one library call: an image over the budget is shrunk until it fits
    (a warning says so), exactly as if resize_max were the capped side."""
    cost = FEATURES["sift"].memory
    budget = 400  # about 0.25 MP on top of the fixed 300 MB
    side = capped_size(cost, budget, 683, 1024)
    assert 256 < side < 1024
    with caplog.at_level(logging.WARNING, logger="fuseloc.pipeline.features.base"):
        capped = get_extractor(FeatureConfig("sift", max_keypoints=256, memory_budget_mb=budget)).extract(image)
    assert "capped" in caplog.text
    direct = get_extractor(FeatureConfig("sift", max_keypoints=256, resize_max=side, memory_budget_mb=None))
    _assert_same(capped, direct.extract(image))
    assert capped.image_size == (3072, 2048) and capped.keypoints[:, 0].max() > 1536  # original pixels

"""The map-trained place descriptor (pipeline/global_features/place.py): a tiny training run on
real Strecha images with their ground-truth poses (each scene a place, 1 km from the others),
every third image of a scene held out as a query."""
from __future__ import annotations

import numpy as np
import pytest
from PIL import Image

from fuseloc.core.errors import ConfigError, ShapeError
from fuseloc.core.features import FeatureConfig
from fuseloc.pipeline.global_features.base import NotFittedError
from fuseloc.pipeline.global_features.place import PlaceExtractor
from fuseloc.pipeline.global_features.place_training import DatabaseViews, PlaceTrainingConfig, place_pairs
from fuseloc.pipeline.global_features.registry import get_global_extractor, global_config
from fuseloc.pipeline.global_features.retrieval import nearest_database_images
from fuseloc.pipeline.query_encoder import QueryEncoder
from fuseloc.storage.strecha import scene_cameras

SCENES = ("fountain-P11", "entry-P10", "Herz-Jesus-P25")
TINY = PlaceTrainingConfig(views=2, steps=20, batch_size=16, threads=1)
CONFIG = global_config("place-xfeat", resize_max=192, num_clusters=8)


@pytest.fixture(scope="module")
def strecha_views(strecha_root, one_torch_thread):
    """(images, centres [N x 3], axes [N x 3], scene [N], is_query [N]): every image downscaled
    to 192 px; scene s's cameras moved s km along x so that the scenes are far-apart places."""
    images, centres, axes, scene, query = [], [], [], [], []
    for s, name in enumerate(SCENES):
        for i, (image_name, cam) in enumerate(scene_cameras(strecha_root / name)):
            im = Image.open(strecha_root / name / "images" / image_name)
            im.draft("RGB", (192, 192))
            im = im.convert("RGB")
            im.thumbnail((192, 192), Image.Resampling.BILINEAR)
            images.append(np.asarray(im))
            centres.append(cam.C + np.array([1000.0 * s, 0.0, 0.0]))
            axes.append(cam.R[:, 2])
            scene.append(s)
            query.append(i % 3 == 1)
    return images, np.array(centres), np.array(axes), np.array(scene), np.array(query)


def _train(data, seed=0):
    images, centres, axes, _, query = data
    db = np.flatnonzero(~query)
    ex = PlaceExtractor(CONFIG.replace(seed=seed), TINY)
    return ex.fit([images[j] for j in db], views=DatabaseViews(centres[db], axes[db]))


@pytest.fixture(scope="module")
def trained(strecha_views):
    return _train(strecha_views)


@pytest.fixture(scope="module")
def descriptors(strecha_views, trained):
    """The trained descriptor of every image `[N x D]`, computed once for the module."""
    return np.stack([trained.extract(im) for im in strecha_views[0]])


def test_training_is_deterministic_for_a_seed(strecha_views, trained):
    again = _train(strecha_views).state()
    first = trained.state()
    assert sorted(first) == sorted(again)
    for k in first:
        assert np.array_equal(first[k], again[k]), k
    assert trained.stats["loss_end"] < trained.stats["loss_start"]  # it learned something


def test_stored_descriptor_reloads_to_identical_retrieval(strecha_views, trained, descriptors, tmp_path):
    images, _, _, _, query = strecha_views
    path = tmp_path / "place.npz"
    np.savez(path, **trained.state())  # plain arrays, as the map stores the VLAD vocabulary
    with np.load(path, allow_pickle=False) as f:
        state = {k: f[k] for k in f.files}
    reloaded = get_global_extractor(CONFIG, state=state)
    before = descriptors  # the trained extractor's, before the round trip
    after = np.stack([reloaded.extract(im) for im in images])
    assert np.array_equal(before, after)
    q, db = np.flatnonzero(query), np.flatnonzero(~query)
    assert np.array_equal(nearest_database_images(before[q], before[db], 3)[0],
                          nearest_database_images(after[q], after[db], 3)[0])
    # the query encoder of a map recording this descriptor computes the same, with no special case
    encoder = QueryEncoder(FeatureConfig("aliked-n16"), CONFIG, state)
    assert encoder.needs_image_for_global()
    assert np.array_equal(encoder.global_(images[q[0]], None), before[q[0]])


def test_trained_descriptor_retrieves_held_out_views_better_than_chance(strecha_views, descriptors):
    images, centres, axes, scene, query = strecha_views
    q, db = np.flatnonzero(query), np.flatnonzero(~query)
    desc = descriptors
    top = db[nearest_database_images(desc[q], desc[db], 1)[0][:, 0]]

    def correct(i, j):  # same place: within 10 m, looking within 45 deg
        return np.linalg.norm(centres[i] - centres[j]) <= 10 and axes[i] @ axes[j] > np.cos(np.radians(45))

    recall = np.mean([correct(i, j) for i, j in zip(q, top)])
    chance = np.mean([np.mean([correct(i, j) for j in db]) for i in q])
    assert recall >= 0.9 > chance + 0.3, (recall, chance)


def test_bad_input_is_refused_clearly(strecha_views, trained):
    images, centres, axes, _, query = strecha_views
    db = np.flatnonzero(~query)
    far = DatabaseViews(np.arange(len(db))[:, None] * np.array([[100.0, 0, 0]]), axes[db])
    with pytest.raises(ShapeError, match="has a positive"):
        place_pairs(far)
    with pytest.raises(ShapeError, match="has a positive"):  # before any image is described
        PlaceExtractor(CONFIG, TINY).fit([images[j] for j in db], views=far)
    with pytest.raises(ShapeError, match="2 database images but"):  # two images are enough to show the count check
        PlaceExtractor(CONFIG, TINY).fit([images[j] for j in db[:2]], views=DatabaseViews(centres[db], axes[db]))
    with pytest.raises(ShapeError, match="poses"):
        PlaceExtractor(CONFIG, TINY).fit([images[j] for j in db])
    with pytest.raises(NotFittedError):
        PlaceExtractor(CONFIG, TINY).extract(images[0])
    for pool in (0, 1.5):
        with pytest.raises(ConfigError, match="trunk_pool"):
            PlaceExtractor(CONFIG.replace(trunk_pool=pool), TINY)
    state = trained.state()
    with pytest.raises(ShapeError, match="place/assign.weight: expected"):  # a state of another trunk or cluster count
        get_global_extractor(CONFIG.replace(num_clusters=16), state=state)
    with pytest.raises(ShapeError, match="lacks"):
        get_global_extractor(CONFIG, state={k: v for k, v in state.items() if k != "place/assign.bias"})

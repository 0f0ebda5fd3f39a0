"""Covisibility voting on hand-made incidence tables (exact), and against a real map's tracks."""
from __future__ import annotations

import numpy as np
import pycolmap
import pytest

from fuseloc.core.errors import ConfigError, ShapeError
from fuseloc.pipeline.covisibility import CovisibilityFilterConfig, PointVisibility
from fuseloc.storage.colmap import add_posed_image

# 5 points, 4 images: p0 in {0, 1}, p1 in {1}, p2 in {2}, p3 in {2, 3}, p4 in {3}
OFFSETS = np.array([0, 2, 3, 4, 6, 7])
IMAGES = np.array([0, 1, 1, 2, 2, 3, 3])


def visibility() -> PointVisibility:
    return PointVisibility(OFFSETS, IMAGES, num_images=4)


def test_votes_count_matches_per_observing_image():
    # matches to p0, p1, p1 (two keypoints on one point), p3
    assert visibility().votes(np.array([0, 1, 1, 3])).tolist() == [1, 3, 1, 1]


def test_filter_keeps_matches_seen_by_top_images():
    points = np.array([0, 1, 1, 3, 4, 2])  # votes: img0 1, img1 3, img2 2, img3 2
    assert visibility().filter(points, 1).tolist() == [True, True, True, False, False, False]
    # ties (img2, img3 both 2) break by image row: img2 is taken first
    assert visibility().filter(points, 2).tolist() == [True, True, True, True, False, True]
    assert visibility().filter(points, 4).all()
    assert visibility().filter(np.array([], np.int64), 3).tolist() == []


def test_images_without_votes_are_never_chosen():
    keep = visibility().filter(np.array([4]), top_images=3)  # only img3 has a vote
    assert keep.tolist() == [True]


def test_bad_tables_and_inputs_are_refused():
    with pytest.raises(ShapeError, match="rise from 0"):
        PointVisibility(np.array([0, 3, 2]), np.array([0, 1, 2]), 3)
    with pytest.raises(ShapeError, match="image rows"):
        PointVisibility(np.array([0, 1]), np.array([5]), 3)
    with pytest.raises(ShapeError, match="matched points"):
        visibility().filter(np.array([7]), 2)
    with pytest.raises(ConfigError, match="top_images"):
        CovisibilityFilterConfig(top_images=0)
    with pytest.raises(ConfigError, match="records no map model"):
        PointVisibility.from_model("", None)
    with pytest.raises(ConfigError, match="not found"):
        PointVisibility.from_model("/nonexistent/model", None)


def test_from_reconstruction_follows_tracks_and_image_names():
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="SIMPLE_PINHOLE", width=100, height=100, params=[100, 50, 50])
    ids = [add_posed_image(rec, name, camera, pycolmap.Rigid3d(), np.full((3, 2), 50.0))
           for name in ["a.jpg", "b.jpg", "c.jpg"]]
    assert ids == [1, 2, 3]
    tracks = {(1, 3): 0, (2,): 1, (3, 1, 2): 2}
    point_ids = []
    for images, k in tracks.items():
        track = pycolmap.Track()
        for image_id in images:
            track.add_element(image_id, k)
        point_ids.append(rec.add_point3D(np.array([0.0, 0.0, 1.0 + k]), track, np.zeros(3, np.uint8)))
    db_names = np.array(["c.jpg", "a.jpg", "b.jpg"])  # codebook order differs from image ids
    vis = PointVisibility.from_reconstruction(rec, np.array(point_ids), db_names)
    rows = [sorted(vis.images[vis.offsets[p]:vis.offsets[p + 1]].tolist()) for p in range(3)]
    assert rows == [[0, 1], [2], [0, 1, 2]]
    with pytest.raises(ShapeError, match="not in the model"):
        PointVisibility.from_reconstruction(rec, np.array([point_ids[0], 999]), db_names)

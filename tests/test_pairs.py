"""Frustum-covisibility pairs of a model of known poses (pipeline.pairs) on constructed cameras."""
from __future__ import annotations

import numpy as np
import pycolmap

from fuseloc.core.geometry import rigid
from fuseloc.pipeline.pairs import estimate_depth_range, pairs_from_covisibility
from fuseloc.storage.colmap import add_posed_image


def _yawed(center, yaw_deg: float) -> pycolmap.Rigid3d:
    """A camera at `center` looking along +z turned by `yaw_deg` about the y axis."""
    a = np.radians(yaw_deg)
    R = np.array([[np.cos(a), 0.0, -np.sin(a)], [0.0, 1.0, 0.0], [np.sin(a), 0.0, np.cos(a)]])
    return rigid(R, -R @ np.asarray(center, float))


def test_a_drive_of_two_camera_rigs_has_a_depth_range_and_pairs():
    """A vehicle's two cameras share one centre (yaws of +-50 deg, as the scene's database
    drive): their axes meet at the centre itself, which must not make the depth range ~0 (it
    did: every frustum sample at the camera, no pair covisible)."""
    rec = pycolmap.Reconstruction()
    camera = pycolmap.Camera(model="PINHOLE", width=320, height=240, params=[250, 250, 160, 120])
    for k in range(8):
        for side, yaw in (("l", 50.0), ("r", -50.0)):
            add_posed_image(rec, f"{side}{k}.png", camera, _yawed([0.0, 0.0, 6.0 * k], yaw))
    near, far = estimate_depth_range(rec)
    assert 0.5 < near < far < 1e4, (near, far)
    pairs = set(pairs_from_covisibility(rec, exhaustive=False))
    assert ("l0.png", "l1.png") in pairs and ("r0.png", "r1.png") in pairs
    assert not [p for p in pairs if p[0][0] != p[1][0]]  # left and right look at opposite sides

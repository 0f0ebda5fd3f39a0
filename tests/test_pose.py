"""PoseLib RANSAC-PnP through pipeline.pose, on correspondences made by projecting through real
pycolmap cameras (so the pixel convention and parameter order are pycolmap's, not assumed)."""
from __future__ import annotations

from dataclasses import replace

import numpy as np
import poselib
import pycolmap
import pytest

from fuseloc.core.errors import ConfigError, ShapeError, UnknownNameError
from fuseloc.core.geometry import pose_error, project, rigid
from fuseloc.pipeline.pose import (
    POSELIB_CAMERA_MODELS,
    PoseConfig,
    camera_to_poselib,
    estimate_pose,
    ransac_iteration_bound,
)

W, H = 1024, 683
# A small distortion per model, in pycolmap's parameter order.
CAMERAS = {
    "SIMPLE_PINHOLE": [900.0, 511.3, 342.1],
    "PINHOLE": [900.0, 905.0, 511.3, 342.1],
    "SIMPLE_RADIAL": [900.0, 511.3, 342.1, -0.04],
    "RADIAL": [900.0, 511.3, 342.1, -0.04, 0.01],
    "OPENCV": [900.0, 905.0, 511.3, 342.1, -0.04, 0.01, 0.001, -0.0005],
    "OPENCV_FISHEYE": [900.0, 905.0, 511.3, 342.1, 0.02, -0.01, 0.003, -0.001],
    "FULL_OPENCV": [900.0, 905.0, 511.3, 342.1, -0.04, 0.01, 0.001, -0.0005, 0.002, 0.0, 0.0, 0.0],
}


def make_camera(model: str) -> pycolmap.Camera:
    return pycolmap.Camera(model=model, width=W, height=H, params=CAMERAS[model])


def scene(camera: pycolmap.Camera, n: int, rng: np.random.Generator):
    """A known pose and n world points visible in the image: `[n x 2]` pixels, `[n x 3]` world."""
    angle = np.radians(20.0)
    R = np.array([[np.cos(angle), 0, np.sin(angle)], [0, 1, 0], [-np.sin(angle), 0, np.cos(angle)]])
    cam_from_world = rigid(R, np.array([0.3, -0.2, 1.5]))
    pixels = np.column_stack([rng.uniform(20, W - 20, n), rng.uniform(20, H - 20, n)])
    rays = camera.cam_from_img(pixels)  # normalized coordinates, undistorted
    depth = rng.uniform(4.0, 12.0, n)
    points_cam = np.column_stack([rays * depth[:, None], depth])
    points_world = (points_cam - cam_from_world.translation) @ cam_from_world.rotation.matrix()
    return cam_from_world, points_world


@pytest.mark.parametrize("model", sorted(CAMERAS))
def test_exact_correspondences_recover_pose_for_every_model(model):
    camera = make_camera(model)
    rng = np.random.default_rng(1)
    truth, X = scene(camera, 60, rng)
    x, depth = project(camera, truth, X)
    assert np.all(depth > 0)
    est = estimate_pose(x, X, camera, PoseConfig(max_reproj_error=2.0))
    assert est is not None and est.num_inliers == 60
    dt, dr = pose_error(est.cam_from_world, truth)
    assert dt < 1e-6 and dr < 1e-6, (model, dt, dr)


def test_outliers_and_noise():
    camera = make_camera("SIMPLE_RADIAL")
    rng = np.random.default_rng(0)
    n = 400
    truth, X = scene(camera, n, rng)
    x, _ = project(camera, truth, X)
    x = x + rng.normal(0, 1.0, x.shape)  # 1 px noise
    outlier = rng.random(n) < 0.3
    x[outlier] = np.column_stack([rng.uniform(0, W, outlier.sum()), rng.uniform(0, H, outlier.sum())])
    est = estimate_pose(x, X, camera, PoseConfig(max_reproj_error=8.0))
    assert est is not None
    dt, dr = pose_error(est.cam_from_world, truth)
    # 1 px noise at f=900 over points 4-12 m away: millimetres and hundredths of a degree.
    assert dt < 0.01 and dr < 0.05, (dt, dr)
    assert est.inlier_mask.shape == (n,)
    # Nearly every true inlier kept; outliers that land within 8 px of their projection are rare.
    assert est.inlier_mask[~outlier].mean() > 0.99
    assert est.inlier_mask[outlier].mean() < 0.02


def test_pixel_convention_matches_pycolmap():
    """PoseLib and pycolmap project a normalized point to the same pixel: keypoints in COLMAP's
    convention (pixel centres at +0.5) go to PoseLib unchanged."""
    rng = np.random.default_rng(2)
    normalized = rng.uniform(-0.4, 0.4, (50, 2))
    for model in CAMERAS:
        camera = make_camera(model)
        d = camera_to_poselib(camera)
        pl = poselib.Camera(d["model"], d["params"], d["width"], d["height"])
        rays = np.column_stack([normalized, np.ones(len(normalized))])
        np.testing.assert_allclose(pl.project(normalized), camera.img_from_cam(rays), atol=1e-9)
    # ... and a half-pixel shift of the keypoints would be visible in the pose.
    camera = make_camera("PINHOLE")
    truth, X = scene(camera, 80, rng)
    x, _ = project(camera, truth, X)
    shifted = estimate_pose(x - 0.5, X, camera, PoseConfig(max_reproj_error=2.0))
    dt, _ = pose_error(shifted.cam_from_world, truth)
    assert dt > 1e-4


def test_iteration_bound_from_min_inliers():
    # 12 inliers of 68, triples drawn without replacement: 1 - (1 - q)^N >= 0.9999.
    q = (12 * 11 * 10) / (68 * 67 * 66)
    bound = ransac_iteration_bound(68, 12, 0.9999)
    assert 1 - (1 - q) ** bound >= 0.9999 > 1 - (1 - q) ** (bound - 1)
    assert bound > ransac_iteration_bound(68, 12, 0.999)  # fewer for a lower success probability
    assert ransac_iteration_bound(12, 12, 0.9999) == 1
    assert ransac_iteration_bound(200, 12, 0.9999) > ransac_iteration_bound(100, 12, 0.9999)
    with pytest.raises(ConfigError, match="at least 3 inliers"):
        ransac_iteration_bound(50, 2, 0.9999)
    config = PoseConfig(min_iterations=100, max_iterations=10_000)
    assert config.ransac_options(68)["max_iterations"] == bound
    assert config.ransac_options(1024)["max_iterations"] == 10_000  # bound far above the cap
    assert config.ransac_options(13)["max_iterations"] == 100  # never below min_iterations
    assert config.ransac_options(5)["max_iterations"] == 10_000  # too few: estimate_pose refuses first
    assert config.ransac_options()["max_iterations"] == 10_000
    unbounded = PoseConfig(min_iterations=100, max_iterations=10_000, bound_by_min_inliers=False)
    assert unbounded.ransac_options(68)["max_iterations"] == 10_000


@pytest.mark.parametrize("num_true", [12, 15])
def test_bounded_ransac_finds_a_pose_with_just_min_inliers(num_true):
    """num_true true correspondences among 70 (the rest random pixels), min_inliers 12: the
    bounded RANSAC finds the pose for every one of 30 seeds (expected misses at
    success_prob 0.9999: 0.003), within its bound, which is below PoseLib's own count."""
    camera = make_camera("PINHOLE")
    config = PoseConfig(max_reproj_error=4.0, min_iterations=0, max_iterations=100_000)
    cap = config.ransac_options(70)["max_iterations"]
    assert cap == ransac_iteration_bound(70, 12, config.success_prob) < 100_000
    for seed in range(30):
        rng = np.random.default_rng(seed)
        truth, X = scene(camera, 70, rng)
        x, _ = project(camera, truth, X)
        x[num_true:] = rng.uniform(0, [W, H], (70 - num_true, 2))
        est = estimate_pose(x, X, camera, replace(config, seed=seed))
        assert est is not None and est.num_inliers >= num_true, seed
        assert est.info["iterations"] <= cap
        dt, dr = pose_error(est.cam_from_world, truth)
        assert dt < 1e-3 and dr < 1e-2, (seed, dt, dr)


def test_too_few_correspondences_give_none():
    camera = make_camera("PINHOLE")
    truth, X = scene(camera, 11, np.random.default_rng(3))
    x, _ = project(camera, truth, X)
    assert estimate_pose(x, X, camera, PoseConfig(min_inliers=12)) is None
    assert estimate_pose(np.zeros((0, 2)), np.zeros((0, 3)), camera) is None
    # Enough correspondences but nothing consistent: random pixels for the same 3D points.
    truth, X = scene(camera, 40, np.random.default_rng(4))
    x = np.random.default_rng(5).uniform(0, [W, H], (40, 2))
    assert estimate_pose(x, X, camera, PoseConfig(max_reproj_error=1.0, min_inliers=12)) is None


def test_bad_input():
    camera = make_camera("PINHOLE")
    with pytest.raises(ShapeError):
        estimate_pose(np.zeros((20, 3)), np.zeros((20, 3)), camera)
    with pytest.raises(ShapeError):
        estimate_pose(np.zeros((20, 2)), np.zeros((19, 3)), camera)
    x = np.zeros((20, 2))
    x[3, 1] = np.nan
    with pytest.raises(ShapeError, match="NaN"):
        estimate_pose(x, np.ones((20, 3)), camera)
    fov = pycolmap.Camera(model="FOV", width=W, height=H, params=[900.0, 900.0, 511.0, 342.0, 0.01])
    with pytest.raises(UnknownNameError, match="FOV"):
        estimate_pose(np.zeros((20, 2)), np.ones((20, 3)), fov)
    assert "FOV" not in POSELIB_CAMERA_MODELS
    with pytest.raises(ConfigError):
        PoseConfig(max_reproj_error=0)
    with pytest.raises(ConfigError):
        PoseConfig(min_inliers=2)


def test_progressive_sampling_draws_the_best_ranked_first():
    """40 true correspondences among 1,000 (the rest random pixels: 4 % inliers, as 1-NN matches
    on the rendered city), ranked by a priority that puts most true ones early (as descriptor
    distance does): PROSAC finds the pose within 2,000 iterations for every seed, where uniform
    sampling at the same cap misses it for most; the inlier mask comes back in input order;
    without a priority the sampling is uniform, whatever the config says."""
    camera = make_camera("PINHOLE")
    prosac = PoseConfig(max_reproj_error=4.0, min_iterations=0, max_iterations=2_000, progressive_sampling=True)
    uniform = replace(prosac, progressive_sampling=False)
    assert prosac.ransac_options(1000)["progressive_sampling"] and prosac.ransac_options(1000)["max_prosac_iterations"] \
        == prosac.ransac_options(1000)["max_iterations"] == 2_000
    found = {"prosac": 0, "uniform": 0}
    for seed in range(10):
        rng = np.random.default_rng(seed)
        truth, X = scene(camera, 1000, rng)
        x, _ = project(camera, truth, X)
        true = rng.permutation(1000)[:40]
        wrong = np.setdiff1d(np.arange(1000), true)
        x[wrong] = rng.uniform(0, [W, H], (len(wrong), 2))
        priority = rng.uniform(0.0, 1.0, 1000)
        priority[true] *= 0.05  # right matches mostly rank first, a few wrong ones among them
        est = estimate_pose(x, X, camera, replace(prosac, seed=seed), priority)
        assert est is not None and est.num_inliers >= 40, seed
        assert set(np.flatnonzero(est.inlier_mask)) >= set(true.tolist())  # mask in the caller's order
        dt, dr = pose_error(est.cam_from_world, truth)
        assert dt < 1e-3 and dr < 1e-2, (seed, dt, dr)
        found["prosac"] += 1
        plain = estimate_pose(x, X, camera, replace(uniform, seed=seed), priority)
        unranked = estimate_pose(x, X, camera, replace(prosac, seed=seed))  # no priority: uniform
        assert (plain is None) == (unranked is None)
        found["uniform"] += plain is not None and plain.num_inliers >= 40
    assert found["prosac"] == 10 and found["uniform"] <= 5, found
    with pytest.raises(ShapeError):
        estimate_pose(x, X, camera, prosac, priority[:10])

"""Absolute pose from 2D-3D correspondences: LO-RANSAC + P3P and bundle refinement (PoseLib).

Pixel convention: PoseLib's camera models apply the intrinsics as written (pixel = f * x + c,
the same formulas and parameter order as COLMAP), so COLMAP-convention keypoints (top-left
pixel's centre at (0.5, 0.5)) go in unchanged together with COLMAP's principal point; no
0.5 shift is needed (tests/test_pose.py checks both projections agree).

PoseLib silently turns an unknown camera-model name into a NULL camera and then "succeeds" with
garbage, so models are mapped explicitly and anything else is refused.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field

import numpy as np
import poselib
import pycolmap

from ..core.errors import ConfigError, UnknownNameError
from ..core.geometry import rigid
from ..core.shapes import check_finite, check_shape

logger = logging.getLogger(__name__)

#: pycolmap model name -> PoseLib model name (same parameter order; checked by the tests).
POSELIB_CAMERA_MODELS = {
    "SIMPLE_PINHOLE": "SIMPLE_PINHOLE",
    "PINHOLE": "PINHOLE",
    "SIMPLE_RADIAL": "SIMPLE_RADIAL",
    "RADIAL": "RADIAL",
    "OPENCV": "OPENCV",
    "OPENCV_FISHEYE": "OPENCV_FISHEYE",
    "FULL_OPENCV": "FULL_OPENCV",
}

MIN_CORRESPONDENCES = 4  # P3P needs 3, plus one to pick among its solutions


@dataclass(frozen=True)
class PoseConfig:
    """RANSAC-PnP settings (PoseLib's names).

    max_reproj_error: inlier threshold in pixels. min_inliers: fewer inliers -> no pose.
    refine: final non-linear refinement of the RANSAC pose on its inliers (Cauchy loss, scale
    loss_scale or max_reproj_error / 2 when None, as PoseLib does). PoseLib's LO-RANSAC already
    refines each new best model, so turning this off changes poses by a hair, not a lot.
    bound_by_min_inliers: lower max_iterations, per call, to `ransac_iteration_bound`: the
        iterations that draw, with probability success_prob, at least one all-inlier sample
        when just min_inliers of the N matches are inliers. A pose with fewer inliers is
        refused anyway, and one with more is sampled sooner. What the cap removes is RANSAC
        running to max_iterations on queries that cannot be localized (on the rendered city
        these are the night queries: 7-15 ms each at 10^4 iterations). PoseLib's own stopping
        rule, once it has a model, runs 3x its bound (`dyn_num_trials_mult`) as a margin for
        the estimated inlier ratio; the cap has no such margin because its ratio is not
        estimated (measured: every recall of docs/benchmark.md and docs/ablation.md unchanged).
    progressive_sampling: PROSAC: where `estimate_pose` is given each match's priority (the
        localizer gives the descriptor distance), RANSAC draws its samples from the best-ranked
        matches first, widening to all of them within max_iterations. Nearest-neighbour matches
        with a small distance are more often right, so on 1-NN matches with a few per cent of
        inliers the pose is found in far fewer iterations, and a capped RANSAC keeps the
        queries a 10x longer uniform one localizes (bench/pnp_tail.py). Without priorities
        (hloc's 2D-2D matches) sampling stays uniform.
    """

    max_reproj_error: float = 12.0
    max_iterations: int = 100_000
    min_iterations: int = 1000
    success_prob: float = 0.9999
    min_inliers: int = 12
    refine: bool = True
    refine_max_iterations: int = 100
    loss_scale: float | None = None
    seed: int = 0
    bound_by_min_inliers: bool = True
    progressive_sampling: bool = False

    def __post_init__(self):
        if not self.max_reproj_error > 0:
            raise ConfigError(f"PoseConfig.max_reproj_error must be > 0, got {self.max_reproj_error}")
        if not 0 < self.success_prob < 1:
            raise ConfigError(f"PoseConfig.success_prob must be in (0, 1), got {self.success_prob}")
        if self.min_iterations < 0 or self.max_iterations < max(1, self.min_iterations):
            raise ConfigError(
                f"PoseConfig: need 0 <= min_iterations <= max_iterations, got "
                f"{self.min_iterations}, {self.max_iterations}"
            )
        if self.min_inliers < MIN_CORRESPONDENCES:
            raise ConfigError(f"PoseConfig.min_inliers must be >= {MIN_CORRESPONDENCES}, got {self.min_inliers}")

    def ransac_options(self, num_matches: int | None = None) -> dict:
        """PoseLib's RANSAC options; with `num_matches`, max_iterations bounded as documented."""
        max_iterations = self.max_iterations
        if self.bound_by_min_inliers and num_matches is not None and num_matches >= self.min_inliers:
            bound = ransac_iteration_bound(num_matches, self.min_inliers, self.success_prob)
            max_iterations = min(max_iterations, max(self.min_iterations, bound))
        return {
            "max_reproj_error": float(self.max_reproj_error),
            "max_iterations": int(max_iterations),
            "min_iterations": int(self.min_iterations),
            "success_prob": float(self.success_prob),
            "seed": int(self.seed),
            # PoseLib's PROSAC widens its sampling set over max_prosac_iterations, then samples
            # uniformly: over all of RANSAC's iterations here
            "progressive_sampling": bool(self.progressive_sampling),
            "max_prosac_iterations": int(max_iterations),
        }

    def bundle_options(self) -> dict:
        scale = self.loss_scale if self.loss_scale is not None else self.max_reproj_error / 2
        return {
            "max_iterations": int(self.refine_max_iterations) if self.refine else 0,
            "loss_type": "CAUCHY",
            "loss_scale": float(scale),
        }


def ransac_iteration_bound(num_matches: int, num_inliers: int, success_prob: float, sample_size: int = 3) -> int:
    """RANSAC iterations that draw, with probability `success_prob`, at least one all-inlier
    minimal sample (P3P: 3 matches, drawn without replacement) when `num_inliers` of
    `num_matches` are inliers: ceil(log(1 - p) / log(1 - q)), q = prod_i (k - i) / (N - i)."""
    if num_inliers < sample_size:
        raise ConfigError(f"ransac_iteration_bound: need at least {sample_size} inliers, got {num_inliers}")
    if num_inliers >= num_matches:
        return 1
    q = math.prod((num_inliers - i) / (num_matches - i) for i in range(sample_size))
    return max(1, math.ceil(math.log1p(-success_prob) / math.log1p(-q)))


#: Named configurations. "hloc": hloc's localization threshold (12 px); "strict": 8 px, the
#: the calibration of the direct matcher (8 px); "fast": fewer minimum RANSAC iterations.
POSE_PRESETS: dict[str, PoseConfig] = {
    "default": PoseConfig(),
    "hloc": PoseConfig(max_reproj_error=12.0),
    "strict": PoseConfig(max_reproj_error=8.0),
    "fast": PoseConfig(min_iterations=100, max_iterations=10_000),
    # The benchmark's (bench/fuseloc_benchmark.py POSE) and the service's on city maps: "strict"
    # with RANSAC capped at 10^4 iterations, which bounds the p99 latency on low-inlier (~9%)
    # city queries; bench/load_test.py checks the service's recall equals the benchmark's.
    "capped": PoseConfig(max_reproj_error=8.0, max_iterations=10_000),
}


@dataclass
class PoseEstimate:
    """cam_from_world: world -> camera. inlier_mask: `[N]` bool over the input correspondences."""

    cam_from_world: pycolmap.Rigid3d
    inlier_mask: np.ndarray
    num_inliers: int
    info: dict = field(default_factory=dict)


def camera_to_poselib(camera: pycolmap.Camera) -> dict:
    """PoseLib camera dict for a pycolmap camera; unsupported models raise UnknownNameError."""
    model = camera.model.name
    if model not in POSELIB_CAMERA_MODELS:
        raise UnknownNameError("camera model (PoseLib pose estimation)", model, POSELIB_CAMERA_MODELS)
    return {
        "model": POSELIB_CAMERA_MODELS[model],
        "width": int(camera.width),
        "height": int(camera.height),
        "params": [float(p) for p in camera.params],
    }


def estimate_pose(
    points2D: np.ndarray,
    points3D: np.ndarray,
    camera: pycolmap.Camera,
    config: PoseConfig = PoseConfig(),
    priority: np.ndarray | None = None,
) -> PoseEstimate | None:
    """RANSAC-PnP. points2D `[N x 2]` pixels (COLMAP convention), points3D `[N x 3]` world.
    priority `[N]`: lower is better (a descriptor distance); with config.progressive_sampling
    RANSAC samples the best-ranked matches first (PROSAC). The inlier mask is in input order.

    Returns None (never a guessed pose) when there are fewer than max(4, min_inliers)
    correspondences or RANSAC keeps fewer than `min_inliers` inliers.
    """
    points2D = check_shape("points2D", np.asarray(points2D, dtype=np.float64), (None, 2))
    points3D = check_shape("points3D", np.asarray(points3D, dtype=np.float64), (len(points2D), 3))
    check_finite("points2D", points2D)
    check_finite("points3D", points3D)
    camera_dict = camera_to_poselib(camera)  # also validates the model before any early return
    n = len(points2D)
    if n < max(MIN_CORRESPONDENCES, config.min_inliers):
        logger.debug("only %d correspondences (< %d): no pose", n, config.min_inliers)
        return None
    order = None
    options = config.ransac_options(n)
    if config.progressive_sampling and priority is not None:
        priority = check_shape("priority", np.asarray(priority, dtype=np.float64), (n,))
        order = np.argsort(check_finite("priority", priority), kind="stable")
        points2D, points3D = points2D[order], points3D[order]
    else:
        options["progressive_sampling"] = False  # PROSAC on unranked matches would favour their input order
    pose, info = poselib.estimate_absolute_pose(points2D, points3D, camera_dict, options, config.bundle_options())
    num_inliers = int(info["num_inliers"])
    if num_inliers < config.min_inliers:
        logger.debug("%d inliers (< %d): no pose", num_inliers, config.min_inliers)
        return None
    mask = np.asarray(info["inliers"], dtype=bool)
    if order is not None:  # back to the caller's order
        mask = mask[np.argsort(order, kind="stable")]
    stats = {k: info[k] for k in ("iterations", "refinements", "inlier_ratio", "model_score") if k in info}
    # PoseLib's CameraPose maps world to camera (x_cam = R X + t), like cam_from_world.
    return PoseEstimate(rigid(pose.R, pose.t), mask, num_inliers, stats)

"""Pose verification: every estimated pose gets a confidence score in [0, 1], and only a pose
whose score reaches the operating point's threshold is returned; any other is a failure whose
reason gives the score and the cues.

    verdict = verify_pose(estimate, points2D, points3D, camera, config.pose.max_reproj_error, config.verification)
    verdict.passed, verdict.score, verdict.cues, verdict.reason

The cues are what RANSAC-PnP leaves behind, so verification costs one projection of the inliers:

- `inliers`: RANSAC-PnP inliers;
- `inlier_ratio`: inliers / the 2D-3D matches RANSAC was given;
- `coverage`: the share of the cells of a `grid x grid` grid over the image that hold at least
  one inlier keypoint (a right pose is usually supported all over the view, a wrong one by a
  clump: one repeated window, sign or door);
- `reprojection`: the median reprojection error of the inliers divided by RANSAC's inlier
  threshold (right poses sit well inside it; RANSAC fitting outliers fills it up).

They are combined by a logistic model, score = sigmoid(w . [1, log(inliers), inlier_ratio,
coverage, reprojection]); `SCORE_WEIGHTS` were fitted on labelled poses (right: within (5 m,
10 deg) of the ground truth) and the operating point chosen on them, both by
`bench/verification.py`; docs/verification.md has the data, the fit and the measured precision
and recall.
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from ..core.errors import ConfigError
from ..core.geometry import project

#: (bias, log(inliers), inlier_ratio, coverage, reprojection): the logistic model's weights,
#: fitted by `bench/verification.py` (docs/verification.md).
SCORE_WEIGHTS: tuple[float, float, float, float, float] = (-2.87, 0.0, 0.0, 12.97, -5.49)
CUES = ("inliers", "inlier_ratio", "coverage", "reprojection")

#: The operating point: the threshold on the score (docs/verification.md).
DEFAULT_THRESHOLD = 0.27


@dataclass(frozen=True)
class VerificationConfig:
    """threshold: the least score of a returned pose (0 returns every pose, still scored).
    grid: cells per image side of the coverage cue. weights: the logistic model (see
    SCORE_WEIGHTS)."""

    threshold: float = DEFAULT_THRESHOLD
    grid: int = 8
    weights: tuple[float, ...] = field(default=SCORE_WEIGHTS)

    def __post_init__(self):
        if not 0 <= self.threshold <= 1:
            raise ConfigError(f"VerificationConfig.threshold must be in [0, 1], got {self.threshold}")
        if self.grid < 1:
            raise ConfigError(f"VerificationConfig.grid must be >= 1, got {self.grid}")
        if len(self.weights) != 1 + len(CUES):
            raise ConfigError(f"VerificationConfig.weights: need {1 + len(CUES)} (bias, {', '.join(CUES)}), "
                              f"got {len(self.weights)}")
        object.__setattr__(self, "weights", tuple(float(w) for w in self.weights))


#: The verification every localizer runs unless told otherwise (LocalizerConfig.verification,
#: HierarchicalConfig.verification).
DEFAULT_VERIFICATION = VerificationConfig()


@dataclass(frozen=True)
class Verdict:
    """score in [0, 1]; cues: {name: value} (CUES); passed: score >= threshold."""

    score: float
    threshold: float
    cues: dict

    @property
    def passed(self) -> bool:
        return self.score >= self.threshold

    @property
    def reason(self) -> str:
        """Why the pose was refused (empty when it passed)."""
        if self.passed:
            return ""
        c = self.cues
        return (f"verification: score {self.score:.2f} < {self.threshold:g} ({c['inliers']} inliers, "
                f"{100 * c['inlier_ratio']:.0f} % inlier ratio, inliers cover {100 * c['coverage']:.0f} % of the "
                f"image, median reprojection {100 * c['reprojection']:.0f} % of the threshold)")

    def to_info(self) -> dict:
        """The JSON-safe record in `LocalizationResult.info["verification"]`."""
        return {"score": self.score, "threshold": self.threshold, "passed": self.passed, "cues": dict(self.cues)}


def pose_cues(cam_from_world: pycolmap.Rigid3d, points2D: np.ndarray, points3D: np.ndarray,
              inlier_mask: np.ndarray, camera: pycolmap.Camera, max_reproj_error: float, grid: int = 8) -> dict:
    """The cues of one pose from its RANSAC input: points2D `[N x 2]` pixels, points3D `[N x 3]`,
    inlier_mask `[N]` bool, RANSAC's inlier threshold in pixels."""
    mask = np.asarray(inlier_mask, dtype=bool)
    kp, xyz = np.asarray(points2D, np.float64)[mask], np.asarray(points3D, np.float64)[mask]
    n = int(mask.sum())
    pix, _ = project(camera, cam_from_world, xyz)
    err = np.linalg.norm(pix - kp, axis=1)
    err = np.where(np.isfinite(err), err, np.inf)  # behind the camera: no support at all
    cx = np.clip((kp[:, 0] / camera.width * grid).astype(np.int64), 0, grid - 1)
    cy = np.clip((kp[:, 1] / camera.height * grid).astype(np.int64), 0, grid - 1)
    return {
        "inliers": n,
        "inlier_ratio": n / max(len(mask), 1),
        "coverage": len(np.unique(cy * grid + cx)) / (grid * grid),
        "reprojection": float(min(np.median(err), 1e3 * max_reproj_error) / max_reproj_error) if n else 1.0,
    }


def score_cues(cues: dict, weights=SCORE_WEIGHTS) -> float:
    """The logistic model: sigmoid(w . [1, log(inliers), inlier_ratio, coverage, reprojection])."""
    x = (1.0, math.log(max(cues["inliers"], 1)), cues["inlier_ratio"], cues["coverage"], cues["reprojection"])
    z = sum(w * v for w, v in zip(weights, x))
    return 1.0 / (1.0 + math.exp(-z)) if z > -700 else 0.0


def verify_pose(estimate, points2D: np.ndarray, points3D: np.ndarray, camera: pycolmap.Camera,
                max_reproj_error: float, config: VerificationConfig | None) -> Verdict | None:
    """The verdict on a `pipeline.pose.PoseEstimate` from RANSAC input points2D `[N x 2]` /
    points3D `[N x 3]` (None when there is no estimate or verification is off)."""
    if estimate is None or config is None:
        return None
    cues = pose_cues(estimate.cam_from_world, points2D, points3D, estimate.inlier_mask, camera,
                     max_reproj_error, config.grid)
    return Verdict(score_cues(cues, config.weights), config.threshold, cues)

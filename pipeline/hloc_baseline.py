"""Hierarchical localization (hloc's `localize_sfm`), the baseline FUSELOC is compared with.

Per query: the top-k database images by global descriptor; 2D-2D matches of the query with each
(mutual NN or LightGlue, any `pipeline.matchers` matcher); matched database keypoints lifted to
3D through the map's observations (image_id, point2D_idx -> point3D_id); every resulting 2D-3D
correspondence (a query keypoint may get several 3D points, one per database image, as in hloc)
goes to the same RANSAC-PnP as the direct localizer (`pipeline.pose`). Returns the same
LocalizationResult, so one harness runs every method.

The database features must be the ones the map's observations index (point2D_idx = row of the
stored keypoints), as the map builders write them.
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

import numpy as np
import pycolmap

from ..core.errors import ConfigError, ShapeError, UnknownNameError
from ..core.features import LocalFeatures
from ..core.results import LocalizationResult
from ..core.shapes import check_finite, check_shape
from .global_features.retrieval import RetrievalIndex
from .localize import failure, localize_image, pose_result
from .pose import PoseConfig, estimate_pose
from .verification import DEFAULT_VERIFICATION, VerificationConfig, verify_pose

logger = logging.getLogger(__name__)

VARIANT = "hloc"


@dataclass(frozen=True)
class HierarchicalConfig:
    """num_retrieved: database images matched per query (hloc uses 10-50). verification: the
    same pose verification as the direct localizer's (`LocalizerConfig.verification`), so the
    two are compared at one operating point; None: off."""

    num_retrieved: int = 10
    pose: PoseConfig = field(default_factory=PoseConfig)
    verification: VerificationConfig | None = DEFAULT_VERIFICATION

    def __post_init__(self):
        if self.num_retrieved < 1:
            raise ConfigError(f"HierarchicalConfig.num_retrieved must be >= 1, got {self.num_retrieved}")


class HierarchicalLocalizer:
    """reconstruction: the map (pycolmap.Reconstruction); feature_store: `.get(name) ->
    LocalFeatures` of the database images; db_global `[M x G]` with db_names `[M]` (images of
    the reconstruction); matcher: `.match(f_query, f_db) -> [K x 2]`."""

    variant = VARIANT

    def __init__(self, reconstruction: pycolmap.Reconstruction, feature_store, db_global: np.ndarray,
                 db_names, encoder=None, matcher=None,
                 config: HierarchicalConfig = HierarchicalConfig()):
        db_global = check_finite("db_global", np.asarray(db_global, dtype=np.float32))
        self.db_names = [str(n) for n in db_names]
        check_shape("db_global", db_global, (len(self.db_names), None))
        if not self.db_names:
            raise ShapeError("db_global: no database images")
        self.image_ids = []
        for n in self.db_names:
            image = reconstruction.find_image_with_name(n)
            if image is None:
                raise UnknownNameError("database image (not in the reconstruction)", n,
                                       [im.name for im in reconstruction.images.values()][:20])
            self.image_ids.append(image.image_id)
        if matcher is None:
            raise ConfigError("HierarchicalLocalizer needs a matcher (pipeline.matchers.get_matcher)")
        self.reconstruction, self.feature_store, self.db_global = reconstruction, feature_store, db_global
        self.retrieval = RetrievalIndex(db_global)
        self.encoder, self.matcher = encoder, matcher  # encoder: a QueryEncoder, for `localize(image)`
        self.config = config
        self._lifts: dict[int, tuple[np.ndarray, np.ndarray]] = {}

    def lift(self, image_id: int) -> tuple[np.ndarray, np.ndarray]:
        """For each keypoint of a database image: (point3D id `[num_points2D]` int64, -1 where it
        observes none; xyz `[num_points2D x 3]`, NaN there). Cached per image."""
        if image_id not in self._lifts:
            image = self.reconstruction.image(image_id)
            ids = np.full(image.num_points2D(), -1, dtype=np.int64)
            xyz = np.full((image.num_points2D(), 3), np.nan)
            for idx, p in enumerate(image.points2D):
                if p.has_point3D():
                    ids[idx] = p.point3D_id
                    xyz[idx] = self.reconstruction.point3D(p.point3D_id).xyz
            self._lifts[image_id] = ids, xyz
        return self._lifts[image_id]

    def localize(self, image: np.ndarray, camera: pycolmap.Camera, name: str) -> LocalizationResult:
        """Image `[H x W x 3]` uint8 RGB -> LocalizationResult (extraction timed too)."""
        return localize_image(self, image, camera, name)

    def correspondences(self, local: LocalFeatures, retrieved: list[int]):
        """(query keypoint rows `[K]`, point3D ids `[K]`, xyz `[K x 3]`) from matching the query
        to the retrieved database images (indices into db_names)."""
        rows, ids, xyz = [np.zeros(0, np.int64)], [np.zeros(0, np.int64)], [np.zeros((0, 3))]
        for j in retrieved:
            name = self.db_names[j]
            db_features = self.feature_store.get(name)
            point_ids, points = self.lift(self.image_ids[j])
            if len(db_features) != len(point_ids):
                raise ShapeError(f"database image {name}: {len(db_features)} stored keypoints but the map "
                                 f"has {len(point_ids)} 2D points: features and map do not belong together")
            matches = np.asarray(self.matcher.match(local, db_features), dtype=np.int64).reshape(-1, 2)
            has_3d = point_ids[matches[:, 1]] >= 0
            rows.append(matches[has_3d, 0])
            ids.append(point_ids[matches[has_3d, 1]])
            xyz.append(points[matches[has_3d, 1]])
        return np.concatenate(rows), np.concatenate(ids), np.concatenate(xyz)

    def localize_features(self, local: LocalFeatures, global_desc: np.ndarray, camera: pycolmap.Camera,
                          name: str) -> LocalizationResult:
        """Precomputed query features: LocalFeatures and the global descriptor `[G]`."""
        timings = {}
        check_finite(f"query {name} local descriptors", local.descriptors)
        global_desc = check_finite(f"query {name} global descriptor", np.asarray(global_desc, np.float32))
        if global_desc.shape != (self.db_global.shape[1],):
            raise ShapeError(f"query {name}: global descriptor has shape {list(global_desc.shape)}, "
                             f"the database [{self.db_global.shape[1]}]")
        t = time.perf_counter()
        nearest, sims = self.retrieval.search(global_desc[None], self.config.num_retrieved)
        retrieved = [int(j) for j in nearest[0]]
        timings["retrieval"] = time.perf_counter() - t
        info = {"retrieved": [self.db_names[j] for j in retrieved], "num_keypoints": len(local)}
        if len(local) == 0:
            return failure(name, VARIANT, "no keypoints in the query image", timings=timings, info=info)

        t = time.perf_counter()
        rows, point_ids, xyz = self.correspondences(local, retrieved)
        timings["match"] = time.perf_counter() - t
        info["num_3d_points"] = len(np.unique(point_ids))
        t = time.perf_counter()
        estimate = estimate_pose(local.keypoints[rows], xyz, camera, self.config.pose)
        timings["pose"] = time.perf_counter() - t
        t = time.perf_counter()
        verdict = verify_pose(estimate, local.keypoints[rows], xyz, camera, self.config.pose.max_reproj_error,
                              self.config.verification)
        timings["verify"] = time.perf_counter() - t
        return pose_result(name, VARIANT, estimate, len(rows), self.config.pose, timings, info, verdict)

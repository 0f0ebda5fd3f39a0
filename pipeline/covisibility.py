"""Covisibility voting: drop 2D-3D matches that no well-supported database view explains.

Direct 1-NN matching against a city codebook returns mostly wrong points (about 10% inliers on
the rendered city), and RANSAC then runs to its iteration cap: most of a query's time goes to
PnP. The map knows which database images observe each point. Correct matches concentrate on the
few database images that see what the query sees; wrong ones scatter over the whole map. So each
match votes for the database images observing its point, and only matches whose point is seen by
one of the `top_images` most-voted images go to RANSAC (the image-voting step of Sattler et al.'s
prioritized and co-visibility filtered matching). This is retrieval by matches: it needs no
database global descriptor and no database features, only the point-to-image incidence of the
map (4 bytes per observation).

Repeated facades elsewhere in the city also collect votes; keeping several images lets RANSAC
choose among them, and the kept set is still mostly inliers, so RANSAC stops early.

    >>> visibility = PointVisibility.from_codebook(codebook)                # doctest: +SKIP
    >>> keep = visibility.filter(points, top_images=10)                       # [K] bool
"""
from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pycolmap

from ..core.errors import ConfigError, ShapeError

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class CovisibilityFilterConfig:
    """top_images: matches survive when their point is observed by one of the this-many database
    images with the most votes. min_matches: when fewer matches survive, all are kept (the
    filter never turns a query RANSAC could solve into a certain failure on its own)."""

    top_images: int = 10
    min_matches: int = 12

    def __post_init__(self):
        if self.top_images < 1:
            raise ConfigError(f"CovisibilityFilterConfig.top_images must be >= 1, got {self.top_images}")
        if self.min_matches < 0:
            raise ConfigError(f"CovisibilityFilterConfig.min_matches must be >= 0, got {self.min_matches}")


class PointVisibility:
    """Which database images observe each codebook point, in CSR form.

    offsets: `[P + 1]` int64; the images of codebook row p are images[offsets[p]:offsets[p+1]].
    images: `[O]` int32 rows of `codebook.db_image_names`, unique per point.
    """

    def __init__(self, offsets: np.ndarray, images: np.ndarray, num_images: int):
        offsets, images = np.asarray(offsets, np.int64), np.asarray(images, np.int32)
        if offsets.ndim != 1 or len(offsets) < 1 or offsets[0] != 0 or offsets[-1] != len(images) \
                or np.any(np.diff(offsets) < 0):
            raise ShapeError(f"visibility offsets must rise from 0 to {len(images)} (the number of observations)")
        if len(images) and (images.min() < 0 or images.max() >= num_images):
            raise ShapeError(f"visibility image rows must lie in [0, {num_images})")
        self.offsets, self.images, self.num_images = offsets, images, int(num_images)

    @property
    def num_points(self) -> int:
        return len(self.offsets) - 1

    @property
    def nbytes(self) -> int:
        return self.offsets.nbytes + self.images.nbytes

    @classmethod
    def from_reconstruction(cls, rec: pycolmap.Reconstruction, point_ids: np.ndarray,
                            db_image_names: np.ndarray) -> PointVisibility:
        """Tracks of `rec` for the codebook rows `point_ids` `[P]`, image rows by name in
        `db_image_names` `[M]`. A point id missing from the model raises ShapeError: the model
        is not the one the codebook was built from."""
        row_of_name = {str(n): i for i, n in enumerate(db_image_names)}
        row_of_image = {}
        for image_id, image in rec.images.items():
            if image.name in row_of_name:
                row_of_image[image_id] = row_of_name[image.name]
        offsets = np.zeros(len(point_ids) + 1, np.int64)
        chunks = []
        for p, pid in enumerate(point_ids):
            pid = int(pid)
            if not rec.exists_point3D(pid):
                raise ShapeError(f"map point {pid} of the codebook is not in the model: another map?")
            rows = {row_of_image[el.image_id] for el in rec.point3D(pid).track.elements
                    if el.image_id in row_of_image}
            chunks.append(sorted(rows))
            offsets[p + 1] = offsets[p] + len(rows)
        images = np.fromiter((r for rows in chunks for r in rows), np.int32, count=int(offsets[-1]))
        return cls(offsets, images, len(db_image_names))

    @classmethod
    def from_model(cls, model_path: str | Path | None, codebook) -> PointVisibility:
        """The visibility of `codebook`'s points from the COLMAP model at `model_path`."""
        if not model_path:
            raise ConfigError("covisibility filter: the codebook records no map model "
                              "(meta['local_features']['model']); pass the model explicitly")
        model_path = Path(model_path)
        if not model_path.is_dir():
            raise ConfigError(f"covisibility filter: map model {model_path} not found (the codebook "
                              "records it in meta['local_features']['model']; pass the model explicitly)")
        rec = pycolmap.Reconstruction(str(model_path))
        visibility = cls.from_reconstruction(rec, codebook.point_ids, codebook.db_image_names)
        logger.info("covisibility: %d observations of %d points (%.1f MB)", len(visibility.images),
                    visibility.num_points, visibility.nbytes / 1e6)
        return visibility

    @classmethod
    def from_codebook(cls, codebook) -> PointVisibility:
        """The visibility of `codebook`'s points from the COLMAP model it records
        (`meta["local_features"]["model"]`)."""
        return cls.from_model(codebook.meta.get("local_features", {}).get("model"), codebook)

    def votes(self, points: np.ndarray) -> np.ndarray:
        """Matched codebook rows `[K]` -> votes per database image `[M]` (one per match whose
        point the image observes)."""
        return np.bincount(self._observations(points)[1], minlength=self.num_images)

    def filter(self, points: np.ndarray, top_images: int) -> np.ndarray:
        """Matched codebook rows `[K]` -> keep mask `[K]` bool: the point is observed by one of
        the `top_images` most-voted database images (ties broken by image row)."""
        points = np.asarray(points, np.int64)
        if len(points) and (points.min() < 0 or points.max() >= self.num_points):
            raise ShapeError(f"matched points must lie in [0, {self.num_points})")
        match_of_obs, image_of_obs = self._observations(points)
        votes = np.bincount(image_of_obs, minlength=self.num_images)
        top = np.argsort(-votes, kind="stable")[:top_images]
        chosen = np.zeros(self.num_images, bool)
        chosen[top[votes[top] > 0]] = True
        keep = np.zeros(len(points), bool)
        keep[match_of_obs[chosen[image_of_obs]]] = True
        return keep

    def _observations(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(match index, image row) of every observation of the matched points, flattened."""
        starts, lengths = self.offsets[points], self.offsets[points + 1] - self.offsets[points]
        match_of_obs = np.repeat(np.arange(len(points)), lengths)
        # position within each point's run of images, added to that point's start
        first_of_run = np.repeat(np.cumsum(lengths) - lengths, lengths)
        index = np.repeat(starts, lengths) + np.arange(int(lengths.sum())) - first_of_run
        return match_of_obs, self.images[index]

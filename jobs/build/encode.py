"""Database images -> fused observation descriptors, shard by shard (the image path's map stage).

`ImageEncoder` holds the local and global networks (loaded once) and serves the driver's fit
sample and the Ray actors alike; `ShardEncoder` is the Ray Data actor class that turns a shard
id into spilled partial sums (see spill.py) and one row of statistics.
"""
from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np

from ...core.errors import ImageReadError
from ...core.features import FeatureConfig, LocalFeatures
from ...pipeline.codebook import ImageObservations, _check_features
from ...pipeline.fusion import Fuser, FusionConfig, Truncation
from ...pipeline.global_features.base import GlobalConfig
from ...pipeline.query_encoder import global_reuses_local
from ...storage.images import read_image
from .rows import shard_rows
from .spill import SpillDir, spill_partials, spill_skipped

logger = logging.getLogger(__name__)


class ImageEncoder:
    """Local features and global descriptors of database images, by name.

    Local features come from `feature_dir` (a FeatureStore folder) where it has them, else from
    the extractor (loaded on first need). The global extractor is built from `global_state`
    (its fitted model) or left unfitted for the driver to `fit`.
    """

    def __init__(self, feature: FeatureConfig, global_: GlobalConfig, images_root: str | Path,
                 feature_dir: str | Path | None = None, global_state: dict[str, np.ndarray] | None = None):
        from ...pipeline.global_features.registry import get_global_extractor
        from ...storage.feature_store import FeatureStore

        self.feature, self.global_config = feature, global_
        self.images_root = Path(images_root)
        self.store = FeatureStore(feature_dir) if feature_dir is not None else None
        self.global_extractor = get_global_extractor(global_, state=global_state or None)
        self.share_local = global_reuses_local(feature, global_)  # the query side's rule too
        self._local_extractor = None
        self.seconds = {"read": 0.0, "local": 0.0, "global": 0.0}

    def image(self, name: str) -> np.ndarray:
        t0 = time.perf_counter()
        image = read_image(self.images_root / name)
        self.seconds["read"] += time.perf_counter() - t0
        return image

    def local(self, name: str, image: np.ndarray | None = None) -> LocalFeatures:
        t0 = time.perf_counter()
        if self.store is not None and name in self.store:
            features = self.store.get(name)
        else:
            if self._local_extractor is None:
                from ...pipeline.features.registry import get_extractor

                self._local_extractor = get_extractor(self.feature)
            features = self._local_extractor.extract(self.image(name) if image is None else image)
        self.seconds["local"] += time.perf_counter() - t0
        return features

    def needs_image(self, name: str) -> bool:
        """Whether encoding `name` reads its pixels (not when features are stored and VLAD reuses them)."""
        return not (self.share_local and self.store is not None and name in self.store)

    def encode(self, name: str) -> tuple[LocalFeatures, np.ndarray]:
        """(local features, global descriptor `[G]` float32) of one database image."""
        image = self.image(name) if self.needs_image(name) else None
        local = self.local(name, image)
        t0 = time.perf_counter()
        g = self.global_extractor.extract(image, local if self.share_local else None)
        self.seconds["global"] += time.perf_counter() - t0
        return local, np.asarray(g, dtype=np.float32)


class ShardEncoder:
    """Ray Data actor: a batch of shard ids -> fused, pre-aggregated, spilled partials.

    Per image: local features and global descriptor (ImageEncoder), the model's observations'
    local descriptors fused with THE `fuse` (via Fuser), then the shard's per-point partial sums
    written per range, the shard's global descriptors, and the shard's `.done` marker last.
    An unreadable image fails the shard with its ImageReadError (naming the file), or, with
    `skip_bad_images`, is left out: it is listed in the marker and its observations are
    recorded as skipped (so the reduce's track-length check still holds). A shard whose worker
    died on `worker_retries + 1` starts fails with WorkerRetriesExceeded (`SpillDir.start_attempt`).
    """

    def __init__(self, feature: FeatureConfig, global_: GlobalConfig, fusion: FusionConfig,
                 truncation_state: dict[str, np.ndarray], global_state: dict[str, np.ndarray],
                 images_root: str, feature_dir: str | None, spill_root: str, chunk_points: int, num_points: int,
                 keypoint_tolerance_px: float | None, skip_bad_images: bool = False, worker_retries: int = 3):
        self.encoder = ImageEncoder(feature, global_, images_root, feature_dir, global_state)
        self.fuser = Fuser(fusion, Truncation.from_state(truncation_state))
        self.spill = SpillDir(spill_root)
        self.chunk_points, self.num_points = chunk_points, num_points
        self.tolerance = keypoint_tolerance_px
        self.skip_bad_images = skip_bad_images
        self.worker_retries = worker_retries

    def __call__(self, batch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return shard_rows(batch["shard"], self.encode_shard)

    def encode_shard(self, shard: int) -> dict:
        done = self.spill.shard_done(shard)
        if done is not None:  # finished by an earlier attempt of this task
            return {"shard": shard, "images": done["images"], "observations": done["observations"], "skipped": True,
                    **{f"seconds_{k}": 0.0 for k in ("read", "local", "global", "fuse", "spill")}}
        before = dict(self.encoder.seconds)
        data = self.spill.load_shard_input(shard)
        names, offsets = data["names"], data["offsets"]
        self.spill.start_attempt(shard, self.worker_retries, f"images {', '.join(map(str, names))}")
        dense, idxs, xy = data["dense_idx"], data["point2D_idxs"], data["xy"]
        globals_, fused_parts, dense_parts, kept, skipped, skipped_dense = [], [], [], [], [], []
        t_fuse = 0.0
        for j, name in enumerate(names):
            name = str(name)
            s, e = offsets[j], offsets[j + 1]
            try:
                local, g = self.encoder.encode(name)
            except ImageReadError as err:
                if not self.skip_bad_images:
                    raise
                logger.warning("shard %d: skipping %s (%s)", shard, name, err)
                skipped.append(name)
                skipped_dense.append(dense[s:e])
                continue
            globals_.append(g)
            kept.append(j)
            if e == s:
                continue  # an image that observes no point still has a global descriptor (heavy variant)
            t0 = time.perf_counter()
            # The reference builder's check: the model's points2D are these features' keypoints.
            _check_features(name, local, ImageObservations(dense[s:e], idxs[s:e], xy[s:e]),
                            self.fuser.truncation.out_dim, self.tolerance)
            fused_parts.append(self.fuser(local.descriptors[idxs[s:e]], g))
            dense_parts.append(dense[s:e])
            t_fuse += time.perf_counter() - t0
        t0 = time.perf_counter()
        dim = self.fuser.truncation.out_dim
        fused = np.concatenate(fused_parts) if fused_parts else np.zeros((0, dim), np.float32)
        dense_all = np.concatenate(dense_parts) if dense_parts else np.zeros(0, np.int64)
        ranges = spill_partials(self.spill, shard, dense_all, fused, self.chunk_points, self.num_points)
        if skipped_dense:
            spill_skipped(self.spill, shard, np.concatenate(skipped_dense), self.chunk_points)
        g_dim = self.encoder.global_extractor.dim
        self.spill.save_globals(shard, names[kept], data["image_ids"][kept],
                                np.stack(globals_) if globals_ else np.zeros((0, g_dim), np.float32))
        t_spill = time.perf_counter() - t0
        self.spill.mark_shard_done(shard, images=len(kept), observations=len(dense_all), ranges=ranges,
                                   skipped_images=skipped)
        spent = {k: self.encoder.seconds[k] - before[k] for k in before}
        return {"shard": shard, "images": len(kept), "observations": len(dense_all), "skipped": False,
                "seconds_read": spent["read"], "seconds_local": spent["local"], "seconds_global": spent["global"],
                "seconds_fuse": t_fuse, "seconds_spill": t_spill}


"""The one query encoder: an image -> its local features and global descriptor, computed exactly
as the map's database side computed them.

Every consumer of a codebook (the `fuseloc localize` stage, the batch job's actors, the
service's replicas, the benchmarks) builds its encoder from the codebook alone:

    >>> encoder = QueryEncoder.from_codebook(codebook)          # doctest: +SKIP
    >>> query = encoder.encode(image)                           # local [N x D], global [G]

The database side (`jobs.build.encode.ImageEncoder`, `jobs.localize_set.extract_global`) applies
the same rule for when the global descriptor reuses the local features (`global_reuses_local`),
so a VLAD is aggregated over the same keypoints on both sides.
"""
from __future__ import annotations

import threading
import time
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np

from ..core.codebook import Codebook
from ..core.errors import ConfigError, FuseLocError
from ..core.features import FeatureConfig, LocalFeatures
from .codebook import recorded_feature_config, recorded_global_config
from .global_features.base import GlobalConfig
from .global_features.registry import check_global_config


def global_reuses_local(feature: FeatureConfig, global_: GlobalConfig) -> bool:
    """True when the global descriptor aggregates exactly `feature`'s local features (a VLAD over
    the same extractor, keypoint budget and input size, shipped weights), so they are handed to
    it instead of running a second local extractor. Otherwise the global descriptor computes its
    own inputs from the pixels, on the database side and the query side alike."""
    return (global_.name == "vlad" and feature.weights is None and feature.detection_threshold is None
            and (global_.local, global_.local_max_keypoints, global_.resize_max)
            == (feature.name, feature.max_keypoints, feature.resize_max))


@dataclass
class EncodedQuery:
    """One encoded image: local features (keypoints `[N x 2]`, descriptors `[N x D]`), global
    descriptor `[G]` float32 and the seconds spent ("extract", "global")."""

    local: LocalFeatures
    global_desc: np.ndarray
    timings: dict = field(default_factory=dict)


class QueryEncoder:
    """Local and global extraction of query images for one map.

    Networks load on first use (a consumer whose features are all cached loads none) and are
    used under one lock: a replica or actor scales by processes, not threads.
    """

    def __init__(self, feature: FeatureConfig, global_: GlobalConfig, global_state: dict | None = None,
                 local_extractor=None):
        self.feature, self.global_config = feature, global_
        self.global_state = dict(global_state or {})
        self.reuses_local = global_reuses_local(feature, global_)
        self._local, self._global = local_extractor, None
        self.lock = threading.Lock()

    @classmethod
    def from_codebook(cls, codebook: Codebook, local_cache: dict | None = None) -> "QueryEncoder":
        """The encoder of the configurations and fitted state `codebook` records. `local_cache`
        maps FeatureConfig -> loaded local extractor (shared across a replica's hot swaps).
        Raises ConfigError when the codebook does not record them."""
        try:
            feature, global_ = recorded_feature_config(codebook), recorded_global_config(codebook)
        except FuseLocError as e:
            raise ConfigError(f"the codebook's feature configuration cannot be read: {e}") from None
        if feature is None or global_ is None:
            raise ConfigError("the codebook records no local feature / global descriptor configuration, so "
                              "queries cannot be extracted the way its database was: rebuild it with "
                              "`fuseloc codebook build` or `fuseloc map build`, or send precomputed features")
        check_global_config(global_)  # a store may name a published model, never code to run
        local = None
        if local_cache is not None:
            if feature not in local_cache:
                from .features.registry import get_extractor

                local_cache[feature] = get_extractor(feature)
            local = local_cache[feature]
        return cls(feature, global_, codebook.global_state, local)

    @property
    def local_extractor(self):
        if self._local is None:
            from .features.registry import get_extractor

            self._local = get_extractor(self.feature)
        return self._local

    @property
    def global_extractor(self):
        if self._global is None:
            from .global_features.registry import get_global_extractor

            self._global = get_global_extractor(self.global_config, state=self.global_state or None)
        return self._global

    @property
    def global_dim(self) -> int:
        return self.global_extractor.dim

    def needs_image_for_global(self) -> bool:
        """Whether the global descriptor needs the pixels once the local features are known."""
        return not self.reuses_local

    def local(self, image: np.ndarray) -> LocalFeatures:
        """Image `[H x W x 3]` uint8 RGB -> LocalFeatures."""
        with self.lock:
            return self.local_extractor.extract(image)

    def local_batch(self, images: Sequence[np.ndarray]) -> list[LocalFeatures]:
        with self.lock:
            return self.local_extractor.extract_batch(list(images))

    def global_(self, image: np.ndarray | None, local: LocalFeatures | None) -> np.ndarray:
        """The global descriptor `[G]` float32 of an image whose local features are `local`
        (the image may be None when the descriptor reuses them)."""
        if self.reuses_local:
            if local is None:
                raise FuseLocError("the global descriptor aggregates the local features: pass them")
            with self.lock:
                return np.asarray(self.global_extractor.extract(image, local), np.float32)
        if image is None:
            raise FuseLocError(f"the global descriptor {self.global_config.name} needs the image's pixels")
        with self.lock:
            return np.asarray(self.global_extractor.extract(image, None), np.float32)

    def encode(self, image: np.ndarray) -> EncodedQuery:
        """Image `[H x W x 3]` uint8 RGB -> EncodedQuery (both extractions timed)."""
        t = time.perf_counter()
        local = self.local(image)
        t_local = time.perf_counter() - t
        t = time.perf_counter()
        g = self.global_(image, local)
        return EncodedQuery(local, g, {"extract": t_local, "global": time.perf_counter() - t})

    def encode_batch(self, images: Sequence[np.ndarray]) -> list[EncodedQuery]:
        """`B` images -> `B` EncodedQuery; local extraction batched where the network allows
        (each query's "extract" timing is its share of the batch)."""
        if not len(images):
            return []
        t = time.perf_counter()
        locals_ = self.local_batch(images)
        share = (time.perf_counter() - t) / len(images)
        out = []
        for image, local in zip(images, locals_):
            t = time.perf_counter()
            g = self.global_(image, local)
            out.append(EncodedQuery(local, g, {"extract": share, "global": time.perf_counter() - t}))
        return out

"""VLAD (Jegou et al. 2010) over an image's local descriptors, with a k-means vocabulary fitted on
the database's descriptors.

Normalisation as in "All about VLAD" (Arandjelovic & Zisserman 2013): per-cluster residual sums,
signed square root (power normalisation, against bursty repeated structures such as facades),
intra-normalisation of each cluster's block, then a global L2 norm. Dimension K x D.
"""
from __future__ import annotations

import logging
from typing import Iterable

import numpy as np
from tqdm import tqdm

from ...core.errors import ShapeError
from ...core.features import FeatureConfig, LocalFeatures
from ...core.shapes import check_shape
from ..features.registry import feature_spec, get_extractor
from .base import (
    GlobalConfig,
    GlobalExtractor,
    NotFittedError,
    check_image,
    finish,
    l2_normalise,
    require_state,
)
from .pca import apply_pca, fit_pca_whitening

logger = logging.getLogger(__name__)


def fit_vocabulary(descriptors: np.ndarray, num_clusters: int, seed: int = 0, niter: int = 25) -> np.ndarray:
    """`[N x D]` -> `[K x D]` float32 k-means centres (faiss.Kmeans, seeded, deterministic)."""
    import faiss

    check_shape("VLAD training descriptors", descriptors, (None, None))
    if len(descriptors) < num_clusters:
        raise ShapeError(f"VLAD vocabulary: {num_clusters} clusters need at least as many descriptors, got {len(descriptors)}")
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    km = faiss.Kmeans(x.shape[1], num_clusters, niter=niter, seed=seed, verbose=False,
                      max_points_per_centroid=1_000_000)
    km.train(x)
    return np.ascontiguousarray(km.centroids, dtype=np.float32)


def vlad(descriptors: np.ndarray, centroids: np.ndarray) -> np.ndarray:
    """`[N x D]` local descriptors, `[K x D]` centres -> `[K * D]` normalised VLAD.

    Hard assignment to the nearest centre (exact, FAISS flat L2). An image without local
    features gives the zero vector's normalisation: a constant, so it retrieves nothing in
    particular rather than failing.
    """
    import faiss

    k, d = centroids.shape
    check_shape("local descriptors", descriptors, (None, d))
    if len(descriptors) == 0:
        return np.full(k * d, 1.0 / np.sqrt(k * d), dtype=np.float32)
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    index = faiss.IndexFlatL2(d)
    index.add(centroids)
    _, assign = index.search(x, 1)
    assign = assign[:, 0]
    v = np.zeros((k, d), dtype=np.float32)
    np.add.at(v, assign, x - centroids[assign])
    v = np.sign(v) * np.sqrt(np.abs(v))
    v = l2_normalise(v, axis=1)
    return l2_normalise(v.reshape(-1))


def multi_vlad(descriptors: np.ndarray, centroids: np.ndarray, num_vocabularies: int) -> np.ndarray:
    """`[N x D]`, `[V*K x D]` (V vocabularies stacked) -> `[V*K*D]`: the V VLADs concatenated,
    each weighted 1/sqrt(V) so the result keeps unit norm."""
    if num_vocabularies == 1:
        return vlad(descriptors, centroids)
    parts = np.split(centroids, num_vocabularies)
    return np.concatenate([vlad(descriptors, c) for c in parts]) / np.sqrt(num_vocabularies)


class VLADExtractor(GlobalExtractor):
    """VLAD of the image's local features; `[num_vocabularies * num_clusters * D]`.

    `extract(image, local)` uses `local` when given (the map builder already has them);
    otherwise it runs the local extractor `config.local` itself. `fit` or `from_state` first.
    With `config.pca_dim`, `fit` also fits PCA-whitening on the database VLADs (Jegou & Chum
    2012) and the output is `[pca_dim]` (at most the number of database images).
    """

    needs_fit = True

    def __init__(self, config: GlobalConfig):
        super().__init__(config)
        self.centroids: np.ndarray | None = None
        self._pca: dict[str, np.ndarray] | None = None
        self._local_extractor = None
        # K x D of `config.local` until fitted; then K x D of the descriptors it was fitted on
        self.dim = config.num_vocabularies * config.num_clusters * feature_spec(config.local).dim
        if config.pca_dim is not None:
            self.dim = min(self.dim, config.pca_dim)

    @property
    def local_config(self) -> FeatureConfig:
        c = self.config
        return FeatureConfig(name=c.local, max_keypoints=c.local_max_keypoints,
                             resize_max=c.resize_max, device=c.device)

    def local_features(self, image: np.ndarray, local: LocalFeatures | None = None) -> LocalFeatures:
        """`local` if given, else the local features of `image` by `config.local`."""
        if local is not None:
            return local
        check_image(image)
        if self._local_extractor is None:
            self._local_extractor = get_extractor(self.local_config)
        return self._local_extractor.extract(image)

    def extract(self, image: np.ndarray, local: LocalFeatures | None = None) -> np.ndarray:
        if self.centroids is None:
            raise NotFittedError("vlad needs fit(database images or their local features) or from_state(...) first")
        v = multi_vlad(self.local_features(image, local).descriptors, self.centroids, self.config.num_vocabularies)
        if self._pca is not None:
            v = apply_pca(v[None], self._pca)[0]
        return finish(v, self.dim)

    def fit(self, images: Iterable[np.ndarray] = (), local: Iterable[LocalFeatures] | None = None) -> "VLADExtractor":
        """Fit the vocabulary on the database's local descriptors (given, or computed from `images`).

        At most `config.max_train_descriptors` descriptors, sampled with `config.seed`.
        """
        feats = list(local) if local is not None else [self.local_features(im, None) for im in tqdm(images, desc="VLAD local features", leave=False)]
        if not feats:
            raise ShapeError("VLAD fit: no database images or local features given")
        desc = np.concatenate([f.descriptors for f in feats]).astype(np.float32)
        rng = np.random.default_rng(self.config.seed)
        if len(desc) > self.config.max_train_descriptors:
            desc = desc[np.sort(rng.choice(len(desc), self.config.max_train_descriptors, replace=False))]
        c = self.config
        self.centroids = np.concatenate([fit_vocabulary(desc, c.num_clusters, c.seed + v) for v in range(c.num_vocabularies)])
        self.dim = self.centroids.size
        logger.info("VLAD vocabulary: %d centres fitted on %d descriptors from %d images",
                    len(self.centroids), len(desc), len(feats))
        self._pca = None
        if self.config.pca_dim is not None:
            self._pca = fit_pca_whitening(
                np.stack([multi_vlad(f.descriptors, self.centroids, c.num_vocabularies) for f in feats]), c.pca_dim)
            self.dim = self._pca["pca_proj"].shape[1]
        return self

    def state(self) -> dict[str, np.ndarray]:
        if self.centroids is None:
            return {}
        return {"vlad_centroids": self.centroids.copy(), **(self._pca or {})}

    def load_state(self, state: dict[str, np.ndarray]) -> "VLADExtractor":
        require_state(state, ("vlad_centroids",), "vlad")
        c = np.ascontiguousarray(state["vlad_centroids"], dtype=np.float32)
        check_shape("vlad_centroids", c, (self.config.num_vocabularies * self.config.num_clusters, None))
        self.centroids, self.dim = c, c.size
        self._pca = None
        if self.config.pca_dim is not None:
            require_state(state, ("pca_mean", "pca_proj"), "vlad with pca_dim")
            check_shape("pca_mean", state["pca_mean"], (c.size,))
            check_shape("pca_proj", state["pca_proj"], (c.size, None))
            self._pca = {k: np.asarray(state[k], dtype=np.float32) for k in ("pca_mean", "pca_proj")}
            self.dim = self._pca["pca_proj"].shape[1]
        return self

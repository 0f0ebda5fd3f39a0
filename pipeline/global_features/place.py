"""A place descriptor trained on the map: a NetVLAD head over a frozen shipped trunk, trained on
the database images with their known poses as supervision, then PCA-whitened on the database
(docs/place-descriptor.md).

    image -> trunk (`config.backbone` at `config.layer`, frozen shipped weights) [C x h x w]
          -> NetVLAD head (`config.num_clusters` K; centres from k-means on the database's
             trunk features, then trained) [K * C]
          -> PCA-whitening fitted on the database (`config.pca_dim`) [G]

`fit(images, views=DatabaseViews)` trains it (place_training.py); `state()` holds the head's
parameters and the whitening as plain arrays, stored with the map like the VLAD vocabulary, so
`from_state` rebuilds exactly the descriptor the database was described with.
"""
from __future__ import annotations

import logging
from typing import Iterable, Sequence

import numpy as np
from tqdm import tqdm

from ...core.errors import ConfigError, ShapeError
from ...core.features import LocalFeatures
from ...core.shapes import check_shape
from .backbones import DenseBackbone, image_to_tensor
from .base import GlobalConfig, GlobalExtractor, NotFittedError, check_image, finish, require_state
from .pca import apply_pca, fit_pca_whitening
from .place_training import (
    DatabaseViews,
    PlaceTrainingConfig,
    augment,
    check_training_input,
    place_pairs,
    deterministic,
    train_head,
)

logger = logging.getLogger(__name__)

#: state keys of the head (torch parameter names under "place/") and the whitening
HEAD_KEYS = ("place/assign.weight", "place/assign.bias", "place/centroids")


def _head_class():
    """The torch module, defined lazily: `pipeline.global_features` imports without torch."""
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    class PlaceHead(nn.Module):
        """`[B x C x h x w]` trunk features -> `[B x K*C]` NetVLAD, unit norm.

        Soft assignment by a 1x1 convolution of the L2-normalised features, residuals to the
        K centres summed, power-normalised (signed square root, against the bursts a repeated
        facade gives), intra-normalised per centre, then L2-normalised."""

        def __init__(self, channels: int, num_clusters: int):
            super().__init__()
            self.assign = nn.Conv2d(channels, num_clusters, kernel_size=1, bias=True)
            self.centroids = nn.Parameter(torch.zeros(num_clusters, channels))

        def init_from_centres(self, centres: np.ndarray, alpha: float = 30.0) -> None:
            """NetVLAD's initialisation: assignment ~ softmax(-alpha |x - c_k|^2) over unit-norm centres."""
            c = torch.from_numpy(np.asarray(centres, np.float32))
            c = F.normalize(c, dim=1)
            with torch.no_grad():
                self.centroids.copy_(c)
                self.assign.weight.copy_((2.0 * alpha * c)[:, :, None, None])
                self.assign.bias.copy_(-alpha * (c * c).sum(1))

        def forward(self, x):
            x = F.normalize(x, dim=1)
            soft = F.softmax(self.assign(x).flatten(2), dim=1)  # [B x K x N]
            feats = x.flatten(2)  # [B x C x N]
            v = soft @ feats.transpose(1, 2) - soft.sum(-1, keepdim=True) * self.centroids[None]
            v = torch.sign(v) * torch.sqrt(v.abs() + 1e-8)
            v = F.normalize(v, dim=2)
            return F.normalize(v.flatten(1), dim=1)

    return PlaceHead


def kmeans_centres(features: np.ndarray, num_clusters: int, seed: int, max_samples: int = 100_000) -> np.ndarray:
    """`[M x C x h x w]` trunk features -> `[K x C]` k-means centres of their unit-norm columns
    (faiss, seeded)."""
    from .vlad import fit_vocabulary

    m, c = features.shape[:2]
    x = features.reshape(m, c, -1).transpose(0, 2, 1).reshape(-1, c).astype(np.float32)
    x /= np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-6)
    rng = np.random.default_rng(seed)
    if len(x) > max_samples:
        x = x[np.sort(rng.choice(len(x), max_samples, replace=False))]
    return fit_vocabulary(x, num_clusters, seed)


class PlaceExtractor(GlobalExtractor):
    """The map-trained place descriptor; `[K * C]` before whitening, `[pca_dim]` after.

    Needs `fit(images, views=...)` (the database images in `views`' order and their poses) or
    `from_state` first. `training` sets how it trains (PlaceTrainingConfig)."""

    needs_fit = True
    #: fit() takes the database poses (jobs.build_map passes them)
    needs_poses = True

    def __init__(self, config: GlobalConfig, training: PlaceTrainingConfig | None = None):
        super().__init__(config)
        if not isinstance(config.trunk_pool, int) or config.trunk_pool < 1:
            raise ConfigError(f"place descriptor: trunk_pool must be a whole number of cells >= 1, got {config.trunk_pool!r}")
        self.training = training or PlaceTrainingConfig()
        self.backbone = DenseBackbone(config.backbone, config.device, config.weights)
        self.channels = self.backbone.channels(config.layer)
        self.head = _head_class()(self.channels, config.num_clusters).eval()
        self._fitted = False
        self._pca: dict[str, np.ndarray] | None = None
        self.dim = config.num_clusters * self.channels if config.pca_dim is None else config.pca_dim
        self.stats: dict = {}

    # --- description

    def trunk(self, image: np.ndarray):
        """`[H x W x 3]` uint8 -> `[1 x C x h x w]` trunk features (torch, float32), averaged over
        `config.trunk_pool` x `trunk_pool` cells (XFeat's fusion map is 1/8 of the image; pooling
        it to 1/16 trains 4-6x faster on cached views and retrieves worse, docs/place-descriptor.md)."""
        import torch.nn.functional as F

        c = self.config
        fmap = self.backbone.forward(image_to_tensor(check_image(image), c, c.device), c.layer)
        pool = c.trunk_pool
        return F.avg_pool2d(fmap, pool) if pool > 1 and min(fmap.shape[-2:]) >= pool else fmap

    def _head(self, fmaps) -> np.ndarray:
        import torch

        with torch.inference_mode():
            return self.head(fmaps.float()).cpu().numpy()

    def extract(self, image: np.ndarray, local: LocalFeatures | None = None) -> np.ndarray:
        if not self._fitted:
            raise NotFittedError("place needs fit(database images, views=their poses) or from_state(...) first")
        v = self._head(self.trunk(image))
        if self._pca is not None:
            v = apply_pca(v, self._pca)
        return finish(v[0], self.dim)

    # --- training

    def trunk_views(self, images: Iterable[np.ndarray], num_images: int, views: int, seed: int):
        """`[M x V x C x h x w]` float16 trunk features of each of the `num_images` images and
        V - 1 augmented views of it (image i's views drawn from a generator seeded by (seed, i),
        so they do not depend on what else is in the batch). Images are read one at a time."""
        import torch

        out, count = None, 0
        for i, image in enumerate(tqdm(images, total=num_images, desc="place trunk views", leave=False)):
            if i >= num_images:
                raise ShapeError(f"place descriptor training: more database images than the {num_images} poses")
            image = check_image(image)
            rng = np.random.default_rng([seed, i])
            batch = [image] + [augment(image, rng) for _ in range(views - 1)]
            f = torch.cat([self.trunk(im) for im in batch]).to(torch.float16)
            if out is None:
                out = torch.empty((num_images, views, *f.shape[1:]), dtype=torch.float16)
            elif f.shape[1:] != out.shape[2:]:
                raise ShapeError(f"place descriptor training: image {i} gives trunk features {list(f.shape[1:])}, "
                                 f"the first {list(out.shape[2:])}: database images must share one size")
            out[i] = f
            count += 1
        check_training_input(count, num_images)
        return out

    def fit(self, images: Iterable[np.ndarray] = (), local=None, views: DatabaseViews | None = None) -> "PlaceExtractor":
        """Train the head on the database `images` (an iterable, in `views`' order) supervised by
        `views` (their poses), then fit the whitening on their descriptors. Deterministic for
        `config.seed` on CPU. Raises ShapeError on mismatched or unsupervised input."""
        import torch

        if views is None:
            raise ShapeError("place descriptor fit: the database poses (views=DatabaseViews) are required")
        t = self.training
        pos, neg = place_pairs(views, t)  # refuses unsupervised input before any work
        seed = self.config.seed
        with deterministic(seed, t.threads):
            feats = self.trunk_views(images, len(views), t.views, seed)
            self.head.init_from_centres(kmeans_centres(feats[:, 0].float().numpy(), self.config.num_clusters, seed))
            self.stats = train_head(self.head, feats, pos, neg, t, seed)
            with torch.inference_mode():
                db = np.concatenate([self._head(feats[i : i + 32, 0]) for i in range(0, len(feats), 32)])
        self._pca = None
        if self.config.pca_dim is not None:
            self._pca = fit_pca_whitening(db, self.config.pca_dim)
            self.dim = self._pca["pca_proj"].shape[1]
        self._fitted = True
        logger.info("place head trained on %d images x %d views: loss %.3f -> %.3f in %.0f s; %d-D",
                    len(feats), t.views, self.stats["loss_start"], self.stats["loss_end"], self.stats["seconds"],
                    self.dim)
        return self

    # --- stored state

    def state(self) -> dict[str, np.ndarray]:
        if not self._fitted:
            return {}
        out = {f"place/{k}": v.detach().cpu().numpy().copy() for k, v in self.head.state_dict().items()}
        return {**out, **(self._pca or {})}

    def load_state(self, state: dict[str, np.ndarray]) -> "PlaceExtractor":
        import torch

        require_state(state, HEAD_KEYS, "place")
        k, c = self.config.num_clusters, self.channels
        for key, shape in zip(HEAD_KEYS, ((k, c, 1, 1), (k,), (k, c))):
            check_shape(key, np.asarray(state[key]), shape)
        self.head.load_state_dict({key[len("place/"):]: torch.from_numpy(np.asarray(state[key], np.float32))
                                   for key in HEAD_KEYS}, strict=True)
        self.head.eval()
        self._pca, self.dim = None, k * c
        if self.config.pca_dim is not None:
            require_state(state, ("pca_mean", "pca_proj"), "place with pca_dim")
            check_shape("pca_mean", state["pca_mean"], (k * c,))
            check_shape("pca_proj", state["pca_proj"], (k * c, None))
            self._pca = {n: np.asarray(state[n], dtype=np.float32) for n in ("pca_mean", "pca_proj")}
            self.dim = self._pca["pca_proj"].shape[1]
        self._fitted = True
        return self

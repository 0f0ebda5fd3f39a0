"""GeM pooling (Radenovic et al. 2018) of a shipped CNN's dense feature map.

Offline: the ALIKED or XFeat trunk with the weights the local-feature wheels ship. Optional
regional pooling (R-MAC-style grid of regions, summed after normalising each) and
PCA-whitening fitted on the database images.
"""
from __future__ import annotations

import logging
from typing import Iterable

import numpy as np
from tqdm import tqdm

from ...core.features import LocalFeatures
from ...core.shapes import check_shape
from .backbones import DenseBackbone, image_to_tensor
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


def gem_pool(fmap, p: float = 3.0, eps: float = 1e-6):
    """`[B x C x h x w]` -> `[B x C]`: (mean x^p)^(1/p) over positions, x clamped to >= eps.

    The trunks end in SELU/ReLU-like gates; the clamp keeps the power real.
    """
    return fmap.clamp(min=eps).pow(p).mean(dim=(-2, -1)).pow(1.0 / p)


def regional_gem(fmap, p: float, levels: int):
    """`[B x C x h x w]` -> `[B x C]`: the sum of L2-normalised GeM vectors of the whole map and
    of `l x l` grids of overlapping regions (l = 2 .. levels + 1)."""
    import torch.nn.functional as F

    h, w = fmap.shape[-2:]
    total = F.normalize(gem_pool(fmap, p), dim=-1)
    for l in range(2, levels + 2):
        # regions of size 2/(l+1) of each side, stride 1/(l+1): neighbours overlap by half
        rh, rw = max(1, 2 * h // (l + 1)), max(1, 2 * w // (l + 1))
        for i in range(l):
            for j in range(l):
                y0 = min(h - rh, i * h // (l + 1))
                x0 = min(w - rw, j * w // (l + 1))
                total = total + F.normalize(gem_pool(fmap[..., y0 : y0 + rh, x0 : x0 + rw], p), dim=-1)
    return total


class GeMExtractor(GlobalExtractor):
    """GeM over `config.backbone`'s `config.layer`; `[C]`, or `[pca_dim]` after `fit`.

    With `config.pca_dim` set, `fit` (database images) or `from_state` must run first.
    """

    def __init__(self, config: GlobalConfig):
        super().__init__(config)
        self.backbone = DenseBackbone(config.backbone, config.device, config.weights)
        self.channels = self.backbone.channels(config.layer)
        self.needs_fit = config.pca_dim is not None
        self.dim = self.channels if config.pca_dim is None else min(config.pca_dim, self.channels)
        self._pca: dict[str, np.ndarray] | None = None

    def _pooled(self, image: np.ndarray) -> np.ndarray:
        """`[C]` L2-normalised, before PCA."""
        check_image(image)
        c = self.config
        fmap = self.backbone.forward(image_to_tensor(image, c, c.device), c.layer)
        v = regional_gem(fmap, c.gem_p, c.pyramid) if c.pyramid > 0 else gem_pool(fmap, c.gem_p)
        return l2_normalise(v[0].cpu().numpy())

    def extract(self, image: np.ndarray, local: LocalFeatures | None = None) -> np.ndarray:
        v = self._pooled(image)
        if self.needs_fit:
            if self._pca is None:
                raise NotFittedError("gem with pca_dim needs fit(database images) or from_state(...) first")
            v = apply_pca(v[None], self._pca)[0]
        return finish(v, self.dim)

    def fit(self, images: Iterable[np.ndarray] = (), local=None) -> "GeMExtractor":
        if not self.needs_fit:
            return self
        x = np.stack([self._pooled(im) for im in tqdm(images, desc="GeM (PCA fit)", leave=False)])
        self._pca = fit_pca_whitening(x, self.config.pca_dim)
        self.dim = self._pca["pca_proj"].shape[1]
        logger.info("PCA-whitening fitted on %d images: %d -> %d", len(x), self.channels, self.dim)
        return self

    def state(self) -> dict[str, np.ndarray]:
        return {} if self._pca is None else dict(self._pca)

    def load_state(self, state: dict[str, np.ndarray]) -> "GeMExtractor":
        if not self.needs_fit:
            return self
        require_state(state, ("pca_mean", "pca_proj"), "gem")
        check_shape("pca_mean", state["pca_mean"], (self.channels,))
        check_shape("pca_proj", state["pca_proj"], (self.channels, None))
        self._pca = {k: np.asarray(state[k], dtype=np.float32) for k in ("pca_mean", "pca_proj")}
        self.dim = self._pca["pca_proj"].shape[1]
        return self

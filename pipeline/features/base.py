"""The one interface every local feature extractor implements."""
from __future__ import annotations

import logging
from abc import ABC, abstractmethod

import numpy as np

from ...core.features import FeatureConfig, LocalFeatures
from .budget import capped_size
from .resize import resize_max_side

logger = logging.getLogger(__name__)


class LocalFeatureExtractor(ABC):
    """Image `[H x W x 3]` uint8 RGB -> LocalFeatures. Deterministic for a given input."""

    #: descriptor dimension, set by each subclass
    dim: int

    def __init__(self, config: FeatureConfig):
        from .registry import feature_spec

        self.config = config
        self.memory = feature_spec(config.name).memory

    def resize(self, image: np.ndarray) -> tuple[np.ndarray, tuple[float, float]]:
        """`image` shrunk to `resize_max` (`resize_max_side`), and further where the network caps
        its resolution and one image would not fit the memory budget (logged: it changes the features)."""
        h, w = image.shape[:2]
        side = self.config.resize_max or max(h, w)
        budget = self.config.memory_budget_mb
        if budget is not None and self.memory.over_budget == "cap":
            s = min(1.0, side / max(h, w))
            capped = capped_size(self.memory, budget, round(h * s), round(w * s))
            if capped < side and capped < max(h, w):
                logger.warning("%s: %d x %d image capped at %d px (memory budget %d MB; resize_max %s)",
                               self.config.name, w, h, capped, budget, self.config.resize_max)
                side = capped
        return resize_max_side(image, side)

    @abstractmethod
    def extract(self, image: np.ndarray) -> LocalFeatures: ...

    def extract_batch(self, images: list[np.ndarray]) -> list[LocalFeatures]:
        """Batched where the model allows; the default runs one image at a time."""
        return [self.extract(im) for im in images]

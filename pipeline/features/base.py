"""The one interface every local feature extractor implements."""
from __future__ import annotations

from abc import ABC, abstractmethod

import numpy as np

from ...core.features import FeatureConfig, LocalFeatures


class LocalFeatureExtractor(ABC):
    """Image `[H x W x 3]` uint8 RGB -> LocalFeatures. Deterministic for a given input."""

    #: descriptor dimension, set by each subclass
    dim: int

    def __init__(self, config: FeatureConfig):
        self.config = config

    @abstractmethod
    def extract(self, image: np.ndarray) -> LocalFeatures: ...

    def extract_batch(self, images: list[np.ndarray]) -> list[LocalFeatures]:
        """Batched where the model allows; the default runs one image at a time."""
        return [self.extract(im) for im in images]

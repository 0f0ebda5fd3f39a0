"""The local-feature data model: how features are extracted (FeatureConfig) and what comes out
(LocalFeatures). Shared by storage (feature stores), the extractors, the jobs and the service."""
from __future__ import annotations

import hashlib
from dataclasses import dataclass, field

import numpy as np

from .shapes import check_shape


#: Every shipped feature stays under 2.5 GB resident at 1024 px within it (docs/extraction.md).
DEFAULT_MEMORY_BUDGET_MB = 2048


@dataclass(frozen=True)
class FeatureConfig:
    """How to extract local features. Shared by the CLI, the jobs and the service.

    `resize_max`: longest image side fed to the network (None: full size); keypoints are
    always returned in original-image pixels. `weights`: a user-supplied weights file that
    replaces the shipped one. `memory_budget_mb`: the peak resident memory of an extraction
    worker (None: unbounded, the extractors' own batch sizes); batch sizes, tiles or a resolution
    cap follow from it (pipeline/features/budget.py). It says how features are computed, not
    which, so it is not part of the config's identity (`==`, `tag`): within the budget the
    features are the unbounded ones, and tiles agree with them (docs/extraction.md).
    """

    name: str = "aliked-n16"
    max_keypoints: int = 1024
    resize_max: int | None = 1024
    detection_threshold: float | None = None
    weights: str | None = None
    device: str = "cpu"
    memory_budget_mb: int | None = field(default=DEFAULT_MEMORY_BUDGET_MB, compare=False)

    @property
    def tag(self) -> str:
        """Provenance string for output names, hloc-style: `aliked-n16-k2048-r1024`."""
        r = f"r{self.resize_max}" if self.resize_max else "rfull"
        tag = f"{self.name}-k{self.max_keypoints}-{r}"
        if self.detection_threshold is not None:
            tag += f"-t{self.detection_threshold:g}"
        if self.weights:
            # user weights change every descriptor: a short digest of the path keeps stores apart
            tag += "-w" + hashlib.sha1(str(self.weights).encode()).hexdigest()[:8]
        return tag


@dataclass
class LocalFeatures:
    """Local features of one image.

    keypoints: `[N x 2]` float32, original-image pixels, COLMAP convention (top-left pixel's
        centre at (0.5, 0.5)).
    descriptors: `[N x D]` float32 (L2-normalised for every shipped extractor).
    scores: `[N]` float32 detection scores, higher is better.
    image_size: (width, height) of the original image.
    """

    keypoints: np.ndarray
    descriptors: np.ndarray
    scores: np.ndarray
    image_size: tuple[int, int]
    meta: dict = field(default_factory=dict)

    def __post_init__(self):
        n = len(self.keypoints)
        check_shape("keypoints", self.keypoints, (n, 2))
        check_shape("descriptors", self.descriptors, (n, None))
        check_shape("scores", self.scores, (n,))

    def __len__(self) -> int:
        return len(self.keypoints)

    @property
    def dim(self) -> int:
        return self.descriptors.shape[1]

"""The one interface every global (place-recognition) descriptor implements."""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from typing import Any, Iterable, Sequence

import numpy as np

from ...core.errors import FuseLocError, ShapeError
from ...core.features import LocalFeatures
from ...core.shapes import check_finite, check_shape

IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class NotFittedError(FuseLocError):
    """A global extractor that needs a database-fitted model (vocabulary, PCA) has none."""


@dataclass(frozen=True)
class GlobalConfig:
    """How to compute global descriptors. Shared by the CLI, the jobs and the service.

    `name` picks the method in the registry (`vlad`, `gem`, `hub`, `netvlad`); the named
    presets in `registry.GLOBAL_PRESETS` fill the rest. Options a method does not use are
    ignored by it.

    VLAD: `num_clusters` k-means centres over the local descriptors of `local` (a
        FeatureConfig name), `max_train_descriptors` sampled for fitting with `seed`;
        `num_vocabularies` > 1 concatenates VLADs over vocabularies fitted with seeds
        seed, seed + 1, ... (multi-vocabulary VLAD, Jegou & Chum 2012); `pca_dim` adds
        PCA-whitening fitted on the database VLADs.
    GeM: `backbone` (shipped weights), `layer` of it, `gem_p`, `pyramid` levels of regional
        pooling (0: whole image only), `pca_dim` for PCA-whitening fitted on the database
        (None: no PCA).
    hub: `hub_repo` and `hub_entry` name a published model of `hub.PUBLISHED_HUB_MODELS`
        (GitHub `owner/name` and entry point; anything else is refused, whoever wrote the
        config), `hub_source` must stay "github" (a local copy is the operator's to give:
        `FUSELOC_HUB_DIRS`), `hub_kwargs` as (key, value) pairs among those the entry point
        documents, `mean`/`std` input normalisation.
    place (trained on the map): a NetVLAD head of `num_clusters` centres over `backbone`'s
        `layer`, average-pooled over `trunk_pool` x `trunk_pool` cells first (1: the map as the
        trunk gives it), then `pca_dim` PCA-whitening fitted on the database.
    netvlad (checkpoint): `weights` is a state-dict file of the model in `checkpoint.py`;
        for gem it replaces the backbone's shipped weights file.
    Input size: `resize` as a fixed (height, width), else `resize_max` as the longest side,
        rounded down to a multiple of `resize_multiple` (14 for DINOv2 backbones).
    """

    name: str = "vlad"
    # VLAD
    num_clusters: int = 64
    num_vocabularies: int = 1
    local: str = "aliked-n16"
    local_max_keypoints: int = 1024
    max_train_descriptors: int = 200_000
    seed: int = 0
    # GeM / dense backbones
    backbone: str = "aliked-n16"
    layer: str = "block4"
    gem_p: float = 3.0
    pyramid: int = 0
    pca_dim: int | None = None
    trunk_pool: int = 2
    # published models
    weights: str | None = None
    hub_repo: str | None = None
    hub_entry: str | None = None
    hub_source: str = "github"
    hub_kwargs: tuple[tuple[str, Any], ...] = ()
    mean: tuple[float, float, float] = IMAGENET_MEAN
    std: tuple[float, float, float] = IMAGENET_STD
    # input size and device
    resize: tuple[int, int] | None = None
    resize_max: int | None = 640
    resize_multiple: int = 1
    device: str = "cpu"

    def replace(self, **changes) -> "GlobalConfig":
        return replace(self, **changes)


class GlobalExtractor(ABC):
    """Image `[H x W x 3]` uint8 RGB -> `[G]` float32 L2-normalised global descriptor.

    Deterministic for a given input and state. Extractors whose model is fitted on the
    database (`needs_fit`) raise NotFittedError until `fit` or `from_state`.
    """

    #: descriptor dimension G, set by each subclass (after fitting, where it depends on it)
    dim: int
    #: True where `fit` must run (or a state be loaded) before `extract`
    needs_fit: bool = False

    def __init__(self, config: GlobalConfig):
        self.config = config

    @abstractmethod
    def extract(self, image: np.ndarray, local: LocalFeatures | None = None) -> np.ndarray:
        """`[H x W x 3]` uint8 RGB (and its local features, where the method uses them) -> `[G]`."""

    def extract_batch(
        self, images: Sequence[np.ndarray], local: Sequence[LocalFeatures] | None = None
    ) -> np.ndarray:
        """`B` images -> `[B x G]`; one image at a time unless a subclass batches."""
        local = [None] * len(images) if local is None else local
        return np.stack([self.extract(im, lf) for im, lf in zip(images, local)])

    def fit(
        self, images: Iterable[np.ndarray] = (), local: Iterable[LocalFeatures] | None = None
    ) -> "GlobalExtractor":
        """Fit the database-dependent model (vocabulary, PCA). A no-op for the others."""
        return self

    def state(self) -> dict[str, np.ndarray]:
        """The fitted model as plain arrays (for an npz beside the map; never pickle)."""
        return {}

    def load_state(self, state: dict[str, np.ndarray]) -> "GlobalExtractor":
        """Restore what `state()` returned. A no-op for extractors without a fitted model."""
        return self

    @classmethod
    def from_state(cls, config: GlobalConfig, state: dict[str, np.ndarray]) -> "GlobalExtractor":
        return cls(config).load_state(state)


def check_image(image: np.ndarray) -> np.ndarray:
    """An `[H x W x 3]` uint8 RGB image, or ShapeError."""
    check_shape("image", image, (None, None, 3))
    if image.dtype != np.uint8:
        raise ShapeError(f"image: expected uint8 RGB, got {image.dtype}")
    return image


def l2_normalise(x: np.ndarray, axis: int = -1) -> np.ndarray:
    """Unit norm along `axis`, float32; all-zero rows stay zero instead of becoming NaN."""
    x = np.asarray(x, dtype=np.float32)
    n = np.linalg.norm(x, axis=axis, keepdims=True)
    return x / np.maximum(n, 1e-12)


def finish(desc: np.ndarray, dim: int) -> np.ndarray:
    """Final check of one global descriptor: `[dim]` float32, finite, unit norm."""
    desc = l2_normalise(np.asarray(desc, dtype=np.float32).reshape(-1))
    check_shape("global descriptor", desc, (dim,))
    return check_finite("global descriptor", desc)


def require_state(state: dict[str, np.ndarray], keys: Iterable[str], what: str) -> None:
    missing = [k for k in keys if k not in state]
    if missing:
        raise ShapeError(f"{what} state lacks {', '.join(missing)} (has {', '.join(sorted(state)) or 'nothing'})")

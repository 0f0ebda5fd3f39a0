"""`BuildConfig`: everything a distributed map build needs, shared by the CLI and the Python API."""
from __future__ import annotations

import hashlib
import json
from dataclasses import asdict, dataclass, field, replace

from ...core.errors import ConfigError, UnknownNameError
from ...core.features import FeatureConfig
from ...pipeline.features.registry import DEFAULT_FEATURE
from ...pipeline.fusion import DEFAULT_FUSION, FusionConfig
from ...pipeline.global_features.base import GlobalConfig
from ...pipeline.global_features.registry import vlad_for


@dataclass(frozen=True)
class BuildConfig:
    """How `build_map` turns a model and its images into a codebook version.

    feature / global_ / fusion: the local features, global descriptor and fusion (the query side
        reads them back from the version's meta).
    chunk_points: points per codebook chunk = per reduce range (the store's chunking).
    shard_images: database images per shard (the unit of work, of resumption and of the
        pre-aggregation; observation sources define their own shards).
    actors_min / actors_max: size of the actor pool that holds the networks (each actor loads
        them once); cpus_per_actor / gpus_per_actor: its resources (gpus > 0 puts the networks
        on "cuda"); max_shards_per_actor: shards queued per actor (backpressure: at most
        actors_max * max_shards_per_actor shards are in flight).
    reduce_tasks: how many Ray tasks share the ranges (None: 2 per CPU of the cluster, at most
        one per range); cpus_per_reducer: their CPU request.
    fit_sample_images: database images the driver fits the global model (e.g. the VLAD
        vocabulary) on, spread evenly over the image ids; the fitted state is stored with the
        version. None: all images.
    truncation_fit_images: database images a fitted truncation (pca, pcaw: the default fusion's)
        is fitted on, spread the same way. It needs more than the vocabulary: a D-dimensional
        projection needs at least D + 1 images, so the 64 that fit a vocabulary would leave half
        of 128 directions empty. Their global descriptors come from the map's feature store
        (a VLAD is an aggregation, milliseconds an image), and the fit holds `[N x G]`. None: all
        images; a map of up to this many images gets the reference builder's truncation.
    keypoint_tolerance_px: check that the model's 2D points are the features' keypoints
        (None: off), as the reference builder does.
    keep_spill: keep the spill folder after publishing (else it is deleted).
    worker_retries: how often a crashed worker's work is redone (a map actor is restarted and
        its shard retried, a map or reduce task re-run); explicit and finite, because Ray Data's
        defaults retry forever, which turns a deterministic crash (e.g. out of memory) into a hang.
        The map stage counts each shard's starts in the spill folder (`SpillDir.start_attempt`:
        Ray 2.61 deprecates the per-transform retry arguments), the reduce passes `max_retries`.
    skip_bad_images: skip database images that cannot be read (logged, and listed in the
        version's meta under build.skipped_images) instead of failing the build naming the image.
    """

    feature: FeatureConfig = field(default_factory=lambda: DEFAULT_FEATURE)
    global_: GlobalConfig = field(default_factory=lambda: vlad_for(DEFAULT_FEATURE))
    fusion: FusionConfig = field(default_factory=lambda: DEFAULT_FUSION)
    chunk_points: int = 65536
    shard_images: int = 16
    actors_min: int = 1
    actors_max: int = 2
    cpus_per_actor: float = 1.0
    gpus_per_actor: float = 0.0
    max_shards_per_actor: int = 2
    reduce_tasks: int | None = None
    cpus_per_reducer: float = 1.0
    fit_sample_images: int | None = 64
    truncation_fit_images: int | None = 1024
    keypoint_tolerance_px: float | None = 0.25
    keep_spill: bool = False
    worker_retries: int = 3
    skip_bad_images: bool = False

    def __post_init__(self):
        for name in ("chunk_points", "shard_images", "actors_min", "actors_max",
                     "max_shards_per_actor"):
            if int(getattr(self, name)) < 1:
                raise ConfigError(f"BuildConfig.{name} must be >= 1, got {getattr(self, name)}")
        if self.actors_min > self.actors_max:
            raise ConfigError(f"BuildConfig.actors_min ({self.actors_min}) > actors_max ({self.actors_max})")
        if self.cpus_per_actor < 0 or self.gpus_per_actor < 0 or self.cpus_per_reducer <= 0:
            raise ConfigError("BuildConfig: cpus/gpus per actor must be >= 0 and cpus_per_reducer > 0")
        if self.reduce_tasks is not None and self.reduce_tasks < 1:
            raise ConfigError(f"BuildConfig.reduce_tasks must be >= 1, got {self.reduce_tasks}")
        if self.worker_retries < 0:
            raise ConfigError(f"BuildConfig.worker_retries must be >= 0, got {self.worker_retries}")
        for name in ("fit_sample_images", "truncation_fit_images"):
            if getattr(self, name) is not None and getattr(self, name) < 2:
                raise ConfigError(f"BuildConfig.{name} must be >= 2 (or None), got {getattr(self, name)}")

    @property
    def device(self) -> str:
        return "cuda" if self.gpus_per_actor > 0 else "cpu"

    def for_actor(self) -> tuple[FeatureConfig, GlobalConfig]:
        """The feature and global configs with the actor's device."""
        return replace(self.feature, device=self.device), self.global_.replace(device=self.device)

    def fingerprint(self) -> str:
        """What must not change between a killed build and its resumption (the shards' content):
        features, global descriptor, fusion, chunking, sharding, fit samples."""
        keys = {k: v for k, v in asdict(self).items()
                if k in ("feature", "global_", "fusion", "chunk_points", "shard_images", "fit_sample_images",
                         "truncation_fit_images", "keypoint_tolerance_px", "skip_bad_images")}
        keys["feature"].pop("device", None)
        keys["feature"].pop("memory_budget_mb", None)  # how features are computed, not which ones
        keys["global_"].pop("device", None)
        return hashlib.sha1(json.dumps(keys, sort_keys=True, default=str).encode()).hexdigest()[:16]


#: Named build configurations. `cpu-small`: tests and laptops; `gpu`: one GPU actor per GPU.
BUILD_PRESETS: dict[str, BuildConfig] = {
    "cpu-small": BuildConfig(chunk_points=16384, shard_images=8, actors_max=2),
    "cpu": BuildConfig(),
    "gpu": BuildConfig(shard_images=32, actors_min=1, actors_max=8, cpus_per_actor=2.0, gpus_per_actor=1.0,
                       max_shards_per_actor=2),
}


def build_preset(name: str, **overrides) -> BuildConfig:
    if name not in BUILD_PRESETS:
        raise UnknownNameError("build preset", name, BUILD_PRESETS)
    return replace(BUILD_PRESETS[name], **overrides)

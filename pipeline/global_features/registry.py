"""Global descriptor registry and named presets.

`get_global_extractor(GlobalConfig(name=...))` builds the method; `global_config(preset)` gives
a named configuration (offline ones, and the published models loaded the way their authors
publish them, through torch.hub).
"""
from __future__ import annotations

from ...core.errors import UnknownNameError
from ...core.features import FeatureConfig
from ..features.registry import DEFAULT_FEATURE, default_config
from .base import GlobalConfig, GlobalExtractor


def _builders() -> dict[str, type[GlobalExtractor]]:
    # imported here so that `import registry` stays light (torch/kornia load on first use)
    from .checkpoint import NetVLADCheckpointExtractor
    from .gem import GeMExtractor
    from .hub import HubExtractor
    from .place import PlaceExtractor
    from .vlad import VLADExtractor

    return {"vlad": VLADExtractor, "gem": GeMExtractor, "hub": HubExtractor, "netvlad": NetVLADCheckpointExtractor,
            "place": PlaceExtractor}


METHODS = ("vlad", "gem", "hub", "netvlad", "place")

def vlad_for(feature: FeatureConfig, num_clusters: int = 64, **changes) -> GlobalConfig:
    """VLAD over exactly `feature`'s local descriptors (same extractor, budget and size), so the
    database side and the query side hand it the local features they already have."""
    return GlobalConfig(name="vlad", num_clusters=num_clusters, local=feature.name,
                        local_max_keypoints=feature.max_keypoints, resize_max=feature.resize_max,
                        device=feature.device, **changes)


GLOBAL_PRESETS: dict[str, GlobalConfig] = {
    # offline: VLAD over the local features the map already has (the default ones first)
    "vlad-sift-64": vlad_for(DEFAULT_FEATURE),
    "vlad-aliked-64": vlad_for(default_config("aliked-n16")),
    "vlad-aliked-16": vlad_for(default_config("aliked-n16"), 16),
    # PCA-whitened on the database VLADs (at most N_db - 1 dims)
    "vlad-aliked-64-pca256": vlad_for(default_config("aliked-n16"), pca_dim=256),
    "gem-aliked": GlobalConfig(name="gem", backbone="aliked-n16", layer="block4"),
    "gem-aliked-rmac": GlobalConfig(name="gem", backbone="aliked-n16", layer="block4", pyramid=2),
    "gem-xfeat": GlobalConfig(name="gem", backbone="xfeat", layer="block5"),
    # published place-recognition models (torch.hub; the weights download on first use, into
    # torch.hub's cache, so a cluster pre-fetches them once). Input: ImageNet mean/std.
    "megaloc": GlobalConfig(name="hub", hub_repo="gmberton/MegaLoc", hub_entry="get_trained_model",
                            resize=(322, 322)),
    "eigenplaces": GlobalConfig(name="hub", hub_repo="gmberton/eigenplaces", hub_entry="get_trained_model",
                                hub_kwargs=(("backbone", "ResNet50"), ("fc_output_dim", 2048)),
                                resize_max=512),
    "salad": GlobalConfig(name="hub", hub_repo="serizba/salad", hub_entry="dinov2_salad", resize=(322, 322)),
    # NetVLAD head on the ALIKED trunk, from a user's state-dict file (set `weights`)
    "netvlad-aliked": GlobalConfig(name="netvlad", backbone="aliked-n16", layer="block4", num_clusters=64),
    # trained on the map's database images with their poses (place.py, docs/place-descriptor.md);
    # 128 clusters over the 2 x 2-pooled fusion map: the best recall@1 on city-small's queries of
    # the 32 / 64 / 128 clusters and pooling 1 / 2 measured (the benchmark scenes agree)
    "place-xfeat": GlobalConfig(name="place", backbone="xfeat", layer="fusion", num_clusters=128, trunk_pool=2,
                                pca_dim=256),
    # the first measured configuration (32 clusters)
    "place-xfeat-k32": GlobalConfig(name="place", backbone="xfeat", layer="fusion", num_clusters=32, trunk_pool=2,
                                    pca_dim=256),
}

#: the offline default: VLAD-64 over the default local features, which it reuses (database and
#: queries extract them once). By retrieval recall (bench/retrieval.py) VLAD is the strongest
#: offline descriptor measured: on Strecha every offline preset reaches R@5 = 1 (R@1 0.87-1.0);
#: on the rendered small city VLAD-64 over ALIKED has R@1 0.71 (day) against 0.08 for GeM-XFeat,
#: and over SIFT 0.79 by day on the benchmark scene (docs/benchmark.md).
DEFAULT_PRESET = "vlad-sift-64"


def global_config(preset: str, **overrides) -> GlobalConfig:
    """The named preset, with `overrides` replacing fields. Raises UnknownNameError."""
    if preset not in GLOBAL_PRESETS:
        raise UnknownNameError("global descriptor preset", preset, GLOBAL_PRESETS)
    return GLOBAL_PRESETS[preset].replace(**overrides)


def check_global_config(config: GlobalConfig) -> GlobalConfig:
    """Refuse, without loading anything, a configuration (e.g. a codebook's recorded one) that
    names code the operator did not allow: a torch.hub model off the allow-list, a local folder,
    another entry point (hub.UntrustedHubModelError). A consumer that loads a version calls it
    to refuse the version up front rather than at its first query. Returns `config`."""
    if config.name == "hub":
        from .hub import published_model

        published_model(config)
    return config


def get_global_extractor(config: GlobalConfig | str, state: dict | None = None) -> GlobalExtractor:
    """Build the extractor `config.name` names (a preset name is accepted too); with `state`
    (what `.state()` returned, e.g. read from the map's npz), restore its fitted model."""
    if isinstance(config, str):
        config = global_config(config)
    if config.name not in METHODS:
        raise UnknownNameError("global descriptor", config.name, METHODS)
    cls = _builders()[config.name]
    return cls(config) if state is None else cls.from_state(config, state)

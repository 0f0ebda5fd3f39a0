"""Global descriptor registry and named presets.

`get_global_extractor(GlobalConfig(name=...))` builds the method; `global_config(preset)` gives
a named configuration (offline ones, and the published models loaded the way their authors
publish them, through torch.hub).
"""
from __future__ import annotations

from ...core.errors import UnknownNameError
from .base import GlobalConfig, GlobalExtractor


def _builders() -> dict[str, type[GlobalExtractor]]:
    # imported here so that `import registry` stays light (torch/kornia load on first use)
    from .checkpoint import NetVLADCheckpointExtractor
    from .gem import GeMExtractor
    from .hub import HubExtractor
    from .vlad import VLADExtractor

    return {"vlad": VLADExtractor, "gem": GeMExtractor, "hub": HubExtractor, "netvlad": NetVLADCheckpointExtractor}


METHODS = ("vlad", "gem", "hub", "netvlad")

GLOBAL_PRESETS: dict[str, GlobalConfig] = {
    # offline, from the shipped local-feature weights
    "vlad-aliked-64": GlobalConfig(name="vlad", num_clusters=64, local="aliked-n16"),
    "vlad-aliked-16": GlobalConfig(name="vlad", num_clusters=16, local="aliked-n16"),
    # PCA-whitened on the database VLADs: best measured on the rendered city (at most N_db - 1 dims)
    "vlad-aliked-64-pca256": GlobalConfig(name="vlad", num_clusters=64, local="aliked-n16", pca_dim=256),
    "vlad-sift-64": GlobalConfig(name="vlad", num_clusters=64, local="sift"),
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
}

#: the offline default, chosen by retrieval recall (bench/retrieval.py): on Strecha every offline
#: preset reaches R@5 = 1 (R@1 0.87-1.0); on the rendered small city VLAD-64 over ALIKED has
#: R@1 0.71 (day) against 0.08 for GeM-XFeat, and it reuses the local features the map needs.
DEFAULT_PRESET = "vlad-aliked-64"


def global_config(preset: str, **overrides) -> GlobalConfig:
    """The named preset, with `overrides` replacing fields. Raises UnknownNameError."""
    if preset not in GLOBAL_PRESETS:
        raise UnknownNameError("global descriptor preset", preset, GLOBAL_PRESETS)
    return GLOBAL_PRESETS[preset].replace(**overrides)


def get_global_extractor(config: GlobalConfig | str, state: dict | None = None) -> GlobalExtractor:
    """Build the extractor `config.name` names (a preset name is accepted too); with `state`
    (what `.state()` returned, e.g. read from the map's npz), restore its fitted model."""
    if isinstance(config, str):
        config = global_config(config)
    if config.name not in METHODS:
        raise UnknownNameError("global descriptor", config.name, METHODS)
    cls = _builders()[config.name]
    return cls(config) if state is None else cls.from_state(config, state)

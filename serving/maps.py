"""What a replica holds: one loaded codebook version with its index, localizers and networks.

Plain Python (no Ray), so the service's state can be built and checked in-process:

    >>> state = load_map(ServeConfig(map="stores/city"))          # doctest: +SKIP
    >>> state.version, state.localizers["light"]                  # doctest: +SKIP

`map` is a codebook store folder (`storage.codebook_store.CodebookStore`, versioned) or one
reference `.npz` codebook (its single "version" is the file name).
"""
from __future__ import annotations

import logging
import time
from dataclasses import dataclass, field

from ..core.codebook import Codebook
from ..core.errors import ConfigError
from ..pipeline.covisibility import PointVisibility
from ..pipeline.index import build_index
from ..pipeline.localize import Localizer
from ..pipeline.query_encoder import QueryEncoder
from ..storage.codebooks import (
    is_store,
    latest_version,
    map_name,
    open_codebook,
    published_versions,
)
from .config import ServeConfig

__all__ = ["LoadedMap", "load_map", "is_store", "latest_version", "published_versions", "open_codebook"]

logger = logging.getLogger(__name__)


@dataclass
class LoadedMap:
    """One immutable codebook version as served: swap the whole object, never its parts."""

    name: str
    path: str
    version: str
    codebook: Codebook
    localizers: dict[str, Localizer]
    encoder: QueryEncoder | None
    no_extraction_reason: str = ""
    loaded_at: float = field(default_factory=time.time)

    def summary(self) -> dict:
        return {"version": self.version, "num_points": self.codebook.num_points, "dim": self.codebook.dim,
                "global_dim": self.localizers["light"].fuser.truncation.in_dim,
                "variants": sorted(self.localizers), "index": self.localizers["light"].index.kind,
                "extraction": self.encoder is not None, "loaded_at": self.loaded_at}


def load_map(config: ServeConfig, local_cache: dict | None = None) -> LoadedMap:
    """Load `config.map` at `config.version`, build its index once (shared by the variants)
    and, with `config.extract`, the map's QueryEncoder. `local_cache` maps a FeatureConfig to an
    already loaded local extractor (reused across hot swaps)."""
    version, codebook = open_codebook(config.map, config.version)
    t = time.perf_counter()
    configs = {v: config.localizer_config(v) for v in ["light"] + (["heavy"] if len(codebook.db_global) else [])}
    index = build_index(codebook.descriptors, configs["light"].index)  # one index for both variants
    encoder, reason = None, "the service runs with extract=False: send precomputed features"
    if config.extract:
        try:
            encoder = QueryEncoder.from_codebook(codebook, local_cache if local_cache is not None else {})
            encoder.global_extractor  # load it now, not on the first request
        except ConfigError as e:
            encoder, reason = None, f"{e}"
    visibility = None
    if config.localizer.covisibility is not None:  # one incidence table for both variants
        visibility = PointVisibility.from_codebook(codebook)
    localizers = {v: Localizer(codebook, c, encoder=encoder, index=index, visibility=visibility)
                  for v, c in configs.items()}
    logger.info("map %s version %s: %d points x %d, %s index, variants %s, extraction %s (%.1f s)",
                map_name(config.map), version, codebook.num_points, codebook.dim, index.kind, list(localizers),
                "on" if encoder else "off", time.perf_counter() - t)
    return LoadedMap(map_name(config.map), str(config.map), version, codebook, localizers, encoder, reason)

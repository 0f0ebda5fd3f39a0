"""What a replica holds: one loaded codebook version with its index, localizers and networks.

Plain Python (no Ray), so the service's state can be built and checked in-process:

    >>> state = load_map(ServeConfig(map="stores/city"))          # doctest: +SKIP
    >>> state.version, state.localizers["light"]                  # doctest: +SKIP

`map` is a codebook store folder (`storage.codebook_store.CodebookStore`, versioned) or one
reference `.npz` codebook (its single "version" is the file name).
"""
from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

from ..pipeline.codebook import Codebook
from ..pipeline.covisibility import PointVisibility
from ..pipeline.errors import FormatError, FuseLocError
from ..pipeline.features.base import FeatureConfig
from ..pipeline.global_features.base import GlobalConfig
from ..pipeline.index import build_index
from ..pipeline.localize import Localizer
from .config import ServeConfig

logger = logging.getLogger(__name__)


def is_url(path: str | Path) -> bool:
    return "://" in str(path)


def is_store(path: str | Path) -> bool:
    """A versioned codebook store (a folder or an object-store URL), as opposed to one .npz."""
    return is_url(path) or Path(path).is_dir()


def map_name(path: str | Path) -> str:
    p = Path(path)
    return p.stem if p.suffix == ".npz" else p.name


def published_versions(path: str | Path) -> list[str]:
    """Versions the map offers, oldest first (a .npz codebook: its file name)."""
    if is_store(path):
        from ..storage.codebook_store import CodebookStore

        return CodebookStore(path).versions()
    p = Path(path)
    if not p.is_file():
        raise FormatError(p, None, "map: no such codebook store folder or .npz file")
    return [p.name]


def latest_version(path: str | Path) -> str | None:
    if is_store(path):
        from ..storage.codebook_store import CodebookStore

        return CodebookStore(path).latest()
    return Path(path).name


def open_codebook(path: str | Path, version: str | None = None) -> tuple[str, Codebook]:
    """(version id, Codebook) of `version` (None: the latest). Unknown versions raise the
    store's VersionNotFound (a FuseLocError and KeyError)."""
    if is_store(path):
        from ..storage.codebook_store import CodebookStore

        reader = CodebookStore(path).open(version)
        return reader.version, reader.to_codebook()
    from ..storage.codebook_file import load_codebook
    from ..storage.codebook_store import VersionNotFound

    p = Path(path)
    if version is not None and version != p.name:
        raise VersionNotFound(f"no codebook version {version!r} in {p}; published: {p.name}")
    return p.name, load_codebook(p)


def _recorded_config(codebook: Codebook, key: str, cls):
    from ..pipeline.configs import config_from_dict

    config = codebook.meta.get(key, {}).get("config")
    return None if config is None else config_from_dict(cls, config)


@dataclass
class QueryExtractors:
    """The map's networks for on-server extraction; `lock` serialises their use within a
    replica (the replica scales by replicas, not threads)."""

    local: object
    global_: object
    lock: threading.Lock = field(default_factory=threading.Lock)

    def extract(self, image):
        """Image `[H x W x 3]` uint8 -> (LocalFeatures, global `[G]`, timings)."""
        with self.lock:
            t = time.perf_counter()
            local = self.local.extract(image)
            t_local = time.perf_counter() - t
            t = time.perf_counter()
            global_desc = self.global_.extract(image, local)
        return local, global_desc, {"extract": t_local, "global": time.perf_counter() - t}


@dataclass
class LoadedMap:
    """One immutable codebook version as served: swap the whole object, never its parts."""

    name: str
    path: str
    version: str
    codebook: Codebook
    localizers: dict[str, Localizer]
    extractors: QueryExtractors | None
    no_extraction_reason: str = ""
    loaded_at: float = field(default_factory=time.time)

    def summary(self) -> dict:
        return {"version": self.version, "num_points": self.codebook.num_points, "dim": self.codebook.dim,
                "global_dim": self.localizers["light"].fuser.truncation.in_dim,
                "variants": sorted(self.localizers), "index": self.localizers["light"].index.kind,
                "extraction": self.extractors is not None, "loaded_at": self.loaded_at}


def load_map(config: ServeConfig, local_cache: dict | None = None) -> LoadedMap:
    """Load `config.map` at `config.version`, build its index once (shared by the variants)
    and, with `config.extract`, the networks the map was built with. `local_cache` maps a
    FeatureConfig to an already loaded local extractor (reused across hot swaps)."""
    version, codebook = open_codebook(config.map, config.version)
    t = time.perf_counter()
    configs = {v: config.localizer_config(v) for v in ["light"] + (["heavy"] if len(codebook.db_global) else [])}
    index = build_index(codebook.descriptors, configs["light"].index)  # one index for both variants
    extractors, reason = None, "the service runs with extract=False: send precomputed features"
    if config.extract:
        extractors, reason = _extractors(codebook, local_cache)
    visibility = None
    if config.covisibility is not None:  # one incidence table for both variants
        visibility = PointVisibility.from_codebook(codebook)
    localizers = {v: Localizer(codebook, config=c, index=index, visibility=visibility) for v, c in configs.items()}
    variants = list(localizers)
    logger.info("map %s version %s: %d points x %d, %s index, variants %s, extraction %s (%.1f s)",
                map_name(config.map), version, codebook.num_points, codebook.dim, index.kind, variants,
                "on" if extractors else "off", time.perf_counter() - t)
    return LoadedMap(map_name(config.map), str(config.map), version, codebook, localizers, extractors, reason)


def _extractors(codebook: Codebook, local_cache: dict | None) -> tuple[QueryExtractors | None, str]:
    from ..pipeline.features.registry import get_extractor
    from ..pipeline.global_features.registry import get_global_extractor

    try:
        feature_config = _recorded_config(codebook, "local_features", FeatureConfig)
        global_config = _recorded_config(codebook, "global_descriptor", GlobalConfig)
    except FuseLocError as e:
        return None, f"the codebook's feature configuration cannot be read ({e}): send precomputed features"
    if feature_config is None or global_config is None:
        return None, "the codebook records no local/global feature configuration: send precomputed features"
    cache = local_cache if local_cache is not None else {}
    if feature_config not in cache:
        cache[feature_config] = get_extractor(feature_config)
    return QueryExtractors(cache[feature_config], get_global_extractor(global_config, state=codebook.global_state)), ""

"""Global (place-recognition) descriptors: one interface, offline VLAD/GeM, published models.

    from fuseloc.pipeline.global_features import GlobalConfig, get_global_extractor
    ex = get_global_extractor(GlobalConfig(name="gem"))
    g = ex.extract(image)  # [G] float32, unit norm
"""
from .base import GlobalConfig, GlobalExtractor, NotFittedError
from .registry import (
    DEFAULT_PRESET,
    GLOBAL_PRESETS,
    get_global_extractor,
    global_config,
)
from .retrieval import nearest_database_images

__all__ = ["GlobalConfig", "GlobalExtractor", "NotFittedError", "DEFAULT_PRESET", "GLOBAL_PRESETS",
           "get_global_extractor", "global_config", "nearest_database_images"]

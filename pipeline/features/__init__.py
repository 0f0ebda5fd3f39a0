"""Local features: the extractor interface, the registry of shipped extractors, the stage function."""
from .base import FeatureConfig, LocalFeatureExtractor, LocalFeatures
from .registry import FEATURES, FeatureSpec, default_config, feature_spec, get_extractor

__all__ = [
    "FEATURES",
    "FeatureConfig",
    "FeatureSpec",
    "LocalFeatureExtractor",
    "LocalFeatures",
    "default_config",
    "feature_spec",
    "get_extractor",
]

"""Local features: the extractor interface, the registry of shipped extractors, the stage function."""
from ...core.features import FeatureConfig, LocalFeatures
from .base import LocalFeatureExtractor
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

"""Stage function: extract local features for a list of images into a FeatureStore (hloc style)."""
from __future__ import annotations

import logging
from pathlib import Path

from tqdm import tqdm

from ...core.features import FeatureConfig
from ...storage.feature_store import FeatureStore
from ...storage.images import read_image
from .registry import get_extractor

logger = logging.getLogger(__name__)


def feature_store_path(feature_dir: str | Path, config: FeatureConfig) -> Path:
    """Where `extract_features` writes: `feature_dir / config.tag` (e.g. `aliked-n16-k2048-r1024`)."""
    return Path(feature_dir) / config.tag


def extract_features(
    images_root: str | Path,
    image_names: list[str],
    config: FeatureConfig,
    feature_dir: str | Path,
    overwrite: bool = False,
) -> Path:
    """Extract features of `images_root / name` for each name; returns the store folder.

    Images already in the store are skipped unless `overwrite`, so a killed run resumes where it
    stopped (stored files are complete: the store writes atomically). Peak memory stays within
    `config.memory_budget_mb` (pipeline/features/budget.py). Raises ImageReadError for an
    unreadable image and UnknownNameError / MissingDependencyError / BudgetError before any work
    starts.
    """
    store = FeatureStore(feature_store_path(feature_dir, config))
    todo = [n for n in image_names if overwrite or n not in store]
    logger.info("%s: %d of %d images to extract into %s", config.tag, len(todo), len(image_names), store.root)
    if not todo:
        return store.root
    extractor = get_extractor(config)  # the model loads once for the whole list
    # Networks take a few images per call (an accelerator gains, a CPU barely cares), fewer where
    # config.memory_budget_mb says so (the extractor splits, tiles or caps within it); every image
    # is stored as soon as its batch is done, so an interruption loses one batch at most and the
    # caller never holds more than one batch of images and features.
    step = max(1, getattr(extractor, "batch_size", 1))
    with tqdm(total=len(todo), desc=f"features {config.name}", unit="img", disable=len(todo) < 2) as progress:
        for start in range(0, len(todo), step):
            names = todo[start : start + step]
            images = [read_image(Path(images_root) / name) for name in names]
            for name, features in zip(names, extractor.extract_batch(images)):
                store.put(name, features)
            progress.update(len(names))
    return store.root

"""`map.json`: what a map folder records about how its model was made (written by
`fuseloc map triangulate` and `fuseloc map attach` beside `model/`).

Later stages read the local feature configuration and the feature store from it, so
`fuseloc map build MODEL` and `fuseloc codebook build --model MODEL` need no repeated
`--feature/--max-keypoints/--feature-dir`:

    >>> info = read_map_info("maps/map-aliked-n16-k1024-r1024-mnn/model")   # doctest: +SKIP
    >>> info.feature, info.features                                          # doctest: +SKIP
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

from ..core.configs import config_from_dict
from ..core.errors import FormatError, FuseLocError
from ..core.features import FeatureConfig

MAP_INFO = "map.json"


@dataclass(frozen=True)
class MapInfo:
    """feature: the FeatureConfig whose keypoints the model's points2D are; features: the
    FeatureStore folder holding them; path: the map.json read."""

    feature: FeatureConfig
    features: Path
    path: Path


def map_info_path(model: str | Path) -> Path:
    """`map.json` beside a model folder (`<map>/model` -> `<map>/map.json`)."""
    return Path(model).resolve().parent / MAP_INFO


def read_map_info(model: str | Path) -> MapInfo | None:
    """The MapInfo of the map folder `model` sits in; None when there is no map.json (a model
    from elsewhere). A map.json that cannot be read raises FormatError naming it."""
    path = map_info_path(model)
    if not path.is_file():
        return None
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
        return MapInfo(config_from_dict(FeatureConfig, data["feature"]), Path(data["features"]), path)
    except (ValueError, KeyError, TypeError, FuseLocError) as e:
        raise FormatError(path, None, f"not a map description ({type(e).__name__}: {e})") from None

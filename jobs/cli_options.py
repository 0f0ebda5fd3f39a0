"""Command-line options that several `fuseloc` subcommands share: the local-feature flags
(`--feature`, `--max-keypoints`, `--resize-max`) and their validation, in one place.

    add_local_feature_args(parser)                  # map triangulate / attach / build
    feature = local_feature_config(args)            # FeatureConfig (ConfigError on bad values)
    add_local_feature_args(parser, feature=None, resize_max=None)   # overrides of a preset only
    overrides = feature_overrides(args)             # {"name"?, "max_keypoints"?, "resize_max"?}

Heavy imports stay inside the functions (the CLI imports every command module at start-up).
"""
from __future__ import annotations

import argparse


def _default_text(value) -> str:
    return "the preset's" if value is None else str(value)


def add_local_feature_args(p: argparse.ArgumentParser, feature: str | None = "aliked-n16",
                           max_keypoints: int | None = None, resize_max: int | None = 1024) -> None:
    """Add `--feature`, `--max-keypoints`, `--resize-max` with these defaults (None: the flag
    only overrides a preset when given)."""
    p.add_argument("--feature", default=feature,
                   help=f"local feature preset (default: {_default_text(feature)})")
    p.add_argument("--max-keypoints", type=int, default=max_keypoints,
                   help=f"keypoint budget (default: {_default_text(max_keypoints)})")
    p.add_argument("--resize-max", type=int, default=resize_max,
                   help=f"longest image side for detection; 0 = full size (default: {_default_text(resize_max)})")


def feature_overrides(args: argparse.Namespace) -> dict:
    """The FeatureConfig fields the flags set (flags left at None are omitted); ConfigError or
    UnknownNameError on a bad value. `--resize-max 0` means full size (resize_max=None)."""
    from ..pipeline.errors import ConfigError
    from ..pipeline.features.registry import feature_spec

    out = {}
    if args.feature is not None:
        feature_spec(args.feature)  # unknown names fail here, with the known ones listed
        out["name"] = args.feature
    if args.max_keypoints is not None:
        if args.max_keypoints < 1:
            raise ConfigError(f"--max-keypoints must be >= 1, got {args.max_keypoints}")
        out["max_keypoints"] = args.max_keypoints
    if args.resize_max is not None:
        if args.resize_max < 0:
            raise ConfigError(f"--resize-max must be >= 0, got {args.resize_max}")
        out["resize_max"] = args.resize_max or None
    return out


def local_feature_config(args: argparse.Namespace):
    """The FeatureConfig the flags describe: the `--feature` preset, then the other flags."""
    from ..pipeline.errors import ConfigError
    from ..pipeline.features.registry import default_config

    overrides = feature_overrides(args)
    if "name" not in overrides:
        raise ConfigError("--feature is required")
    return default_config(overrides.pop("name"), **overrides)

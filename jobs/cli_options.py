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
    from ..core.errors import ConfigError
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
    from ..core.errors import ConfigError
    from ..pipeline.features.registry import default_config

    overrides = feature_overrides(args)
    if "name" not in overrides:
        raise ConfigError("--feature is required")
    return default_config(overrides.pop("name"), **overrides)


# ----------------------------------------------------------------------------- the localizer


def add_localizer_args(p: argparse.ArgumentParser, preset: str | None = "light", variants=("light", "heavy")) -> None:
    """The LocalizerConfig flags: `--localizer PRESET` (pipeline.localize.LOCALIZER_PRESETS) and
    overrides of its parts. `preset` None: the flags override the command's own default (a
    pipeline or serve preset's localizer)."""
    p.add_argument("--localizer", default=preset, metavar="PRESET",
                   help="localizer preset: light, heavy, light-covis, light-fast, light-city, ... "
                        f"(default: {_default_text(preset)})")
    p.add_argument("--variant", default=None, choices=variants, help="override the preset's variant")
    p.add_argument("--ratio", type=float, default=None, help="Lowe ratio test against the codebook (default: off)")
    p.add_argument("--covisibility", type=int, default=None, metavar="N",
                   help="keep only matches whose point one of the N database images with the most match votes "
                        "observes, before RANSAC (0: off; default: the preset's)")
    p.add_argument("--index", default=None, metavar="PRESET",
                   help="FAISS index preset: auto, exact, ivf, ivf-fp16, hnsw, ivf-pq (default: the preset's; "
                        "auto: exact up to 10k points, IVF with fp16 codes above)")
    p.add_argument("--nprobe", type=int, default=None, help="IVF cells visited per descriptor (default: the preset's)")
    p.add_argument("--nlist", type=int, default=None, help="IVF cells (default: 4 sqrt(points))")
    p.add_argument("--pose-threshold", type=float, default=None,
                   help="RANSAC inlier threshold, original px (default: the preset's, 8)")


def localizer_config(args: argparse.Namespace, base=None):
    """The LocalizerConfig the flags describe: `--localizer` (or `base` when the flag is None),
    then each given flag on top. Unknown names raise UnknownNameError, bad values ConfigError."""
    from dataclasses import replace

    from ..core.errors import ConfigError, UnknownNameError
    from ..pipeline.covisibility import CovisibilityFilterConfig
    from ..pipeline.index import INDEX_PRESETS
    from ..pipeline.localize import localizer_preset

    config = localizer_preset(args.localizer) if args.localizer is not None or base is None else base
    changes = {}
    if args.variant is not None and args.variant in ("light", "heavy"):
        changes["variant"] = args.variant
    if args.ratio is not None:
        changes["ratio"] = args.ratio
    if args.covisibility is not None:
        if args.covisibility < 0:
            raise ConfigError(f"--covisibility must be >= 0, got {args.covisibility}")
        changes["covisibility"] = CovisibilityFilterConfig(top_images=args.covisibility) if args.covisibility else None
    index = config.index
    if args.index is not None:
        if args.index not in INDEX_PRESETS:
            raise UnknownNameError("index preset", args.index, INDEX_PRESETS)
        index = INDEX_PRESETS[args.index]
    index_changes = {k: getattr(args, k) for k in ("nprobe", "nlist") if getattr(args, k) is not None}
    if args.index is not None or index_changes:
        changes["index"] = replace(index, **index_changes)
    if args.pose_threshold is not None:
        if not args.pose_threshold > 0:
            raise ConfigError(f"--pose-threshold must be > 0 px, got {args.pose_threshold}")
        changes["pose"] = replace(config.pose, max_reproj_error=args.pose_threshold)
    return replace(config, **changes)


def map_feature_config(args: argparse.Namespace, model):
    """(FeatureConfig, FeatureStore folder or None) for a stage that consumes the map `model`:
    the map's own record (map.json beside it, written by `map triangulate` / `map attach`), then
    the flags given on top; the project default when the model has no map.json. The store is
    the map's only while the flags leave its feature as recorded."""
    from dataclasses import replace

    from ..pipeline.features.registry import DEFAULT_FEATURE
    from ..storage.map_info import read_map_info

    info = read_map_info(model)
    base = info.feature if info is not None else DEFAULT_FEATURE
    feature = replace(base, **feature_overrides(args))
    store = info.features if info is not None and feature == info.feature else None
    return feature, store


# ----------------------------------------------------------------------------- fusion


def add_fusion_args(p: argparse.ArgumentParser) -> None:
    """`--lambda`, `--truncation`, `--normalize`, `--global-scale`: overrides of a fusion preset."""
    p.add_argument("--lambda", dest="lambda_", type=float, default=None, help="weight of the local descriptor, [0, 1]")
    p.add_argument("--truncation", default=None, help="random-K, first, center, last, gaussian-K, pca")
    p.add_argument("--normalize", default=None, help="none, before, after, both")
    p.add_argument("--global-scale", default=None, help="none (paper) or unit")


def fusion_from_args(base, args):
    """`base` (a FusionConfig) with the fusion flags that were given."""
    from .localize_set import fusion_config

    return fusion_config(base, args.lambda_, args.truncation, args.normalize, args.global_scale)

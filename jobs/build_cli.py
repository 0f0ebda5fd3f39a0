"""`fuseloc map build MODEL --images DIR --store STORE ...`: the distributed codebook build.

    fuseloc map build maps/map-sift-k1024-r800-mnn/model --images data/fountain/images \\
        --store stores/fountain --feature sift --max-keypoints 1024 --resize-max 800 \\
        --feature-dir maps/map-sift-k1024-r800-mnn/features/sift-k1024-r800 --lambda 0.5

Prints the published version id. Runs on a local Ray cluster, or on the cluster `--address` /
`$RAY_ADDRESS` names. `map` belongs to jobs/map_cli.py, which calls `register_build` here.
"""
from __future__ import annotations

import argparse

from .cli_options import (
    add_feature_dir_arg,
    add_fusion_args,
    add_local_feature_args,
    add_ray_args,
    fusion_from_args,
    map_feature_config,
)


def register_build(map_subparsers) -> None:
    """Add `build` to the `fuseloc map` actions."""
    p = map_subparsers.add_parser(
        "build", help="build and publish a codebook version on Ray (fused descriptors, streamed reduce)",
        description="Extract (or reuse) local and global features of the model's database images in a Ray "
                    "actor pool, fuse each observation, reduce per-point sums range by range into the Zarr "
                    "codebook store and publish a new version. Re-running with the same --spill-dir resumes.")
    p.add_argument("model", metavar="MODEL",
                   help="COLMAP model of the map (its points2D are the local features' keypoints)")
    p.add_argument("--images", required=True, metavar="DIR",
                   help="images folder (the model's image names are relative to it)")
    p.add_argument("--store", required=True, help="codebook store (folder or URL) the version is published to")
    p.add_argument("--preset", default="cpu", metavar="NAME", help="build preset: cpu-small, cpu, gpu (default: cpu)")
    add_local_feature_args(p, feature=None, resize_max=None, inherited="the map's, from map.json")
    add_feature_dir_arg(p, "precomputed features to reuse; default: the map's, from map.json")
    p.add_argument("--global", dest="global_preset", default=None, metavar="NAME",
                   help="global descriptor preset: vlad-aliked-64, gem-aliked, megaloc, ... "
                        "(default: VLAD over the local features)")
    p.add_argument("--vlad-clusters", type=int, default=None, metavar="K",
                   help="VLAD vocabulary size (default: 64 for the default global descriptor)")
    add_fusion_args(p, preset="default")
    p.add_argument("--chunk-points", type=int, default=None, metavar="N",
                   help="points per store chunk (also the reduce's unit; default: the build preset's)")
    p.add_argument("--shard-images", type=int, default=None, metavar="N",
                   help="images per shard (default: the build preset's)")
    p.add_argument("--actors", type=int, default=None, metavar="N",
                   help="maximum actor-pool size (default: the build preset's)")
    p.add_argument("--gpus-per-actor", type=float, default=None, metavar="N",
                   help="GPUs reserved per actor (networks on cuda if > 0; default: the build preset's)")
    p.add_argument("--fit-sample", type=int, default=None, metavar="N",
                   help="images the global descriptor is fitted on (default: the build preset's)")
    p.add_argument("--spill-dir", default=None, metavar="DIR",
                   help="resumable work folder (default: STORE.spill)")
    p.add_argument("--keep-spill", action="store_true", help="keep the work folder after publishing")
    p.add_argument("--skip-bad-images", action="store_true",
                   help="skip unreadable database images (logged and listed in the version's meta) instead of failing")
    add_ray_args(p)
    p.set_defaults(func=_build)


def config_from_args(args: argparse.Namespace):
    """The BuildConfig the flags describe (the preset, then the flags that were given)."""

    from ..pipeline.fusion import fusion_preset
    from ..pipeline.global_features.registry import global_config, vlad_for
    from .build.config import build_preset

    feature, _ = map_feature_config(args, args.model)
    if args.global_preset:
        global_ = global_config(args.global_preset)
    else:  # VLAD over the build's own local features: no second network to run
        global_ = vlad_for(feature, args.vlad_clusters) if args.vlad_clusters is not None else vlad_for(feature)
    fusion = fusion_from_args(fusion_preset(args.fusion), args)
    changes = {"feature": feature, "global_": global_, "fusion": fusion, "keep_spill": args.keep_spill,
               "skip_bad_images": args.skip_bad_images}
    for flag, field in (("chunk_points", "chunk_points"), ("shard_images", "shard_images"), ("actors", "actors_max"),
                        ("gpus_per_actor", "gpus_per_actor"), ("fit_sample", "fit_sample_images")):
        if getattr(args, flag) is not None:
            changes[field] = getattr(args, flag)
    if args.actors is not None:
        changes["actors_min"] = min(args.actors, build_preset(args.preset).actors_min)
    return build_preset(args.preset, **changes)


def _build(args) -> int:
    from .build_map import build_map
    from .ray_runtime import init_ray

    config = config_from_args(args)
    _, map_store = map_feature_config(args, args.model)
    feature_dir = args.feature_dir if args.feature_dir is not None else map_store
    init_ray(address=args.address, num_cpus=args.num_cpus, temp_dir=args.ray_temp_dir)
    version = build_map(args.model, args.images, args.store, config, feature_dir=feature_dir,
                        spill_dir=args.spill_dir)
    print(version)
    return 0

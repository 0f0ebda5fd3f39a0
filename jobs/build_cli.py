"""`fuseloc map build MODEL --images DIR --store STORE ...`: the distributed codebook build.

    fuseloc map build maps/map-sift-k1024-r800-mnn/model --images data/fountain/images \\
        --store stores/fountain --feature sift --max-keypoints 1024 --resize-max 800 \\
        --feature-dir maps/map-sift-k1024-r800-mnn/features/sift-k1024-r800 --lambda 0.5

Prints the published version id. Runs on a local Ray cluster, or on the cluster `--address` /
`$RAY_ADDRESS` names. `map` belongs to jobs/map_cli.py, which calls `register_build` here.
"""
from __future__ import annotations

import argparse

from .cli_options import add_local_feature_args, map_feature_config


def register_build(map_subparsers) -> None:
    """Add `build` to the `fuseloc map` actions."""
    p = map_subparsers.add_parser(
        "build", help="build and publish a codebook version on Ray (fused descriptors, streamed reduce)",
        description="Extract (or reuse) local and global features of the model's database images in a Ray "
                    "actor pool, fuse each observation, reduce per-point sums range by range into the Zarr "
                    "codebook store and publish a new version. Re-running with the same --spill-dir resumes.")
    p.add_argument("model", help="COLMAP model whose points2D are the local features' keypoints")
    p.add_argument("--images", required=True, help="folder the model's image names are relative to")
    p.add_argument("--store", required=True, help="codebook store (folder or URL)")
    p.add_argument("--preset", default="cpu", help="build preset: cpu-small, cpu, gpu (default: cpu)")
    add_local_feature_args(p, feature=None, resize_max=None)
    p.add_argument("--feature-dir", default=None,
                   help="FeatureStore folder with precomputed features to reuse (default: the map's, from map.json)")
    p.add_argument("--global", dest="global_preset", default=None,
                   help="global descriptor preset (default: VLAD over the local features)")
    p.add_argument("--vlad-clusters", type=int, default=64, help="VLAD vocabulary size for the default (default: 64)")
    p.add_argument("--fusion", default="paper", help="fusion preset: paper, vanilla, unit-global, ... (default: paper)")
    p.add_argument("--lambda", dest="lambda_", type=float, default=None, help="override the preset's lambda")
    p.add_argument("--truncation", default=None, help="override the truncation (random-0, first, pca, ...)")
    p.add_argument("--chunk-points", type=int, default=None, help="points per chunk / reduce range")
    p.add_argument("--shard-images", type=int, default=None, help="images per shard")
    p.add_argument("--actors", type=int, default=None, help="maximum actor-pool size")
    p.add_argument("--gpus-per-actor", type=float, default=None, help="GPUs per actor (networks on cuda if > 0)")
    p.add_argument("--fit-sample", type=int, default=None, help="images the global model is fitted on")
    p.add_argument("--spill-dir", default=None, help="resumable work folder (default: <store>.spill)")
    p.add_argument("--keep-spill", action="store_true", help="keep the spill folder after publishing")
    p.add_argument("--skip-bad-images", action="store_true",
                   help="skip unreadable database images (logged and listed in the version's meta) instead of failing")
    p.add_argument("--address", default=None, help="Ray cluster to join (default: $RAY_ADDRESS, else a local one)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of a local cluster (default: all)")
    p.add_argument("--ray-temp-dir", default=None, help="temp folder of a local cluster")
    p.set_defaults(func=_build)


def config_from_args(args: argparse.Namespace):
    """The BuildConfig the flags describe (the preset, then the flags that were given)."""
    from dataclasses import replace

    from ..pipeline.fusion import TruncationConfig, fusion_preset
    from ..pipeline.global_features.registry import global_config, vlad_for
    from .build.config import build_preset

    feature, _ = map_feature_config(args, args.model)
    if args.global_preset:
        global_ = global_config(args.global_preset)
    else:  # VLAD over the build's own local features: no second network to run
        global_ = vlad_for(feature, args.vlad_clusters)
    fusion = fusion_preset(args.fusion)
    if args.lambda_ is not None:
        fusion = replace(fusion, lambda_=args.lambda_)
    if args.truncation is not None:
        fusion = replace(fusion, truncation=TruncationConfig(args.truncation))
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

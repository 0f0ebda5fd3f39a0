"""`fuseloc global extract`: global (place-recognition) descriptors of a dataset's images.

    fuseloc global extract data/fountain/dataset.json --preset vlad-sift-64 --names db --out runs/fountain
"""
from __future__ import annotations

from .cli_options import add_feature_dir_arg, add_local_feature_args, add_manifest_arg, feature_overrides
from ..pipeline.global_features.registry import DEFAULT_PRESET


def _global_extract(args) -> int:
    from ..core.features import FeatureConfig
    from ..pipeline.global_features.registry import global_config
    from .localize_set import extract_global, vlad_for

    config = global_config(args.preset)
    overrides = feature_overrides(args)
    if config.name == "vlad" and overrides:  # VLAD over the local features named by the flags
        base = FeatureConfig(config.local, config.local_max_keypoints, config.resize_max)
        config = vlad_for(FeatureConfig(**{**base.__dict__, **overrides}), config.num_clusters)
    path = extract_global(args.manifest, config, args.out, names=args.names, feature_dir=args.feature_dir,
                          overwrite=args.overwrite)
    print(path)
    return 0


def register(subparsers) -> None:
    g = subparsers.add_parser("global", help="global (place-recognition) descriptors of a dataset")
    gsub = g.add_subparsers(dest="global_command", metavar="ACTION", required=True)
    ge = gsub.add_parser("extract", help="database or query global descriptors -> global-TAG-SET.npz",
                         description="For the database, a method fitted on it (VLAD vocabulary, PCA) is fitted "
                                     "and its state stored; queries use the database file's state.")
    add_manifest_arg(ge)
    ge.add_argument("--preset", default=DEFAULT_PRESET, metavar="NAME",
                    help="global descriptor preset: vlad-sift-64, vlad-aliked-64, gem-aliked, megaloc, ... "
                         f"(default: {DEFAULT_PRESET})")
    ge.add_argument("--names", default="db", choices=["db", "queries"],
                    help="which images: the database's or the queries (default: db)")
    ge.add_argument("--out", required=True, help="output folder")
    add_feature_dir_arg(ge, "VLAD's local features; default: OUT/features")
    ge.add_argument("--overwrite", action="store_true", help="recompute even if the output file exists")
    add_local_feature_args(ge, feature=None, resize_max=None, inherited="the VLAD preset's")
    ge.set_defaults(func=_global_extract)

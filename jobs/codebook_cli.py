"""`fuseloc codebook ...`: fused codebooks.

    fuseloc codebook build --model runs/fountain/map-.../model --global runs/fountain/global-...-db.npz \\
        --fusion paper --lambda 0.3 --out runs/fountain      # features: from the map's map.json
"""
from __future__ import annotations

from .cli_options import add_fusion_args, add_local_feature_args, fusion_from_args, map_feature_config


def _codebook_build(args) -> int:
    from pathlib import Path

    from ..pipeline.fusion import fusion_preset
    from .localize_set import FEATURES_DIR, build_codebook_stage

    feature, map_store = map_feature_config(args, args.model)
    if args.feature_dir:
        feature_dir = Path(args.feature_dir)
    elif map_store is not None:  # the map's store is <feature_dir>/<feature tag>
        feature_dir = map_store.parent
    else:
        feature_dir = Path(args.out) / FEATURES_DIR
    fusion = fusion_from_args(fusion_preset(args.fusion), args)
    print(build_codebook_stage(args.model, feature, feature_dir, args.global_descriptors, fusion, args.out,
                               overwrite=args.overwrite))
    return 0


def register(subparsers) -> None:
    c = subparsers.add_parser("codebook", help="fused codebooks")
    csub = c.add_subparsers(dest="codebook_command", metavar="ACTION", required=True)
    cb = csub.add_parser("build", help="COLMAP model + local features + database globals -> codebook-....npz")
    cb.add_argument("--model", required=True, help="COLMAP model whose points2D are the stored keypoints")
    cb.add_argument("--global", dest="global_descriptors", required=True, help="database global descriptors (.npz)")
    cb.add_argument("--fusion", default="paper", help="fusion preset: paper, vanilla, unit-global, ... (default: paper)")
    cb.add_argument("--out", required=True, help="output folder")
    cb.add_argument("--feature-dir", default=None,
                    help="local features folder (default: the map's, from map.json beside the model; else OUT/features)")
    cb.add_argument("--overwrite", action="store_true", help="rebuild even if the file exists")
    add_local_feature_args(cb, feature=None, resize_max=None)
    add_fusion_args(cb)
    cb.set_defaults(func=_codebook_build)

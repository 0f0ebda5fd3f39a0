"""`fuseloc map triangulate|attach MANIFEST ...`: the geometry of a map.

    fuseloc map triangulate data/fountain/dataset.json --feature aliked-n16 --matcher mnn --out maps/
    fuseloc map attach data/cambridge/KingsCollege/dataset.json --feature sift --radius 5 --out maps/

`triangulate` builds 3D points for the manifest's model of known poses; `attach` re-expresses
the manifest's shipped SfM model with our features. Both print the model's statistics and the
path of the model folder they wrote (its points2D index the stored keypoints).
"""
from __future__ import annotations

import argparse
import json
import logging

from .cli_options import add_feature_dir_arg, add_local_feature_args, add_manifest_arg, local_feature_config

logger = logging.getLogger(__name__)


def _add_feature_args(p: argparse.ArgumentParser) -> None:
    add_manifest_arg(p)
    add_local_feature_args(p)
    p.add_argument("--out", required=True,
                   help="output folder (the map goes to a subfolder named after its configuration)")
    add_feature_dir_arg(p, "reused when it holds the images' features; default: the map's features/ subfolder")


def _manifest(path):
    from ..storage.manifest import load_manifest

    return load_manifest(path).check().resolve()


def _report(model_path) -> None:
    from ..storage.colmap import model_stats, read_model

    stats = model_stats(read_model(model_path))
    print(json.dumps(stats, indent=2))
    print(model_path)


def _triangulate(args) -> int:
    from ..pipeline.matchers import MatcherConfig
    from ..pipeline.triangulation import TriangulationConfig, triangulate_map

    manifest = _manifest(args.manifest)
    feature = local_feature_config(args)
    matcher = MatcherConfig(name=args.matcher, ratio=args.ratio if args.ratio > 0 else None)
    config = TriangulationConfig(
        max_epipolar_error=args.max_epipolar_error,
        min_tri_angle_deg=args.min_tri_angle,
        filter_max_reproj_error=args.max_reproj_error,
        ignore_two_view_tracks=not args.two_view_tracks,
        final_max_reproj_error=args.final_max_reproj_error,
    )
    model = triangulate_map(manifest.images, manifest.model, feature, matcher, args.out, pairs=args.pairs,
                            config=config, feature_dir=args.feature_dir)
    _report(model)
    return 0


def _attach(args) -> int:
    from ..pipeline.sfm_attach import attach_features_to_model

    manifest = _manifest(args.manifest)
    model = attach_features_to_model(manifest.images, manifest.model, local_feature_config(args), args.out,
                                     radius_px=args.radius, min_track_length=args.min_track_length,
                                     feature_dir=args.feature_dir)
    _report(model)
    return 0


def register(subparsers) -> None:
    parser = subparsers.add_parser("map", help="map geometry: triangulate known poses, attach features to SfM")
    sub = parser.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    from .build_cli import register_build; register_build(sub)  # noqa: E702  `map build` (jobs/build_cli.py)
    from .update_map import register_update; register_update(sub)  # noqa: E702  `map update` (jobs/update_map.py)

    tri = sub.add_parser("triangulate", help="triangulate 3D points for a model of known poses",
                         description="Extract features, match covisible pairs, verify matches against the "
                                     "known poses and triangulate with COLMAP (poses fixed). Pixel thresholds "
                                     "are at the detection resolution (--resize-max).")
    _add_feature_args(tri)
    tri.add_argument("--matcher", default="mnn", help="2D-2D matcher (database pairs): mnn or lightglue (default: mnn)")
    tri.add_argument("--ratio", type=float, default=0.8,
                     help="Lowe ratio test (2D-2D matches, mnn only; 0: off; default: 0.8)")
    tri.add_argument("--pairs", default=None, metavar="FILE",
                     help="hloc pair file: name0 name1 per line (default: pairs from pose covisibility)")
    tri.add_argument("--max-epipolar-error", type=float, default=4.0, metavar="PX",
                     help="Sampson inlier threshold of the match verification (px; default: 4)")
    tri.add_argument("--max-reproj-error", type=float, default=4.0, metavar="PX",
                     help="reprojection error threshold of COLMAP's track filter (px; default: 4)")
    tri.add_argument("--min-tri-angle", type=float, default=1.5, metavar="DEG",
                     help="minimum triangulation angle (degrees; default: 1.5)")
    tri.add_argument("--two-view-tracks", action="store_true", help="also create points seen in two images only")
    tri.add_argument("--final-max-reproj-error", type=float, default=None, metavar="PX",
                     help="reprojection error threshold of an extra final filter (px; default: off)")
    tri.set_defaults(func=_triangulate)

    att = sub.add_parser("attach", help="attach our features to the manifest's shipped SfM model",
                         description="Detect features on each registered image and move every SfM "
                                     "observation to the nearest keypoint within --radius (original pixels).")
    _add_feature_args(att)
    att.add_argument("--radius", type=float, default=5.0, metavar="PX",
                     help="attach radius (original px; default: 5)")
    att.add_argument("--min-track-length", type=int, default=2, metavar="N",
                     help="minimum observations per point (fewer: dropped; default: 2)")
    att.set_defaults(func=_attach)

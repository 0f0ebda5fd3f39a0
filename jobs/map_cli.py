"""`fuseloc map triangulate|attach|build|update ...`: a map's geometry and its codebook store.

    fuseloc map triangulate data/fountain/dataset.json --feature aliked-n16 --matcher mnn --out maps/
    fuseloc map attach data/cambridge/KingsCollege/dataset.json --feature sift --radius 5 --out maps/

`triangulate` builds 3D points for the manifest's model of known poses (feature extraction and
pair matching on `--actors` Ray workers, jobs/map_geometry.py; `--actors 0`: in this process);
`attach` re-expresses the manifest's shipped SfM model with our features. Both print the model's
statistics and the path of the model folder they wrote (its points2D index the stored keypoints).

    fuseloc map build maps/map-aliked-n16-k1024-r1024-mnn/model --images data/fountain/images --store stores/fountain
    fuseloc map update maps/map-aliked-n16-k1024-r1024-mnn --new-model new/model --images data/fountain/images \\
        --store stores/fountain --out maps/update-1

`build` (jobs/build_map.py) publishes a codebook version from the map on Ray, reading the
feature settings and store from the map's map.json; `update` (jobs/update_map.py) adds posed
images to the map and publishes a child version. Both run on a local Ray cluster, or on the
cluster `--address` / `$RAY_ADDRESS` names, and print the version id.
"""
from __future__ import annotations

import argparse
import json
import logging
from dataclasses import replace

from .cli_options import (
    add_actors_arg,
    add_feature_dir_arg,
    add_fusion_args,
    add_local_feature_args,
    add_manifest_arg,
    add_ray_args,
    add_version_arg,
    fusion_from_args,
    local_feature_config,
    map_feature_config,
    renamed,
)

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


def geometry_config(args: argparse.Namespace):
    """The GeometryConfig of `--actors` (None: the measured default)."""
    from .map_geometry import GeometryConfig

    return GeometryConfig(actors=args.actors)


def ray_init_args(args: argparse.Namespace) -> dict:
    """`init_ray`'s arguments from `add_ray_args`' flags."""
    return {"address": args.address, "num_cpus": args.num_cpus, "temp_dir": args.ray_temp_dir}


def triangulation_config(args: argparse.Namespace):
    """`map triangulate`'s TriangulationConfig: the map preset (`MAP_TRIANGULATION`, what `fuseloc
    run` builds) with the flags given on the command line."""
    from ..pipeline.triangulation import MAP_TRIANGULATION

    given = {"max_epipolar_error": args.max_epipolar_error, "min_inliers": args.min_inliers,
             "min_tri_angle_deg": args.min_tri_angle, "filter_max_reproj_error": args.max_reproj_error,
             "final_max_reproj_error": args.final_max_reproj_error,
             "ignore_two_view_tracks": None if args.two_view_tracks is None else not args.two_view_tracks}
    return replace(MAP_TRIANGULATION, **{k: v for k, v in given.items() if v is not None})


def _triangulate(args) -> int:
    from ..pipeline.matchers import MatcherConfig
    from .map_geometry import triangulate_map_on_ray

    manifest = _manifest(args.manifest)
    geometry = geometry_config(args)
    feature = local_feature_config(args)
    matcher = MatcherConfig(name=args.matcher, ratio=args.ratio if args.ratio > 0 else None)
    model = triangulate_map_on_ray(manifest.images, manifest.model, feature, matcher, args.out, pairs=args.pairs,
                                   config=triangulation_config(args), feature_dir=args.feature_dir,
                                   geometry=geometry, ray_init=ray_init_args(args))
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


def add_geometry_args(p: argparse.ArgumentParser) -> None:
    """The Ray flags of the map geometry job (jobs/map_geometry.py): `--actors` and the cluster."""
    from .map_geometry import AUTO_ACTORS, GeometryConfig

    default = GeometryConfig()
    add_actors_arg(p, f"Ray workers that extract features and match pairs; 0: all in this process, without Ray; "
                      f"default: {AUTO_ACTORS} for maps of {default.ray_min_images} images or more, else 0, the "
                      f"fastest measured, docs/scale.md")
    add_ray_args(p)


def register(subparsers) -> None:
    parser = subparsers.add_parser("map", help="map geometry: triangulate known poses, attach features to SfM")
    sub = parser.add_subparsers(dest="map_command", metavar="ACTION", required=True)
    _register_build(sub)
    _register_update(sub)

    tri = sub.add_parser("triangulate", help="triangulate 3D points for a model of known poses",
                         description="Extract features, match covisible pairs, verify matches against the "
                                     "known poses and triangulate with COLMAP (poses fixed). Extraction and "
                                     "matching run on Ray workers (--actors) and resume where a killed run "
                                     "stopped. The defaults are the map settings `fuseloc run` uses; pixel thresholds are "
                                     "at the detection resolution (--resize-max).")
    _add_feature_args(tri)
    tri.add_argument("--matcher", default="mnn", help="2D-2D matcher (database pairs): mnn or lightglue (default: mnn)")
    tri.add_argument("--ratio", type=float, default=0.8,
                     help="Lowe ratio test (2D-2D matches, mnn only; 0: off; default: 0.8)")
    tri.add_argument("--pairs", default=None, metavar="FILE",
                     help="hloc pair file: name0 name1 per line (default: pairs from pose covisibility)")
    # Defaults: the map preset, MAP_TRIANGULATION (None here: "not given", resolved by triangulation_config).
    tri.add_argument("--max-epipolar-error", type=float, default=None, metavar="PX",
                     help="Sampson inlier threshold of the match verification (px; default: 4)")
    tri.add_argument("--min-inliers", type=int, default=None, metavar="N",
                     help="pairs with fewer verified matches are not used (default: 8)")
    tri.add_argument("--max-reproj-error", type=float, default=None, metavar="PX",
                     help="reprojection error threshold of COLMAP's track filter (px; default: 4)")
    tri.add_argument("--min-tri-angle", type=float, default=None, metavar="DEG",
                     help="minimum triangulation angle (degrees; default: 1.5)")
    tri.add_argument("--two-view-tracks", action=argparse.BooleanOptionalAction, default=None,
                     help="create points seen in two images only too (default: on; COLMAP's own default is off)")
    tri.add_argument("--final-max-reproj-error", type=float, default=None, metavar="PX",
                     help="reprojection error threshold of an extra final filter (px; default: off)")
    add_geometry_args(tri)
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


# ----------------------------------------------------------------------------- build, update


def _register_build(map_subparsers) -> None:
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
                   help="global descriptor preset: vlad-sift-64, vlad-aliked-64, gem-aliked, megaloc, ... "
                        "(default: VLAD over the local features)")
    p.add_argument("--vlad-clusters", type=int, default=None, metavar="K",
                   help="VLAD vocabulary size (default: 64 for the default global descriptor)")
    add_fusion_args(p, preset="default")
    p.add_argument("--chunk-points", type=int, default=None, metavar="N",
                   help="points per store chunk (also the reduce's unit; default: the build preset's)")
    p.add_argument("--shard-images", type=int, default=None, metavar="N",
                   help="images per shard (default: the build preset's)")
    add_actors_arg(p, "default: the build preset's")
    p.add_argument("--gpus-per-actor", type=float, default=None, metavar="N",
                   help="GPUs reserved per actor (networks on cuda if > 0; default: the build preset's)")
    p.add_argument("--fit-sample", type=int, default=None, metavar="N",
                   help="images the global descriptor is fitted on (default: the build preset's)")
    p.add_argument("--truncation-fit", type=int, default=None, metavar="N",
                   help="images a fitted truncation (pca, pcaw) is fitted on (default: the build preset's, 1024)")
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
                        ("gpus_per_actor", "gpus_per_actor"), ("fit_sample", "fit_sample_images"),
                        ("truncation_fit", "truncation_fit_images")):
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


def _register_update(map_subparsers) -> None:
    p = map_subparsers.add_parser(
        "update", help="add posed database images to a map and publish the codebook's child version",
        description="Extract the new images' features, match them with their covisible old and new images, "
                    "triangulate with the old points kept, add the new observations' fused descriptors to the "
                    "stored sums and publish a child version that shares untouched chunks with its parent.")
    p.add_argument("map", metavar="MAP", help="map folder the parent version was built from (model/, map.json)")
    p.add_argument("--new-model", required=True, metavar="MODEL",
                   help="COLMAP model of the new images (their poses and cameras; no points needed)")
    renamed(p, "--new-images", "--new-model", " (it takes the new images' COLMAP model; the images are in --images)")
    p.add_argument("--images", required=True, metavar="DIR",
                   help="images folder (the model's image names are relative to it)")
    p.add_argument("--store", required=True, help="codebook store (folder or URL) the child version is published to")
    p.add_argument("--out", required=True, help="output folder (the updated map)")
    add_version_arg(p, "the parent; default: the latest")
    p.add_argument("--shard-images", type=int, default=None, metavar="N", help="images per shard (default: the cpu build preset's)")
    add_actors_arg(p, "default: the cpu build preset's")
    p.add_argument("--spill-dir", default=None, metavar="DIR", help="resumable work folder (default: OUT/spill)")
    p.add_argument("--keep-spill", action="store_true", help="keep the work folder after publishing")
    add_ray_args(p)
    p.set_defaults(func=_update)


def _update(args) -> int:
    from .build.config import BuildConfig
    from .ray_runtime import init_ray

    changes = {"keep_spill": args.keep_spill}
    if args.shard_images is not None:
        changes["shard_images"] = args.shard_images
    if args.actors is not None:
        changes.update(actors_max=args.actors, actors_min=min(1, args.actors))
    config = BuildConfig(**changes)
    init_ray(address=args.address, num_cpus=args.num_cpus, temp_dir=args.ray_temp_dir)
    from .update_map import update_map

    print(update_map(args.map, args.new_model, args.images, args.store, args.out, args.version, config,
                     args.spill_dir))
    return 0

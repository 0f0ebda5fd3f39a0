"""Incremental map update vs. full rebuild, on one Strecha scene or a dataset's database images.

The images (sorted by name) split into an initial map (the first N) and a batch (the last k).
With `--dataset` (a fuseloc dataset manifest, e.g. the rendered city) the database images of
its model are used and the batch is the last `--new-fraction` of them by name: for the rendered
city that is whole trajectory segments (the last frames of the drive, every camera of a frame),
as a vehicle adding a day's drive would. Features then come from a shared FeatureStore
(`--feature-dir`, default `outputs/bench/<dataset folder>/features` where it exists) so the
benchmark's cached features are reused; the triangulation settings there follow that benchmark
(two-view tracks kept, 8 inliers per pair).
Local features of every image are extracted first and shared, so neither timing includes
feature extraction (reported separately, per image). Then:

- initial: `triangulate_map` over the N images + `build_map` (Ray) -> v1 (not timed);
- update:  `update_map` (geometry of the k new images + codebook child of v1) -> v2 (timed,
  per stage);
- rebuild: `triangulate_map` over the N + k images + `build_map` into a fresh store (timed);
- the codebook update once more (same parent), timed with Ray's workers warm.

It prints the timings and how far the update agrees with the rebuild's geometry (points,
identical tracks, shared observations) and how many chunks the update shared with its parent.

    .venv/bin/python -m bench.update_map --scene Herz-Jesus-P25 --new 5
    .venv/bin/python -m bench.update_map --dataset outputs/city-small --new-fraction 0.1

Measured 2026-12-14 with the second command (30 new of 304 images; the issue's bar: update at
most 25% of a rebuild). Quiet machine (load 0.3-2.7), three runs: 12.9% (15.3 vs 118.6 s),
20.5% (12.5 vs 60.8 s), 29.7% (17.4 vs 58.6 s); median 20.5%. Geometry CPU time 14.7-21.2% of the
rebuild's. Under load (6-11) earlier: 20.4%, 33.6%, 20.0%. The spread is the update's fixed cost
(Ray Data start-up and the codebook child's publication, 5.5-7 s of the ~12-17 s) against a
rebuild that itself swings 59-119 s. Every run: 440 touched + 3,401 new points, 7,887 new
observations, 64 of 101 chunks shared with the parent; 96% of the update's tracks identical to
the rebuild's, 98% of its observations shared.
"""
from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import pycolmap

from bench.common import ROOT, STRECHA
from fuseloc.jobs.build import BuildConfig
from fuseloc.jobs.build_map import build_map
from fuseloc.jobs.ray_runtime import init_ray
from fuseloc.jobs.update_map import update_codebook
from fuseloc.pipeline.features.extract import extract_features
from fuseloc.pipeline.features.registry import default_config
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.global_features.base import GlobalConfig
from fuseloc.pipeline.map_update import update_map_geometry
from fuseloc.pipeline.matchers import MatcherConfig
from fuseloc.pipeline.triangulation import (
    MAP_TRIANGULATION,
    MapPaths,
    TriangulationConfig,
    triangulate_map,
)
from fuseloc.storage.codebook_store import CodebookStore
from fuseloc.storage.colmap import add_posed_image, read_model
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.strecha import import_strecha


def _subset(reference, names):
    by_name = {im.name: im for im in reference.images.values()}
    rec = pycolmap.Reconstruction()
    for name in names:
        add_posed_image(rec, name, by_name[name].camera, by_name[name].cam_from_world())
    return rec


def _tracks(rec):
    return {frozenset((rec.image(e.image_id).name, e.point2D_idx) for e in p.track.elements)
            for p in rec.points3D.values()}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", default="fountain-P11")
    parser.add_argument("--new", type=int, default=3, help="images in the batch (the last k)")
    parser.add_argument("--dataset", type=Path, default=None,
                        help="a dataset manifest (file or folder) instead of --scene: its database images")
    parser.add_argument("--new-fraction", type=float, default=None,
                        help="batch = this fraction of the images, the last by name (instead of --new)")
    parser.add_argument("--feature-dir", type=Path, default=None,
                        help="shared features folder (its <tag> subfolder is the FeatureStore)")
    parser.add_argument("--max-keypoints", type=int, default=None, help="default 512 (scene), 1024 (dataset)")
    parser.add_argument("--resize-max", type=int, default=None, help="default 640 (scene), 1024 (dataset)")
    parser.add_argument("--vlad-clusters", type=int, default=None, help="default 8 (scene), 64 (dataset)")
    parser.add_argument("--shard-images", type=int, default=4)
    parser.add_argument("--chunk-points", type=int, default=256)
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    out = args.out or Path(tempfile.mkdtemp(prefix="bench_update_"))
    dataset = args.dataset is not None
    keypoints = args.max_keypoints or (1024 if dataset else 512)
    resize_max = args.resize_max or (1024 if dataset else 640)
    init_ray(num_cpus=2, temp_dir=out / "ray")
    feature = default_config("sift", max_keypoints=keypoints, resize_max=resize_max)
    global_ = GlobalConfig(name="vlad", num_clusters=args.vlad_clusters or (64 if dataset else 8), local="sift",
                           local_max_keypoints=keypoints, resize_max=resize_max)
    config = BuildConfig(feature=feature, global_=global_, fusion=FusionConfig(lambda_=0.5),
                         chunk_points=args.chunk_points, shard_images=args.shard_images, actors_min=1,
                         actors_max=1, fit_sample_images=None)
    matcher = MatcherConfig("mnn", ratio=0.8)
    if dataset:
        manifest = load_manifest(args.dataset).resolve()
        label = f"dataset {args.dataset}"
        feature_dir = args.feature_dir
        if feature_dir is None:
            cached = ROOT / "outputs" / "bench" / Path(args.dataset).resolve().name / "features"
            feature_dir = cached if cached.is_dir() else out / "features"
        # the settings of the benchmark map whose features are cached (bench/localize: map.json)
        triangulation = MAP_TRIANGULATION
    else:
        # every image is a database image (query_every larger than the scene)
        manifest = load_manifest(import_strecha(STRECHA / args.scene, out / "dataset", query_every=1000,
                                                query_remainder=999)).resolve()
        label = f"scene {args.scene}"
        feature_dir = args.feature_dir or out / "features"
        triangulation = TriangulationConfig()
    reference = read_model(manifest.model)
    names = sorted(im.name for im in reference.images.values())
    k = round(args.new_fraction * len(names)) if args.new_fraction is not None else args.new
    if not 1 <= k < len(names) - 1:
        parser.error(f"batch of {k} images out of {len(names)}: need 1 <= k <= {len(names) - 2}")
    initial, batch = names[:-k], names[-k:]
    t = time.perf_counter()
    store_root = extract_features(manifest.images, names, feature, feature_dir)
    t_features = time.perf_counter() - t

    model0 = triangulate_map(manifest.images, _subset(reference, initial), feature, matcher,
                             out / "map0", config=triangulation, feature_dir=feature_dir)
    features = json.loads(MapPaths(model0.parent).info.read_text())["features"]
    v1 = build_map(model0, manifest.images, out / "store", config, feature_dir=features, progress=False)

    # CPU time of this process beside the wall time: the geometry runs here (the codebook on Ray
    # workers, so it has wall time only), and on a shared machine wall time follows the load
    t, c = time.perf_counter(), time.process_time()
    update_map_geometry(model0.parent, _subset(reference, batch), manifest.images, out / "map1")
    t_geometry, c_geometry = time.perf_counter() - t, time.process_time() - c
    t = time.perf_counter()
    v2 = update_codebook(out / "map1", manifest.images, out / "store", v1, config, progress=False)
    t_codebook = time.perf_counter() - t

    t, c = time.perf_counter(), time.process_time()
    union = triangulate_map(manifest.images, _subset(reference, names), feature, matcher,
                            out / "rebuild", config=triangulation, feature_dir=feature_dir)
    t_rebuild_geometry, c_rebuild_geometry = time.perf_counter() - t, time.process_time() - c
    t = time.perf_counter()
    build_map(union, manifest.images, out / "rebuild_store", config, feature_dir=features, progress=False)
    t_rebuild_codebook = time.perf_counter() - t

    # Ray's worker start-up lands on whichever job runs first after the initial build: run the
    # codebook update once more (same parent, another child) now that the workers are warm.
    t = time.perf_counter()
    update_codebook(out / "map1", manifest.images, out / "store", v1, config, progress=False)
    t_codebook_warm = time.perf_counter() - t

    rec_u, rec_s = read_model(out / "map1" / "model"), read_model(union)
    tu, ts = _tracks(rec_u), _tracks(rec_s)
    ou, os_ = set().union(*tu), set().union(*ts)
    child = CodebookStore(out / "store").open(v2)
    update = child.meta["update"]
    chunks = -(-child.num_points // child.chunk_points)
    store = CodebookStore(out / "store")
    pdata, cdata = out / "store" / store.manifest(v1)["data"], out / "store" / store.manifest(v2)["data"]
    shared = sum((pdata / "sums" / "c" / str(k) / "0").exists()
                 and (pdata / "sums" / "c" / str(k) / "0").samefile(cdata / "sums" / "c" / str(k) / "0")
                 for k in range(chunks))
    total = t_geometry + t_codebook
    rebuild = t_rebuild_geometry + t_rebuild_codebook
    print(f"{label}: N={len(initial)} + k={len(batch)} images (batch {batch[0]} .. {batch[-1]}), sift {keypoints} @ "
          f"{resize_max} px, mnn ratio 0.8, vlad {global_.num_clusters}, chunk_points {args.chunk_points}; "
          f"features {store_root}: {t_features / len(names):.2f} s/image (excluded below)")
    print(f"update : geometry {t_geometry:6.1f} s + codebook {t_codebook:6.1f} s = {t_geometry + t_codebook:6.1f} s "
          f"(codebook again, warm workers: {t_codebook_warm:.1f} s)")
    print(f"rebuild: geometry {t_rebuild_geometry:6.1f} s + codebook {t_rebuild_codebook:6.1f} s = "
          f"{rebuild:6.1f} s")
    print(f"update / rebuild: {100 * total / rebuild:.1f}% (geometry {100 * t_geometry / t_rebuild_geometry:.1f}%, "
          f"codebook {100 * t_codebook / t_rebuild_codebook:.1f}%; with the warm codebook "
          f"{100 * (t_geometry + t_codebook_warm) / rebuild:.1f}%)")
    print(f"geometry CPU time (this process): update {c_geometry:.1f} s, rebuild {c_rebuild_geometry:.1f} s "
          f"({100 * c_geometry / c_rebuild_geometry:.1f}%)")
    print(f"update: {update['touched_points']} touched + {update['new_points']} new points, "
          f"{update['new_observations']} new observations; {shared} of {chunks} chunks shared with v1")
    print(f"points: update {len(tu)}, rebuild {len(ts)}, identical tracks {len(tu & ts)} "
          f"({100 * len(tu & ts) / len(tu):.0f}% of the update's); observations: update {len(ou)}, rebuild "
          f"{len(os_)}, shared {len(ou & os_)} ({100 * len(ou & os_) / len(ou):.0f}%)")
    print(f"work folder: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

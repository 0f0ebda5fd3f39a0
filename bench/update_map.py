"""Incremental map update vs. full rebuild, on one Strecha scene (all its images as database).

The scene's images (sorted) split into an initial map (the first N) and a batch (the last k).
Local features of every image are extracted first and shared, so neither timing includes
feature extraction (reported separately, per image). Then:

- initial: `triangulate_map` over the N images + `build_map` (Ray) -> v1 (not timed);
- update:  `update_map` (geometry of the k new images + codebook child of v1) -> v2 (timed,
  per stage);
- rebuild: `triangulate_map` over the N + k images + `build_map` into a fresh store (timed);
- the codebook update once more (same parent), timed with Ray's workers warm.

It prints the timings and how far the update agrees with the rebuild's geometry (points,
identical tracks, shared observations) and how many chunks the update shared with its parent.

    .venv/bin/python bench/update_map.py --scene Herz-Jesus-P25 --new 5
"""
from __future__ import annotations

import argparse
import json
import logging
import tempfile
import time
from pathlib import Path

import pycolmap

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
from fuseloc.pipeline.triangulation import MapPaths, triangulate_map
from fuseloc.storage.codebook_store import CodebookStore
from fuseloc.storage.colmap import add_posed_image, read_model
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.strecha import import_strecha

ROOT = Path(__file__).resolve().parents[1]
STRECHA = ROOT.parent / "shared" / "data" / "strecha"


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
    parser.add_argument("--max-keypoints", type=int, default=512)
    parser.add_argument("--resize-max", type=int, default=640)
    parser.add_argument("--chunk-points", type=int, default=256)
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    out = args.out or Path(tempfile.mkdtemp(prefix="bench_update_"))
    init_ray(num_cpus=2, temp_dir=out / "ray")
    feature = default_config("sift", max_keypoints=args.max_keypoints, resize_max=args.resize_max)
    global_ = GlobalConfig(name="vlad", num_clusters=8, local="sift", local_max_keypoints=args.max_keypoints,
                           resize_max=args.resize_max)
    config = BuildConfig(feature=feature, global_=global_, fusion=FusionConfig(lambda_=0.5),
                         chunk_points=args.chunk_points, shard_images=4, actors_min=1, actors_max=1,
                         fit_sample_images=None)
    # every image is a database image (query_every larger than the scene)
    manifest = load_manifest(import_strecha(STRECHA / args.scene, out / "dataset", query_every=1000,
                                            query_remainder=999)).resolve()
    reference = read_model(manifest.model)
    names = sorted(im.name for im in reference.images.values())
    initial, batch = names[:-args.new], names[-args.new:]
    t = time.perf_counter()
    extract_features(manifest.images, names, feature, out / "features")
    t_features = time.perf_counter() - t

    model0 = triangulate_map(manifest.images, _subset(reference, initial), feature, MatcherConfig("mnn"),
                             out / "map0", feature_dir=out / "features")
    features = json.loads(MapPaths(model0.parent).info.read_text())["features"]
    v1 = build_map(model0, manifest.images, out / "store", config, feature_dir=features, progress=False)

    t = time.perf_counter()
    update_map_geometry(model0.parent, _subset(reference, batch), manifest.images, out / "map1")
    t_geometry = time.perf_counter() - t
    t = time.perf_counter()
    v2 = update_codebook(out / "map1", manifest.images, out / "store", v1, config, progress=False)
    t_codebook = time.perf_counter() - t

    t = time.perf_counter()
    union = triangulate_map(manifest.images, _subset(reference, names), feature, MatcherConfig("mnn"),
                            out / "rebuild", feature_dir=out / "features")
    t_rebuild_geometry = time.perf_counter() - t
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
    print(f"scene {args.scene}: N={len(initial)} + k={len(batch)} images, sift {args.max_keypoints} @ "
          f"{args.resize_max} px, chunk_points {args.chunk_points}; features {t_features / len(names):.2f} s/image "
          "(excluded below)")
    print(f"update : geometry {t_geometry:6.1f} s + codebook {t_codebook:6.1f} s = {t_geometry + t_codebook:6.1f} s "
          f"(codebook again, warm workers: {t_codebook_warm:.1f} s)")
    print(f"rebuild: geometry {t_rebuild_geometry:6.1f} s + codebook {t_rebuild_codebook:6.1f} s = "
          f"{t_rebuild_geometry + t_rebuild_codebook:6.1f} s")
    print(f"update: {update['touched_points']} touched + {update['new_points']} new points, "
          f"{update['new_observations']} new observations; {shared} of {chunks} chunks shared with v1")
    print(f"points: update {len(tu)}, rebuild {len(ts)}, identical tracks {len(tu & ts)} "
          f"({100 * len(tu & ts) / len(tu):.0f}% of the update's); observations: update {len(ou)}, rebuild "
          f"{len(os_)}, shared {len(ou & os_)} ({100 * len(ou & os_) / len(ou):.0f}%)")
    print(f"work folder: {out}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

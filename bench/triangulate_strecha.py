"""Triangulation quality from known poses on each Strecha scene's database split.

Each scene is imported on its own (`import_strecha`: map images are those with i % 3 != 1,
ground-truth poses), then `triangulate_map` runs with each feature at `--resize-max` (mutual
nearest neighbours with ratio 0.8, exhaustive pairs, default TriangulationConfig). Prints one
row per (scene, feature): points, mean track length, mean reprojection error in full-resolution
pixels and at the detector's resolution (full / resize factor), and the wall time of the run
(features included).

    .venv/bin/python -m bench.triangulate_strecha --resize-max 1024
"""
from __future__ import annotations

import argparse
import logging
import sys
import tempfile
import time
from pathlib import Path

from bench.common import STRECHA
from fuseloc.pipeline.features.registry import default_config
from fuseloc.pipeline.matchers import MatcherConfig
from fuseloc.pipeline.triangulation import (
    TriangulationConfig,
    resize_factor,
    triangulate_map,
)
from fuseloc.storage.colmap import model_stats, read_model
from fuseloc.storage.manifest import load_manifest
from fuseloc.storage.strecha import import_strecha

SCENES = ["fountain-P11", "entry-P10", "Herz-Jesus-P25"]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", nargs="+", default=SCENES)
    parser.add_argument("--features", nargs="+", default=["sift", "aliked-n16"])
    parser.add_argument("--resize-max", type=int, default=1024)
    parser.add_argument("--max-keypoints", type=int, default=None, help="default: each preset's budget")
    parser.add_argument("--matcher", default="mnn")
    parser.add_argument("--out", type=Path, default=None, help="work folder (default: a temporary one)")
    parser.add_argument("--data", type=Path, default=STRECHA)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")

    with tempfile.TemporaryDirectory(prefix="fuseloc-tri-") as tmp:
        work = args.out or Path(tmp)
        rows = []
        for scene in args.scenes:
            manifest = load_manifest(import_strecha(args.data / scene, work / scene / "dataset")).resolve()
            reference = read_model(manifest.model)
            for name in args.features:
                overrides = {"resize_max": args.resize_max or None}
                if args.max_keypoints:
                    overrides["max_keypoints"] = args.max_keypoints
                feature = default_config(name, **overrides)
                t0 = time.perf_counter()
                model = triangulate_map(manifest.images, manifest.model, feature, MatcherConfig(args.matcher),
                                        work / scene / "maps", config=TriangulationConfig())
                seconds = time.perf_counter() - t0
                stats = model_stats(read_model(model))
                scale = resize_factor(feature, reference)
                rows.append((scene, feature.tag, reference.num_images(), stats["points"], stats["mean_track_length"],
                             stats["mean_reprojection_error_px"], stats["mean_reprojection_error_px"] / scale,
                             scale, seconds))
                print(f"done {scene} {feature.tag}: {stats['points']} points in {seconds:.0f} s", file=sys.stderr)

    print(f"\nmatcher {args.matcher}, resize_max {args.resize_max}; reprojection error in px at full "
          "resolution and at the detector's resolution (= full / factor)\n")
    print("| scene | feature | images | points | mean track length | reproj. px (full) | reproj. px (detector) "
          "| resize factor | time s |")
    print("|---|---|---|---|---|---|---|---|---|")
    for scene, tag, n, points, track, err, err_det, scale, seconds in rows:
        print(f"| {scene} | {tag} | {n} | {points} | {track:.2f} | {err:.3f} | {err_det:.3f} | {scale:.2f} | {seconds:.0f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

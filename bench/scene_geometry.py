"""Does the map the project triangulates on the rendered city agree with the renderer's geometry?

    .venv/bin/python -m bench.scene_geometry                        # small city, cached map
    .venv/bin/python -m bench.scene_geometry --scene outputs/city-small --out outputs/bench/city-small

The map is the project's: `map_model` (known database poses, `triangulate_map`, the settings of
`pipeline.triangulation.MAP_TRIANGULATION`, SIFT 1024 keypoints at full size, mutual-NN + ratio 0.8)
in `OUT/map-sift-k1024-r1024-mnn/`, reused when there (bench/fuseloc_benchmark.py builds it;
its map.json records the settings, printed here). Otherwise it is triangulated first
(~15 min on the shared 2-core machine for the 304 database images of `small`).

Printed: points, observations, mean track length, mean reprojection error (px, recomputed from
the poses by `model_stats`); for every (point, observing image) pair the point's z-depth in that
camera against the rendered depth map at the observation's pixel (relative difference |z - d| /
d: median, 90th percentile, share within 1 / 2 / 5 %; observations on sky, d = 0, counted
apart); and the share of points lying on a layout surface (`CityLayout.surface_of_points`) at a
few tolerances, by surface kind. The issue's bar: mean reprojection error < 1.5 px and the
points agree with the renderer's geometry.
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from bench.common import ROOT
from fuseloc.core.geometry import to_camera
from fuseloc.jobs.localize_set import map_model, pipeline_preset
from fuseloc.pipeline.scene import read_depth
from fuseloc.pipeline.scene.layout import KIND_NAMES, load_layout
from fuseloc.storage.colmap import model_stats, read_model

FEATURE = dict(name="sift", max_keypoints=1024, resize_max=1024)  # as bench/fuseloc_benchmark.py
TOLERANCES_M = (0.05, 0.25, 1.0)


def depth_agreement(rec, scene: Path) -> dict:
    """Per observation: relative difference of the point's camera z-depth and the rendered depth
    at its pixel (nearest pixel; COLMAP pixel centres are at +0.5). Returns the `[K]` array and
    the count of observations whose pixel shows sky (depth 0)."""
    xyz_of = {pid: p.xyz for pid, p in rec.points3D.items()}
    rel, sky, pids = [], 0, []
    for image in tqdm(sorted(rec.images.values(), key=lambda im: im.name), desc="depth check", unit="img"):
        obs = [(p.xy, p.point3D_id) for p in image.points2D if p.has_point3D()]
        if not obs:
            continue
        xy = np.array([o[0] for o in obs])
        xyz = np.array([xyz_of[o[1]] for o in obs])
        z = to_camera(image.cam_from_world(), xyz)[:, 2]
        depth = read_depth(scene, image.name)
        h, w = depth.shape
        col = np.clip(np.floor(xy[:, 0]).astype(int), 0, w - 1)
        row = np.clip(np.floor(xy[:, 1]).astype(int), 0, h - 1)
        d = depth[row, col].astype(np.float64)
        hit = d > 0
        sky += int((~hit).sum())
        rel.append(np.abs(z[hit] - d[hit]) / d[hit])
        pids.append(np.array([o[1] for o in obs])[hit])
    cat = lambda x, dt: np.concatenate(x) if x else np.zeros(0, dt)  # noqa: E731
    return {"rel": cat(rel, np.float64), "point_ids": cat(pids, np.int64), "sky": sky}


def per_point_worst(rel: np.ndarray, point_ids: np.ndarray) -> dict[int, float]:
    """point3D id -> its largest relative depth difference over its (non-sky) observations."""
    order = np.argsort(point_ids, kind="stable")
    ids, starts = np.unique(point_ids[order], return_index=True)
    worst = np.maximum.reduceat(rel[order], starts) if len(ids) else np.zeros(0)
    return dict(zip(ids.tolist(), worst.tolist()))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", type=Path, default=ROOT / "outputs" / "city-small", help="rendered scene folder")
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench" / "city-small",
                    help="cache folder holding (or receiving) features/ and map-*/")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    t0 = time.perf_counter()
    config = pipeline_preset("vanilla").with_feature(**FEATURE)
    args.out.mkdir(parents=True, exist_ok=True)
    model_dir = map_model(args.scene / "dataset.json", config, args.out)
    info_file = model_dir.parent / "map.json"
    if info_file.is_file():
        info = json.loads(info_file.read_text())
        print(f"map: {model_dir}  (features {info['feature']}; matcher {info['matcher']['name']} ratio "
              f"{info['matcher']['ratio']}; triangulation {info['triangulation']}; {info['pairs']} pairs, "
              f"{info['verified_matches']} verified matches; built in {info['seconds']:.0f} s)")
    rec = read_model(model_dir)
    stats = model_stats(rec)

    agreement = depth_agreement(rec, args.scene)
    rel, sky = agreement["rel"], agreement["sky"]
    layout = load_layout(args.scene / "scene.json")
    xyz = np.array([p.xyz for p in rec.points3D.values()])
    surfaces = {tol: layout.surface_of_points(xyz, tol=tol) for tol in TOLERANCES_M}

    lines = ["| measure | value |", "|---|---|",
             f"| database images (registered) | {stats['images']} ({stats['registered_images']}) |",
             f"| points | {stats['points']} |", f"| observations | {stats['observations']} |",
             f"| mean track length | {stats['mean_track_length']:.2f} |",
             f"| mean reprojection error | {stats['mean_reprojection_error_px']:.3f} px |",
             f"| observations compared with the depth maps | {len(rel)} (+{sky} on sky) |",
             f"| depth rel. difference: median | {100 * np.median(rel):.2f} % |",
             f"| depth rel. difference: 90th percentile | {100 * np.percentile(rel, 90):.2f} % |",
             *[f"| observations within {p:g} % of the rendered depth | {100 * np.mean(rel <= p / 100):.1f} % |"
               for p in (1, 2, 5)]]
    print("\n### Map vs renderer\n\n" + "\n".join(lines))

    # where the disagreeing observations come from: short (two-view) tracks or long ones
    worst = per_point_worst(rel, agreement["point_ids"])
    track = {pid: p.track.length() for pid, p in rec.points3D.items()}
    rows = ["| track length | points | share of points | all observations within 2 % | median worst difference |",
            "|---|---|---|---|---|"]
    for name, sel in (("2", lambda n: n == 2), ("3", lambda n: n == 3), (">= 4", lambda n: n >= 4), ("all", lambda n: True)):
        w = np.array([v for pid, v in worst.items() if sel(track[pid])])
        if len(w):
            rows.append(f"| {name} | {len(w)} | {100 * len(w) / len(worst):.1f} % | {100 * np.mean(w <= 0.02):.1f} % | "
                        f"{100 * np.median(w):.2f} % |")
    print("\n### Per point (its worst observation), by track length\n\n" + "\n".join(rows))

    head = ["tolerance", "on a surface", *[KIND_NAMES[k] for k in sorted(KIND_NAMES)], "ground", "none"]
    rows = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for tol, s in surfaces.items():
        on = s >= 0
        kinds = [np.mean(on & (layout.kind[np.maximum(s, 0)] == k)) for k in sorted(KIND_NAMES)]
        rows.append("| " + " | ".join([f"{100 * tol:g} cm", f"{100 * np.mean(s >= -1):.1f} %",
                                       *[f"{100 * v:.1f} %" for v in kinds], f"{100 * np.mean(s == -1):.1f} %",
                                       f"{100 * np.mean(s == -2):.1f} %"]) + " |")
    print(f"\n### Points on a layout surface (`surface_of_points`, {len(xyz)} points; 'on a surface' "
          "counts quads and the ground)\n\n" + "\n".join(rows))
    ok = stats["mean_reprojection_error_px"] < 1.5
    print(f"\nbar: mean reprojection error {stats['mean_reprojection_error_px']:.3f} px < 1.5 px: "
          f"{'met' if ok else 'NOT met'}; median depth difference {100 * np.median(rel):.2f} %, "
          f"{100 * np.mean(rel <= 0.02):.1f} % of observations within 2 %")
    print(f"({time.perf_counter() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Retrieval recall of the global descriptors (chooses the offline default).

Strecha: the three scenes in one database; in each scene images with i % 3 == 1 are queries,
the rest the database. A retrieved database image is *correct* for a query if it is from the
query's scene and among the query's 3 nearest database cameras by centre distance, counting
only cameras whose optical axis is within 45 degrees of the query's (`pose_neighbours`).
Recall@k: share of queries with a correct image among the top k. "strict": only the single
nearest such camera counts.

Rendered city (or any dataset folder with dataset.json: a COLMAP model of the database and
ground-truth query poses): `--dataset DIR [--condition day]`; the whole city is one group, so
correctness is by pose alone (same 3 nearest / 45 degree rule).

    .venv/bin/python -m bench.retrieval --dataset /path/to/scene-small --condition day night

    .venv/bin/python -m bench.retrieval --presets gem-aliked vlad-aliked-64 --image-max 1024

With --dataset the table also gives, per condition, R@1 by pose as issue 17 counts it: the
top-1 database image is correct when its camera is within 10 m and 45 deg of the query's
(`bench.oracle_retrieval.pose_close`), and an "oracle" row, the share of queries for which some
database image is correct (the most any retrieval can reach). Presets whose model trains on the
database poses (`place-*`, docs/place-descriptor.md) are fitted on the database images and
their poses only, never on queries; their training seconds are reported with the load average.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np
import torch
from PIL import Image

from bench.common import STRECHA, load_average
from bench.oracle_retrieval import pose_close
from fuseloc.pipeline.global_features.registry import (
    get_global_extractor,
    global_config,
)
from fuseloc.pipeline.global_features.retrieval import (
    nearest_database_images,
    pose_neighbours,
    recall_at_k,
)
from fuseloc.storage.strecha import scene_cameras

SCENES = ["fountain-P11", "entry-P10", "Herz-Jesus-P25"]


def strecha_set(root: Path, image_max: int):
    """-> (images, names, scene ids, centres [N x 3], viewing directions [N x 3], is_query [N])."""
    images, names, scene, centres, axes, query = [], [], [], [], [], []
    for s, sc in enumerate(SCENES):
        for i, (name, cam) in enumerate(scene_cameras(root / sc)):
            im = Image.open(root / sc / "images" / name)
            im.draft("RGB", (image_max, image_max))  # JPEG DCT scaling: fast decode at 1/2..1/8
            im = im.convert("RGB")
            im.thumbnail((image_max, image_max), Image.Resampling.BILINEAR)
            images.append(np.asarray(im))
            names.append(f"{sc}/{name}")
            scene.append(s)
            centres.append(cam.C)
            axes.append(cam.R[:, 2])  # camera z axis in the world frame (R is camera-to-world)
            query.append(i % 3 == 1)
    return images, names, np.array(scene), np.array(centres), np.array(axes), np.array(query)


def dataset_set(dataset: Path, image_max: int):
    """A FuseLoc dataset folder -> the same tuple as `strecha_set` plus each image's query
    condition (the folder after `query/`, e.g. `query/night/q0001.png`; None for the database)."""
    from fuseloc.core.geometry import camera_center
    from fuseloc.storage.colmap import read_model
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses

    m = load_manifest(dataset / "dataset.json").resolve()
    poses = sorted((img.name, img.cam_from_world(), None) for img in read_model(m.model).images.values())
    gt = read_poses(m.ground_truth)
    poses += [(n, p, Path(n).parts[1] if len(Path(n).parts) > 2 else "query") for n, p in sorted(gt.items())]
    images, names, centres, axes, conditions = [], [], [], [], []
    for name, pose, condition in poses:
        im = Image.open(m.images / name).convert("RGB")
        im.thumbnail((image_max, image_max), Image.Resampling.BILINEAR)
        images.append(np.asarray(im))
        names.append(name)
        centres.append(camera_center(pose))
        axes.append(pose.rotation.matrix()[2])  # camera z axis in the world frame
        conditions.append(condition)
    query = np.array([c is not None for c in conditions])
    return images, names, np.zeros(len(images), int), np.array(centres), np.array(axes), query, conditions


def parse_preset(spec: str, resize_max: int | None):
    """`gem-aliked` or `gem-aliked:layer=dense,gem_p=4` -> GlobalConfig (values parsed as
    Python literals where they are, else kept as strings)."""
    import ast

    name, _, opts = spec.partition(":")
    overrides = {} if resize_max is None else {"resize_max": resize_max}
    for kv in filter(None, opts.split(",")):
        k, _, v = kv.partition("=")
        try:
            overrides[k] = ast.literal_eval(v)
        except (ValueError, SyntaxError):
            overrides[k] = v
    return global_config(name, **overrides)


def evaluate(preset: str, images, db, resize_max: int | None, local_cache: dict, centres=None, axes=None):
    """Fit on the database, describe every image -> (descriptors [N x G], dim, load+fit s,
    extract s/img). Local features for VLAD are cached across presets. A model that trains on
    the database poses (`needs_poses`) gets those of `db` (centres, axes [N x 3])."""
    t0 = time.perf_counter()
    cfg = parse_preset(preset, resize_max)
    ex = get_global_extractor(cfg)
    if getattr(ex, "needs_poses", False):
        from fuseloc.pipeline.global_features.place_training import DatabaseViews

        ex.fit([images[j] for j in db], views=DatabaseViews(centres[db], axes[db]))
        t_fit = time.perf_counter() - t0
        t0 = time.perf_counter()
        descs = np.stack([ex.extract(im) for im in images])
        return descs, ex.dim, t_fit, (time.perf_counter() - t0) / len(images)
    local, t_local, t_spent = None, 0.0, 0.0
    if cfg.name == "vlad":
        key = (cfg.local, cfg.local_max_keypoints, cfg.resize_max)
        if key not in local_cache:
            t1 = time.perf_counter()
            local_cache[key] = ([ex.local_features(im) for im in images], (time.perf_counter() - t1) / len(images))
            t_spent = local_cache[key][1] * len(images)
        local, t_local = local_cache[key]
        ex.fit(local=[local[j] for j in db])
    else:
        ex.fit([images[j] for j in db])
    t_fit = time.perf_counter() - t0 - t_spent
    t0 = time.perf_counter()
    descs = np.stack([ex.extract(im, None if local is None else local[i]) for i, im in enumerate(images)])
    t_ext = (time.perf_counter() - t0) / len(images) + t_local
    return descs, ex.dim, t_fit, t_ext


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--presets", nargs="+", default=["gem-aliked", "vlad-aliked-64"],
                    help="preset names, optionally with overrides: gem-aliked:layer=dense,pyramid=1")
    ap.add_argument("--image-max", type=int, default=1024, help="images are first downscaled to this longest side")
    ap.add_argument("--resize-max", type=int, default=None, help="override the presets' network input size")
    ap.add_argument("--root", type=Path, default=STRECHA)
    ap.add_argument("--dataset", type=Path, default=None, help="a dataset folder (dataset.json) instead of Strecha")
    ap.add_argument("--condition", nargs="+", default=[None], help="query conditions of --dataset (default: each)")
    ap.add_argument("--threads", type=int, default=1, help="torch threads (1: fastest on a shared CPU)")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    logging.basicConfig(level=logging.WARNING)

    if args.dataset:
        images, names, scene, centres, axes, query, conds = dataset_set(args.dataset, args.image_max)
        what = args.dataset.name
        groups = sorted({c for c in conds if c is not None}) if args.condition == [None] else args.condition
        keep = [i for i, c in enumerate(conds) if c is None or c in groups]  # describe only what is scored
        images, names, conds = [images[i] for i in keep], [names[i] for i in keep], [conds[i] for i in keep]
        scene, centres, axes, query = scene[keep], centres[keep], axes[keep], query[keep]
    else:
        images, names, scene, centres, axes, query = strecha_set(args.root, args.image_max)
        conds, what, groups = [("query" if q else None) for q in query], "Strecha", ["query"]
    db = [i for i in range(len(images)) if not query[i]]
    qsets = {g: [i for i in range(len(images)) if conds[i] == g] for g in groups}
    correct = {g: (pose_neighbours(centres, axes, scene, q, db, n=3), pose_neighbours(centres, axes, scene, q, db, n=1))
               for g, q in qsets.items()}
    print(f"{what}: {len(db)} database images; queries: " + ", ".join(f"{g} {len(q)}" for g, q in qsets.items()) +
          f"; image max side {args.image_max}, network resize_max {args.resize_max or 'preset'}, "
          f"{args.threads} torch thread(s). Cells: R@1 / R@5 (strict: R@1 / R@5)")
    print(load_average(), flush=True)
    print("| preset | dim | " + " | ".join(groups) + " | load+fit s | extract s/img (VLAD: + local features) |")
    print("|---" * (len(groups) + 4) + "|")
    cache: dict = {}
    by_pose = {}  # preset -> {condition: R@1 by pose}
    for p in args.presets:
        descs, dim, tf, te = evaluate(p, images, db, args.resize_max, cache, centres, axes)
        cells, by_pose[p] = [], {}
        for g, q in qsets.items():
            idx, _ = nearest_database_images(descs[q], descs[db], k=5)
            ranked = np.asarray(db)[idx]
            r, rs = recall_at_k(ranked, correct[g][0]), recall_at_k(ranked, correct[g][1])
            cells.append(f"{r[1]:.2f} / {r[5]:.2f} ({rs[1]:.2f} / {rs[5]:.2f})")
            by_pose[p][g] = float(np.mean([pose_close(centres[i], axes[i], centres[r[0]], axes[r[0]])
                                           for i, r in zip(q, ranked)]))
        print(f"| {p} | {dim} | " + " | ".join(cells) + f" | {tf:.1f} | {te:.2f} |", flush=True)
        print(f"  ({load_average()} after {p})", flush=True)
    if args.dataset:
        print("\nR@1 by pose (top-1 camera within 10 m and 45 deg of the query's); oracle: the share of queries for which some database image is correct\n")
        oracle = {g: float(np.mean([any(pose_close(centres[i], axes[i], centres[j], axes[j]) for j in db) for i in q]))
                  for g, q in qsets.items()}
        print("| preset | " + " | ".join(groups) + " | all |")
        print("|---" * (len(groups) + 2) + "|")
        n = {g: len(q) for g, q in qsets.items()}

        def row(label, r):
            total = sum(r[g] * n[g] for g in groups) / sum(n.values())
            print(f"| {label} | " + " | ".join(f"{r[g]:.2f}" for g in groups) + f" | {total:.2f} |")
        row("oracle", oracle)
        for p, r in by_pose.items():
            row(p, r)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Heavy FUSELOC with oracle retrieval on the rendered city: is the gap to issue 4's bar the
offline global descriptor or the method?

    .venv/bin/python -m bench.oracle_retrieval --dataset city-small --threads 1

Oracle database image of a query: among the database images of the map model the codebook
records (`codebook.meta["local_features"]["model"]`, GT poses), the one whose camera centre is
nearest to the query's GT centre among those whose optical axis is within 45 deg of the query's
(`pose_neighbours` with n = 1; nearest centre overall when none is). Heavy-oracle fuses the
query's local descriptors with `codebook.db_global[oracle]`: that is exactly the light Localizer
called with that descriptor as the query's global one (light fuses whatever global descriptor it
is given; light and heavy share the codebook), so no pipeline code changes.

Rows: local-only (codebook fuse-l1-random-0, light), and per fused codebook `--fusions`: heavy
(real retrieval over `db_global` by the query's offline VLAD), heavy-oracle and light. All use one
ivf-flat index (nprobe 32, built once per codebook; it matches flat's localization recall on this
map, `bench/index_localization.py`) and the benchmark's PoseConfig. Reported: recall at the three
thresholds, per query condition the recall at (0.25 m, 2 deg), and for heavy the retrieval R@1:
the share of queries whose retrieved image (`result.info["retrieved"]`) is within 10 m and 45 deg
of the query's GT pose (and in brackets the share that is the oracle image itself).

Measured 2026-12-14 on the shared 2-core machine, 1 thread, 96 queries (24 per condition), load
average 7.5 before, 10.8 after (199 s); ivf-flat nprobe 32; the oracle image is 4.7 m from the
query's centre at the median (34.3 m at most), no query fell back to nearest centre:

| method | codebook | 0.25m/2° | 0.5m/5° | 5m/10° | blur 0.25m/2° | day 0.25m/2° | night 0.25m/2° | underexposed 0.25m/2° | retrieval R@1 (10 m, 45°) [= oracle image] | R@1 per condition (blur/day/night/underexposed) |
|---|---|---|---|---|---|---|---|---|---|---|
| local-only | fuse-l1-random-0 | 30.2 | 30.2 | 30.2 | 41.7 | 41.7 | 0.0 | 37.5 |  |  |
| heavy | fuse-l0.7-random-0-gunit | 37.5 | 37.5 | 38.5 | 45.8 | 58.3 | 0.0 | 45.8 | 0.44 [0.35] | 0.54 / 0.67 / 0.00 / 0.54 |
| heavy-oracle | fuse-l0.7-random-0-gunit | 41.7 | 42.7 | 43.8 | 54.2 | 58.3 | 0.0 | 54.2 | 1.00 (by definition) |  |
| light | fuse-l0.7-random-0-gunit | 29.2 | 29.2 | 32.3 | 37.5 | 41.7 | 0.0 | 37.5 |  |  |
| heavy | fuse-l0.5-random-0-gunit | 31.2 | 31.2 | 33.3 | 37.5 | 50.0 | 0.0 | 37.5 | 0.44 [0.35] | 0.54 / 0.67 / 0.00 / 0.54 |
| heavy-oracle | fuse-l0.5-random-0-gunit | 33.3 | 34.4 | 36.5 | 41.7 | 50.0 | 0.0 | 41.7 | 1.00 (by definition) |  |
| light | fuse-l0.5-random-0-gunit | 20.8 | 20.8 | 22.9 | 16.7 | 41.7 | 0.0 | 25.0 |  |  |
| heavy | fuse-l0.5-random-0 | 31.2 | 31.2 | 33.3 | 41.7 | 45.8 | 0.0 | 37.5 | 0.44 [0.35] | 0.54 / 0.67 / 0.00 / 0.54 |
| heavy-oracle | fuse-l0.5-random-0 | 32.3 | 32.3 | 34.4 | 45.8 | 45.8 | 0.0 | 37.5 | 1.00 (by definition) |  |
| light | fuse-l0.5-random-0 | 30.2 | 30.2 | 32.3 | 41.7 | 41.7 | 0.0 | 37.5 |  |  |

Reading: with oracle retrieval heavy unit l0.7 reaches 41.7% at (0.25 m, 2 deg), local-only + 11.5
points (issue 4's bar is + 10); the real retrieval gets 37.5% (+ 7.3): it picks a database image
within 10 m / 45 deg for only 44% of the queries (none at night). Night stays at 0% for every
method, oracle included, so there the bottleneck is the local (SIFT) matching, not retrieval. One
query is 1.04 points: the oracle clears the bar by about one query.
The retrieval columns are the same for the three codebooks: retrieval uses the untruncated
`db_global`, which they share.

Seed 1 (`--dataset city-small-s1 --fusions fuse-l0.7-random-0-gunit fuse-l0.5-random-0`, 61 s,
load 1.0): local-only 26.0, heavy unit l0.7 35.4 (oracle 36.5: +10.5), light unit l0.7 31.2,
heavy paper l0.5 29.2 (oracle 30.2); VLAD's top-1 within 10 m / 45 deg for 43 % of queries.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time

import numpy as np
from tqdm import tqdm

from bench.fuseloc_benchmark import POSE, condition_of, per_condition
from bench.index_localization import BENCH, CODEBOOK, load_average, load_queries, set_threads

LOCAL_ONLY = "fuse-l1-random-0"
FUSIONS = ("fuse-l0.7-random-0-gunit", "fuse-l0.5-random-0-gunit", "fuse-l0.5-random-0")
MAX_ANGLE_DEG = 45.0
CLOSE_M = 10.0  # retrieval counted correct within this distance (and MAX_ANGLE_DEG)


def centre_and_axis(cam_from_world) -> tuple[np.ndarray, np.ndarray]:
    """Camera centre `[3]` and optical axis (camera z in the world) `[3]` of a pycolmap.Rigid3d."""
    from fuseloc.core.geometry import camera_center

    return camera_center(cam_from_world), cam_from_world.rotation.matrix()[2]


def database_poses(codebook) -> tuple[np.ndarray, np.ndarray]:
    """GT centres `[M x 3]` and axes `[M x 3]` of `codebook.db_image_names`, from its map model."""
    from fuseloc.storage.colmap import read_model

    model = read_model(codebook.meta["local_features"]["model"])
    by_name = {img.name: img.cam_from_world() for img in model.images.values()}
    missing = [n for n in codebook.db_image_names if n not in by_name]
    if missing:
        sys.exit(f"{len(missing)} codebook database images are not in the map model, e.g. {missing[:3]}")
    c, a = zip(*(centre_and_axis(by_name[n]) for n in codebook.db_image_names))
    return np.array(c), np.array(a)


def oracle_images(q_centres, q_axes, db_centres, db_axes) -> tuple[np.ndarray, int]:
    """Oracle database index per query `[Q]` and how many queries fell back to nearest centre."""
    from fuseloc.pipeline.global_features.retrieval import pose_neighbours

    q, m = len(q_centres), len(db_centres)
    centres, axes = np.concatenate([q_centres, db_centres]), np.concatenate([q_axes, db_axes])
    best = pose_neighbours(centres, axes, np.zeros(q + m, int), range(q), range(q, q + m), n=1,
                           max_angle_deg=MAX_ANGLE_DEG)
    out, fallbacks = np.empty(q, int), 0
    for i, b in enumerate(best):
        if b:
            out[i] = next(iter(b)) - q
        else:  # nobody looks the same way: the nearest camera is the best the map offers
            out[i] = int(np.argmin(np.linalg.norm(db_centres - q_centres[i], axis=1)))
            fallbacks += 1
    return out, fallbacks


def pose_close(q_centre, q_axis, db_centre, db_axis) -> bool:
    angle = np.degrees(np.arccos(np.clip(q_axis @ db_axis, -1.0, 1.0)))
    return bool(np.linalg.norm(db_centre - q_centre) <= CLOSE_M and angle < MAX_ANGLE_DEG)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="city-small")
    ap.add_argument("--fusions", nargs="+", default=list(FUSIONS), help="fused codebook tags")
    ap.add_argument("--nprobe", type=int, default=32)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-queries", type=int, default=None, help="evenly spaced subset (a smoke test)")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    from fuseloc.pipeline.evaluation import (
        estimates_from_records,
        evaluate,
        threshold_label,
    )
    from fuseloc.pipeline.index import IndexConfig, build_index
    from fuseloc.pipeline.localize import Localizer, LocalizerConfig
    from fuseloc.storage.codebook_file import load_codebook

    set_threads(args.threads)
    qs = load_queries(args.dataset)
    queries = qs.queries
    if args.max_queries and args.max_queries < len(queries):  # evenly spaced: every condition
        queries = [queries[i] for i in np.linspace(0, len(queries) - 1, args.max_queries).round().astype(int)]
    ground_truth = {q.name: qs.ground_truth[q.name] for q in queries}
    index_config = IndexConfig(kind="ivf-flat", nprobe=args.nprobe, num_threads=args.threads)
    q_pose = [centre_and_axis(qs.ground_truth[q.name]) for q in queries]
    q_centres, q_axes = np.array([c for c, _ in q_pose]), np.array([a for _, a in q_pose])
    print(f"{args.dataset}: {len(queries)} queries, ivf-flat nprobe {args.nprobe}, {args.threads} thread(s)")
    print(f"before: {load_average()}", flush=True)
    t_start = time.perf_counter()

    rows = []  # (method, tag, Evaluation, retrieval R@1 or None, same-as-oracle share or None)
    poses_cache: dict[str, tuple] = {}
    for tag in [LOCAL_ONLY, *args.fusions]:
        codebook = load_codebook(BENCH / args.dataset / CODEBOOK.format(tag=tag))
        model = codebook.meta["local_features"]["model"]
        if model not in poses_cache:
            db_centres, db_axes = database_poses(codebook)
            oracle, fallbacks = oracle_images(q_centres, q_axes, db_centres, db_axes)
            dist = np.linalg.norm(db_centres[oracle] - q_centres, axis=1)
            print(f"oracle over {len(db_centres)} database images: centre distance median {np.median(dist):.1f} m, "
                  f"max {dist.max():.1f} m; {fallbacks} fallback(s) to nearest centre", flush=True)
            poses_cache[model] = db_centres, db_axes, oracle
        db_centres, db_axes, oracle = poses_cache[model]
        index = build_index(codebook.descriptors, index_config)
        light = Localizer(codebook, config=LocalizerConfig(variant="light", pose=POSE), index=index)
        methods = {"light": light}
        if tag != LOCAL_ONLY:
            methods = {"heavy": Localizer(codebook, config=LocalizerConfig(variant="heavy", pose=POSE), index=index),
                       "heavy-oracle": light, "light": light}
        db_row = {str(n): j for j, n in enumerate(codebook.db_image_names)}
        for method, localizer in methods.items():
            results, close, same = [], [], []
            for i, q in enumerate(tqdm(queries, desc=f"{tag} {method}", leave=False)):
                g = codebook.db_global[oracle[i]] if method == "heavy-oracle" else qs.globals[q.name]
                r = localizer.localize_features(qs.store.get(q.name), g, q.camera, q.name)
                results.append(r)
                if method == "heavy":
                    j = db_row[r.info["retrieved"]]
                    close.append(pose_close(q_centres[i], q_axes[i], db_centres[j], db_axes[j]))
                    same.append(j == oracle[i])
            e = evaluate(estimates_from_records(results), ground_truth)
            retrieval = None
            if close:
                conds = np.array([condition_of(q.name) for q in queries])
                close = np.array(close)
                retrieval = (close.mean(), float(np.mean(same)),
                             {c: close[conds == c].mean() for c in sorted(set(conds))})
            label = "local-only" if tag == LOCAL_ONLY else method
            rows.append((label, tag, e, retrieval))
            print(f"{label} {tag}: {[round(100 * x, 1) for x in e.recall]}", flush=True)
    print(f"after: {load_average()} ({time.perf_counter() - t_start:.0f} s)\n")

    conds = list(per_condition(rows[0][2]))
    th = " | ".join(threshold_label(t, r) for t, r in rows[0][2].thresholds)
    cond_cols = " | ".join(f"{c} {threshold_label(*rows[0][2].thresholds[0])}" for c in conds)
    print(f"| method | codebook | {th} | {cond_cols} | retrieval R@1 ({CLOSE_M:g} m, {MAX_ANGLE_DEG:g}°) "
          f"[= oracle image] | R@1 per condition ({'/'.join(conds)}) |")
    print("|---|---|" + "---|" * (3 + len(conds)) + "---|---|")
    for label, tag, e, retrieval in rows:
        pc = per_condition(e)
        r1 = r1c = ""
        if label == "heavy-oracle":
            r1 = "1.00 (by definition)"
        elif retrieval is not None:
            r1 = f"{retrieval[0]:.2f} [{retrieval[1]:.2f}]"
            r1c = " / ".join(f"{retrieval[2][c]:.2f}" for c in conds)
        print(f"| {label} | {tag} | " + " | ".join(f"{100 * x:.1f}" for x in e.recall) + " | "
              + " | ".join(f"{pc[c][0]:.1f}" for c in conds) + f" | {r1} | {r1c} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Does the rest of the view tell a facade twin from the right pose? Two "view explained" cues,
measured against the shipped verification (docs/verification.md has the result).

    .venv/bin/python -m bench.view_cues --dataset small-bench --method fuseloc-heavy --bench-feature sift

A wrong pose that passes verification is, on the rendered city, the camera put in front of a
copy of the facade design the query sees (docs/verification.md). Its inliers lie on the copy;
what the copy's *neighbourhood* would show from that pose is not what the query shows. The
cues test that with the map alone:

- `expected`: the map points observed by the database images that observe most of the pose's
  inliers (the top `--top` of the covisibility vote over the inliers), projected with the
  pose, kept when inside the image: what the map says the camera should see there;
- `inlier_share`: inliers / expected points;
- `explained`: the share of expected points that have a query keypoint within `--radius` px
  whose descriptor is as close to the point's as the pose's own inliers typically are (at most
  their 90th-percentile distance: the threshold calibrates itself per query and condition).

Every query of the benchmark scene is localized as the method's preset does it (the caches of
`bench/fuseloc_benchmark.py --bench-feature F`, read only), with verification off so that every
RANSAC pose is scored; the cues are computed for each pose. Printed: the cues' medians for
right and wrong poses (right: within (5 m, 10 deg)), and for the shipped score alone and with
the cues added to a logistic model fitted on these poses (an optimistic, in-sample fit), the
best precision at which recall at (0.25 m, 2 deg) falls by at most 2 points, and the recall
left at 95 % precision.
"""
from __future__ import annotations

import argparse
import math
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.common import ROOT
from bench.fuseloc_benchmark import (BENCH_SCENES, FEATURES, FEATURES_DIR, bench_config, bench_feature, bench_out,
                                     dataset_manifest)

CUE_NAMES = ("inliers", "inlier_ratio", "coverage", "reprojection", "inlier_share", "explained")


def points_of_images(visibility) -> tuple[np.ndarray, np.ndarray]:
    """The transpose of `PointVisibility`: (offsets `[M + 1]`, codebook rows `[O]`) per image."""
    rows = np.repeat(np.arange(visibility.num_points), np.diff(visibility.offsets))
    order = np.argsort(visibility.images, kind="stable")
    return np.searchsorted(visibility.images[order], np.arange(visibility.num_images + 1)), rows[order]


def view_cues(estimate, keypoints, fused, inlier_rows, inlier_dist, codebook, visibility, image_points, camera,
              top: int = 1, radius: float = 6.0) -> dict:
    """`inlier_share` and `explained` of one pose (see the module docstring). keypoints `[N x 2]`,
    fused `[N x D]` the query's fused descriptors, inlier_rows `[I]` codebook rows of the
    inliers, inlier_dist `[I]` their squared descriptor distances."""
    from scipy.spatial import cKDTree

    from fuseloc.core.geometry import project

    offsets, points = image_points
    votes = visibility.votes(inlier_rows)
    images = [i for i in np.argsort(-votes, kind="stable")[:top] if votes[i] > 0]
    expected = np.unique(np.concatenate([points[offsets[i]:offsets[i + 1]] for i in images]))
    pix, _ = project(camera, estimate.cam_from_world, codebook.xyz[expected])
    inside = np.isfinite(pix).all(1) & (pix[:, 0] >= 0) & (pix[:, 0] < camera.width) \
        & (pix[:, 1] >= 0) & (pix[:, 1] < camera.height)
    expected, pix = expected[inside], pix[inside]
    if not len(expected):
        return {"inlier_share": 0.0, "explained": 0.0}
    tau = np.quantile(inlier_dist, 0.9)
    near = cKDTree(keypoints).query_ball_point(pix, radius)
    descriptors = np.asarray(codebook.descriptors[expected], np.float32)
    explained = sum(bool(ks) and ((fused[ks] - descriptors[j]) ** 2).sum(1).min() <= tau for j, ks in enumerate(near))
    return {"inlier_share": len(inlier_rows) / len(expected), "explained": explained / len(expected)}


def collect(dataset: str, method: str, feature: dict | None, top: int, radius: float) -> tuple[list[dict], int]:
    """(one row per RANSAC pose of the method on the dataset: cues, score, pose errors; the
    number of queries)."""
    from fuseloc.core.geometry import pose_error
    from fuseloc.jobs.localize_set import encode_queries, make_localizer
    from fuseloc.pipeline.covisibility import PointVisibility
    from fuseloc.pipeline.pose import estimate_pose
    from fuseloc.pipeline.query_encoder import QueryEncoder
    from fuseloc.pipeline.verification import pose_cues, score_cues
    from fuseloc.storage.codebook_file import load_codebook
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.queries import read_query_list

    out = bench_out(dataset, ROOT / "outputs" / "bench", feature)
    config = bench_config(method, feature)
    codebook = load_codebook(sorted(out.glob("codebook-*fuse-l1-*.npz" if method == "vanilla" else
                                             "codebook-*gunit.npz"))[0])
    weights = config.localizer.verification.weights
    localizer = make_localizer(codebook, "fuseloc", replace(config.localizer, verification=None))
    visibility = localizer.visibility or PointVisibility.from_codebook(codebook)
    image_points = points_of_images(visibility)
    m = load_manifest(dataset_manifest(dataset, out)).resolve()
    queries, truth = read_query_list(m.queries), read_poses(m.ground_truth)
    local, globals_ = encode_queries(QueryEncoder.from_codebook(codebook), m.images, [q.name for q in queries],
                                     out / FEATURES_DIR, out)
    rows = []
    for q in queries:
        fq = localizer.fuse_query(local[q.name], globals_[q.name], q.camera, q.name)
        (matches,) = localizer.search_fused([fq])
        if matches is None:
            continue
        sel = localizer.candidate_matches(fq, matches.rows, matches.points, {})[0]
        n = len(fq.keypoints)
        points2D, rows3D = fq.keypoints[matches.rows[sel] % n], matches.points[sel]
        estimate = estimate_pose(points2D, codebook.xyz[rows3D], q.camera, config.localizer.pose,
                                 matches.distances[sel])
        if estimate is None:
            continue
        cues = pose_cues(estimate.cam_from_world, points2D, codebook.xyz[rows3D], estimate.inlier_mask, q.camera,
                         config.localizer.pose.max_reproj_error)
        mask = estimate.inlier_mask
        cues |= view_cues(estimate, fq.keypoints, fq.fused[:n], rows3D[mask], matches.distances[sel][mask], codebook,
                          visibility, image_points, q.camera, top, radius)
        t, r = pose_error(estimate.cam_from_world, truth[q.name])
        rows.append({"name": q.name, "t": t, "r": r, "score": score_cues(cues, weights), **cues})
    return rows, len(queries)


def fit(X: np.ndarray, y: np.ndarray, l2: float = 1e-2) -> np.ndarray:
    """Logistic regression by Newton's method (a small L2 penalty on the weights)."""
    w = np.zeros(X.shape[1])
    for _ in range(100):
        p = 1 / (1 + np.exp(-X @ w))
        step = np.linalg.solve(X.T @ (X * (p * (1 - p))[:, None]) + l2 * np.eye(len(w)), X.T @ (p - y) + l2 * w)
        w -= step
        if np.abs(step).max() < 1e-9:
            break
    return w


def operating(score: np.ndarray, right: np.ndarray, fine: np.ndarray, queries: int) -> tuple[float, float, float]:
    """(best precision with recall at (0.25 m, 2 deg) down by <= 2 points, its recall, the
    recall at the lowest threshold reaching 95 % precision) over thresholds on `score`."""
    best, at95 = (math.nan, math.nan), math.nan
    for t in np.unique(score):
        keep = score >= t
        if fine.sum() - fine[keep].sum() <= 0.02 * queries and (math.isnan(best[0]) or right[keep].mean() > best[0]):
            best = (right[keep].mean(), fine[keep].sum() / queries)
        if math.isnan(at95) and right[keep].mean() >= 0.95:
            at95 = fine[keep].sum() / queries
    return (*best, 0.0 if math.isnan(at95) else at95)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="small-bench", choices=tuple(BENCH_SCENES))
    ap.add_argument("--method", default="fuseloc-heavy", choices=("vanilla", "fuseloc-light", "fuseloc-heavy"))
    ap.add_argument("--bench-feature", default="sift", choices=("default", *FEATURES))
    ap.add_argument("--top", type=int, default=1, help="database images whose points are expected")
    ap.add_argument("--radius", type=float, default=6.0, help="pixels around a projected point")
    args = ap.parse_args(argv)
    rows, queries = collect(args.dataset, args.method, bench_feature(args.bench_feature), args.top, args.radius)
    right = np.array([r["t"] <= 5 and r["r"] <= 10 for r in rows])
    fine = np.array([r["t"] <= 0.25 and r["r"] <= 2 for r in rows])
    print(f"{args.dataset} {args.method} {args.bench_feature}: {queries} queries, {len(rows)} RANSAC poses, "
          f"{right.sum()} right, {fine.sum()} within (0.25 m, 2 deg)")
    for cue in CUE_NAMES[4:]:
        v = np.array([r[cue] for r in rows])
        print(f"  {cue}: median right {np.median(v[right]):.2f}, wrong {np.median(v[~right]):.2f} "
              f"(wrong 90th percentile {np.quantile(v[~right], 0.9):.2f})")
    X = {c: np.array([math.log(max(r[c], 1)) if c == "inliers" else r[c] for r in rows]) for c in CUE_NAMES}
    models = [("shipped score", np.array([r["score"] for r in rows]))]
    for cues in (CUE_NAMES[:4], CUE_NAMES):
        A = np.column_stack([np.ones(len(rows)), *[X[c] for c in cues]])
        models.append((f"refit on {', '.join(cues)}", 1 / (1 + np.exp(-A @ fit(A, right.astype(float))))))
    for label, score in models:
        precision, recall, at95 = operating(score, right, fine, queries)
        print(f"  {label}: precision {100 * precision:.1f} % at recall {100 * recall:.1f} % (unverified "
              f"{100 * fine.sum() / queries:.1f} %); at 95 % precision recall {100 * at95:.1f} %")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""RANSAC-PnP settings on the benchmark's real 2D-3D matches: the time tail against recall.

    .venv/bin/python -m bench.pnp_tail --datasets city-small city-small-s1 --methods light-fast heavy --threads 1

Each query's 2D-3D matches, exactly as the localizer preset (`--methods`, as shipped) hands them
to RANSAC (`Localizer.matches`: fused search, covisibility vote), are computed once from
`bench/fuseloc_benchmark.py`'s caches (outputs/bench/<dataset>, read only; the codebook of the
fusion preset `--fusion`, the shipped default unless told) and kept under
`--out`/<dataset>/ransac-input-<method>-<fusion tag>.npz, with each match's descriptor distance
(PROSAC's sampling priority). Then every
PoseConfig variant (`VARIANTS`) estimates and verifies the pose of every query
(`pipeline.pose.estimate_pose`, `pipeline.verification.verify_pose`, the preset's verification),
variants interleaved per query. Reported per (method, variant): recall at (0.25 m, 2 deg) and
(5 m, 10 deg), precision, and PnP + verification time per query: p50 / p90 / p99 / mean, and
the mean over the queries that return no pose (where a long RANSAC buys nothing).

Measured 2026-12-17, `--datasets city-small city-small-s1 --methods light-fast heavy --threads 1 --fusion random-unit`,
all 96 queries per seed (4 conditions), on the shared machine at load average 15-28 (other
work running: times are for comparing rows within one dataset and method only). "uniform 100k"
is every preset's RANSAC before this change (`LOCALIZER_POSE` then: 8 px, at most 10^5
iterations, uniform sampling); "PROSAC 10k" is it since:

| dataset | method | variant | localized | (0.25 m, 2°) | (5 m, 10°) | precision | p50 ms | p90 ms | p99 ms | mean ms | mean ms, no pose |
|---|---|---|---|---|---|---|---|---|---|---|---|
| city-small | light-fast | uniform 100k | 34/96 | 27.1 | 27.1 | 76.5 | 49.4 | 302.9 | 1106.6 | 139.8 | 184.4 |
| city-small | light-fast | uniform 10k | 34/96 | 27.1 | 27.1 | 76.5 | 49.0 | 188.8 | 308.2 | 77.3 | 90.1 |
| city-small | light-fast | uniform 100k, p 0.99 | 34/96 | 27.1 | 27.1 | 76.5 | 45.9 | 162.8 | 604.9 | 79.7 | 100.1 |
| city-small | light-fast | PROSAC 10k | 34/96 | 27.1 | 27.1 | 76.5 | 54.2 | 206.8 | 244.2 | 78.0 | 86.2 |
| city-small | light-fast | PROSAC 5k | 34/96 | 27.1 | 27.1 | 76.5 | 48.3 | 105.6 | 158.5 | 56.5 | 56.5 |
| city-small | heavy | uniform 100k | 40/96 | 35.4 | 36.5 | 87.5 | 1597.5 | 8108.5 | 10808.4 | 3270.6 | 3953.4 |
| city-small | heavy | uniform 10k | 37/96 | 32.3 | 33.3 | 86.5 | 492.3 | 813.2 | 1130.6 | 469.7 | 412.8 |
| city-small | heavy | uniform 100k, p 0.99 | 40/96 | 35.4 | 36.5 | 87.5 | 950.6 | 7088.5 | 9376.5 | 2660.1 | 3239.7 |
| city-small | heavy | PROSAC 10k | 40/96 | 36.5 | 36.5 | 87.5 | 498.8 | 876.8 | 1394.8 | 502.0 | 412.5 |
| city-small | heavy | PROSAC 5k | 42/96 | 37.5 | 37.5 | 85.7 | 288.6 | 511.8 | 634.2 | 280.9 | 208.7 |
| city-small-s1 | light-fast | uniform 100k | 38/96 | 27.1 | 27.1 | 68.4 | 106.6 | 511.6 | 1797.2 | 232.9 | 275.9 |
| city-small-s1 | light-fast | uniform 10k | 38/96 | 27.1 | 27.1 | 68.4 | 91.4 | 294.1 | 536.1 | 128.2 | 121.0 |
| city-small-s1 | light-fast | uniform 100k, p 0.99 | 38/96 | 27.1 | 27.1 | 68.4 | 74.7 | 407.6 | 851.1 | 141.3 | 161.7 |
| city-small-s1 | light-fast | PROSAC 10k | 38/96 | 27.1 | 27.1 | 68.4 | 95.3 | 351.2 | 726.9 | 147.5 | 131.6 |
| city-small-s1 | light-fast | PROSAC 5k | 38/96 | 27.1 | 27.1 | 68.4 | 88.5 | 181.4 | 764.6 | 103.1 | 81.9 |
| city-small-s1 | heavy | uniform 100k | 43/96 | 35.4 | 35.4 | 79.1 | 926.9 | 4686.7 | 13452.1 | 1849.5 | 1714.8 |
| city-small-s1 | heavy | uniform 10k | 42/96 | 34.4 | 34.4 | 78.6 | 193.1 | 817.2 | 1876.7 | 337.2 | 207.0 |
| city-small-s1 | heavy | uniform 100k, p 0.99 | 43/96 | 35.4 | 35.4 | 79.1 | 694.4 | 3642.7 | 7865.0 | 1401.5 | 1599.9 |
| city-small-s1 | heavy | PROSAC 10k | 44/96 | 36.5 | 36.5 | 79.5 | 168.6 | 982.0 | 1455.4 | 324.2 | 197.3 |
| city-small-s1 | heavy | PROSAC 5k | 44/96 | 36.5 | 36.5 | 79.5 | 96.2 | 502.5 | 713.7 | 184.2 | 110.3 |

What it shows. The tail is RANSAC running to its cap: on queries that return no pose (night,
most underexposed) and on heavy's 1,024 1-NN matches at a few per cent inliers, where
PoseLib's own stopping rule (3x the iterations for the best model's inlier ratio) asks for
more than 10^5. The min_inliers bound (`PoseConfig.bound_by_min_inliers`) cannot help there:
at N = 200-1,000 matches, 12 inliers need 5 x 10^4 - 7 x 10^6 iterations. A lower success
probability helps the median only. A uniform 10^4 cap fixes the tail and keeps light-fast's
recall (its vote leaves a few hundred matches) but loses 3 and 1 of heavy's queries;
PROSAC (samples drawn best descriptor distance first, `PoseConfig.progressive_sampling`) at
the same cap loses none: heavy localizes one more query per seed than 10^5 uniform
iterations, at 6-10x less mean PnP time. PROSAC 5k was better still here; 10^4 was kept, the
cap every table of docs/benchmark.md was measured at, because the same cap bounds hloc's
RANSAC, whose 2D-2D matches carry no ranking (uniform sampling: capped lower, it would lose
queries of the baseline).
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.common import ROOT, load_average, markdown_table, set_threads
from bench.index_localization import CODEBOOK, cache_dir, load_queries

logger = logging.getLogger("pnp_tail")

FINE, COARSE = (0.25, 2.0), (5.0, 10.0)


def variants(base) -> dict:
    """label -> PoseConfig, each a change of the preset's `base` (since PROSAC, the preset's is
    `pipeline.localize.LOCALIZER_POSE`: PROSAC, at most 10^4 iterations). "uniform 100k" is the
    RANSAC every preset ran before it."""
    uniform = replace(base, progressive_sampling=False)
    return {
        "uniform 100k": replace(uniform, max_iterations=100_000),
        "uniform 10k": replace(uniform, max_iterations=10_000),
        "uniform 100k, p 0.99": replace(uniform, max_iterations=100_000, success_prob=0.99),
        "PROSAC 10k": replace(base, progressive_sampling=True, max_iterations=10_000),
        "PROSAC 5k": replace(base, progressive_sampling=True, max_iterations=5_000),
    }


def dump_matches(dataset: str, method: str, path: Path, fusion_preset: str = "default") -> Path:
    """The RANSAC input of every query of `dataset` under preset `method`, on the codebook fused
    with `fusion_preset` -> npz at `path`."""
    from fuseloc.pipeline.fusion import FUSION_PRESETS
    from fuseloc.pipeline.localize import Localizer, localizer_preset
    from fuseloc.storage.codebook_file import load_codebook

    if path.is_file():
        return path
    fusion = FUSION_PRESETS[fusion_preset]
    qs = load_queries(dataset)
    codebook = load_codebook(cache_dir(dataset) / CODEBOOK.format(tag=fusion.tag))
    localizer = Localizer(codebook, localizer_preset(method))
    arrays = {}
    for i, q in enumerate(qs.queries):
        fused = localizer.fuse_query(qs.store.get(q.name), qs.globals[q.name], q.camera, q.name)
        (m,) = localizer.search_fused([fused])
        if m is None:
            kp, xyz, dist = np.zeros((0, 2)), np.zeros((0, 3)), np.zeros(0)
        else:  # what `Localizer.estimate_fused` hands to RANSAC, with the sampling priority
            (sel,) = localizer.candidate_matches(fused, m.rows, m.points, {})
            kp, xyz, dist = fused.keypoints[m.rows[sel]], codebook.xyz[m.points[sel]], m.distances[sel]
        arrays[f"{i}/kp"], arrays[f"{i}/xyz"], arrays[f"{i}/dist"] = kp, xyz, dist
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez(path, **arrays)
    logger.info("%s %s: matches of %d queries -> %s", dataset, method, len(qs.queries), path)
    return path


def run(dataset: str, method: str, out: Path, only=None, fusion_preset: str = "default") -> dict[str, dict]:
    from fuseloc.core.geometry import pose_error
    from fuseloc.pipeline.localize import localizer_preset
    from fuseloc.pipeline.pose import estimate_pose
    from fuseloc.pipeline.verification import verify_pose

    qs = load_queries(dataset)
    from fuseloc.pipeline.fusion import FUSION_PRESETS

    tag = FUSION_PRESETS[fusion_preset].tag  # in the file name: matches of another fusion are never reused
    data = np.load(dump_matches(dataset, method, out / dataset / f"ransac-input-{method}-{tag}.npz", fusion_preset))
    preset = localizer_preset(method)
    configs = {k: v for k, v in variants(preset.pose).items() if only is None or k in only}
    labels = list(configs)
    stats = {k: {"t": [], "fine": 0, "coarse": 0, "localized": 0, "fail_t": []} for k in labels}
    for i, q in enumerate(qs.queries):
        kp, xyz, dist = data[f"{i}/kp"], data[f"{i}/xyz"], data[f"{i}/dist"]
        j = i % len(labels)
        for label in labels[j:] + labels[:j]:
            pose = configs[label]
            t = time.perf_counter()
            est = estimate_pose(kp, xyz, q.camera, pose, dist)
            verdict = verify_pose(est, kp, xyz, q.camera, pose.max_reproj_error, preset.verification)
            dt_s = time.perf_counter() - t
            s = stats[label]
            s["t"].append(dt_s)
            if est is not None and (verdict is None or verdict.passed):
                s["localized"] += 1
                dt, dr = pose_error(est.cam_from_world, qs.ground_truth[q.name])
                s["fine"] += dt <= FINE[0] and dr <= FINE[1]
                s["coarse"] += dt <= COARSE[0] and dr <= COARSE[1]
            else:
                s["fail_t"].append(dt_s)
    n = len(qs.queries)
    out_rows = {}
    for label in labels:
        s = stats[label]
        ms = 1000 * np.asarray(s["t"])
        out_rows[label] = {
            "localized": s["localized"], "n": n, "fine": 100 * s["fine"] / n, "coarse": 100 * s["coarse"] / n,
            "precision": 100 * s["coarse"] / max(s["localized"], 1),
            "p50": np.percentile(ms, 50), "p90": np.percentile(ms, 90), "p99": np.percentile(ms, 99),
            "mean": ms.mean(), "fail_mean": 1000 * np.mean(s["fail_t"]) if s["fail_t"] else 0.0,
        }
    return out_rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["city-small", "city-small-s1"])
    ap.add_argument("--methods", nargs="+", default=["light-fast", "heavy"])
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "topk")
    ap.add_argument("--variants", nargs="+", default=None, help="labels of VARIANTS to run (default: all)")
    ap.add_argument("--fusion", default="default",
                    help="fusion preset of the codebook (the tables above: random-unit, the default then)")
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    set_threads(args.threads)
    print(f"{args.threads} thread(s); before: {load_average()}", flush=True)
    head = ["dataset", "method", "variant", "localized", "(0.25 m, 2°)", "(5 m, 10°)", "precision",
            "p50 ms", "p90 ms", "p99 ms", "mean ms", "mean ms, no pose"]
    rows = []
    for dataset in args.datasets:
        for method in args.methods:
            done = run(dataset, method, args.out, args.variants, args.fusion)
            for label, r in done.items():
                rows.append([dataset, method, label, f"{r['localized']}/{r['n']}", f"{r['fine']:.1f}",
                             f"{r['coarse']:.1f}", f"{r['precision']:.1f}", f"{r['p50']:.1f}", f"{r['p90']:.1f}",
                             f"{r['p99']:.1f}", f"{r['mean']:.1f}", f"{r['fail_mean']:.1f}"])
            print(markdown_table(head, rows[-len(done):]), flush=True)
    print(f"after: {load_average()}\n")
    print(markdown_table(head, rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

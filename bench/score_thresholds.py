"""Precision and recall of the benchmark's runs as the verification threshold rises.

    .venv/bin/python -m bench.score_thresholds --datasets small-bench small-bench-s1

Reads the records bench/fuseloc_benchmark.py cached for local-only and the default
fuseloc-light / fuseloc-heavy presets (every RANSAC pose keeps its verification score, refused
ones included: `pipeline.evaluation.score_curve`), pools the scenes, and prints for each
threshold the returned poses, their precision (within 5 m, 10 deg) and the recall at
(0.25 m, 2 deg) over all queries. What an application that needs a given precision would set
with `--verification-threshold`.

Measured 2026-12-18 (SIFT, the pcaw default, both seeds, 880 queries; 0.27 is the shipped
operating point):

| method | threshold | returned | precision | recall 0.25m/2° |
|---|---|---|---|---|
| fuseloc-heavy | 0.27 | 598 | 77.8 | 52.5 |
| fuseloc-heavy | 0.50 | 538 | 79.7 | 48.6 |
| fuseloc-heavy | 0.90 | 284 | 85.2 | 27.5 |
| fuseloc-heavy | 0.99 | 27 | 88.9 | 2.7 |
| fuseloc-light | 0.27 | 601 | 75.5 | 51.1 |
| fuseloc-light | 0.90 | 299 | 82.9 | 28.2 |
| local-only | 0.27 | 606 | 64.0 | 43.8 |
| local-only | 0.90 | 266 | 75.9 | 22.8 |

No threshold gives 95 %: the wrong poses left are facade twins with the coverage and
reprojection of right ones (docs/verification.md).
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from bench.fuseloc_benchmark import BENCH_SCENES, ROOT, bench_config, bench_out, dataset_manifest, run_folder
from bench.common import markdown_table

METHODS = (("fuseloc-heavy", "fuseloc-heavy"), ("fuseloc-light", "fuseloc-light"), ("local-only", "vanilla"))
THRESHOLDS = (0.27, 0.5, 0.7, 0.8, 0.9, 0.95, 0.97, 0.99)


def pooled_curve(label: str, preset: str, scenes, out_root: Path):
    """One method's ScoreCurve (`pipeline.evaluation`) over the scored poses of all `scenes`."""
    from fuseloc.jobs.localize_set import records_path
    from fuseloc.pipeline.evaluation import ScoreCurve, score_curve
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.records import read_records

    curves = []
    for scene in scenes:
        out = bench_out(scene, out_root, None)
        gt = read_poses(load_manifest(dataset_manifest(scene, out)).resolve().ground_truth)
        folder = out / run_folder(label, bench_config(preset, None).fusion)
        curves.append(score_curve(read_records(records_path(folder / f"results-{label}.txt")), gt))
    return ScoreCurve(np.concatenate([c.scores for c in curves]),
                      np.concatenate([c.translation_errors_m for c in curves]),
                      np.concatenate([c.rotation_errors_deg for c in curves]),
                      sum(c.num_queries for c in curves), curves[0].thresholds)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=list(BENCH_SCENES), choices=tuple(BENCH_SCENES))
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    ap.add_argument("--thresholds", nargs="+", type=float, default=list(THRESHOLDS))
    args = ap.parse_args(argv)
    rows = []
    for label, preset in METHODS:
        curve = pooled_curve(label, preset, args.datasets, args.out)
        for th in args.thresholds:
            precision, recall, returned = curve.at(th)
            rows.append([label, f"{th:.2f}", str(returned),
                         "n/a" if np.isnan(precision) else f"{100 * precision:.1f}", f"{100 * recall[0]:.1f}"])
    print(markdown_table(["method", "threshold", "returned", "precision", "recall 0.25m/2°"], rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""How much of the place a truncated global descriptor keeps: retrieval with the truncation alone.

    .venv/bin/python -m bench.truncation_retrieval --datasets small-bench small-bench-s1

The fused codebook mixes the local descriptor with the global one truncated to the local
dimension (8192 -> 128 for VLAD-64 over SIFT), so the truncation decides how much place
information reaches the matching. This retrieves every benchmark query's nearest database image
(cosine) with the full global descriptor and with each truncation of it, fitted on the
database's global descriptors where it needs a fit (`pca`, `pcaw`), and reports R@1 by pose per
condition: the top-1 database camera within 10 m and 45 deg of the query's (the rule of
bench/oracle_retrieval.py).

Inputs, read only: bench/fuseloc_benchmark.py's caches under outputs/bench/<scene>/<feature>
(the database and query VLADs, the local-only codebook for the database poses) and the scene's
ground truth.

Measured 2026-12-18 (SIFT, VLAD-64; 110 queries per condition and seed), R@1:

| scene | descriptor | blur | day | night | underexposed |
|---|---|---|---|---|---|
| small-bench | full (8192) | 0.85 | 0.79 | 0.01 | 0.75 |
| small-bench | random-0 | 0.33 | 0.68 | 0.00 | 0.33 |
| small-bench | pca | 0.80 | 0.79 | 0.01 | 0.68 |
| small-bench | pcaw | 0.81 | 0.78 | 0.01 | 0.75 |
| small-bench-s1 | full (8192) | 0.84 | 0.80 | 0.00 | 0.73 |
| small-bench-s1 | random-0 | 0.35 | 0.60 | 0.00 | 0.21 |
| small-bench-s1 | pca | 0.85 | 0.79 | 0.00 | 0.68 |
| small-bench-s1 | pcaw | 0.83 | 0.81 | 0.00 | 0.74 |

A random subset of 128 entries keeps a third of the place under blur and low light; the
database's principal directions keep nearly all of it (docs/ablation.md).
"""
from __future__ import annotations

import argparse
import collections
import sys
from pathlib import Path

import numpy as np

from bench.fuseloc_benchmark import BENCH_SCENES, ROOT, bench_config, bench_out, condition_of, dataset_manifest

TRUNCATIONS = ("random-0", "pca", "pcaw")


def recall_at_1(db: np.ndarray, queries: np.ndarray, correct) -> np.ndarray:
    """`[M x G]` database, `[Q x G]` queries -> `[Q]` bool: is the cosine top-1 correct
    (`correct(q, j)`)?"""
    def unit(x):
        return x / np.maximum(np.linalg.norm(x, axis=1, keepdims=True), 1e-12)

    top = (unit(queries) @ unit(db).T).argmax(axis=1)
    return np.array([correct(q, int(j)) for q, j in enumerate(top)])


def scene_table(name: str, out_root: Path, truncations=TRUNCATIONS) -> list[list[str]]:
    from bench.oracle_retrieval import centre_and_axis, database_poses, pose_close
    from fuseloc.pipeline.fusion import TruncationConfig, make_truncation
    from fuseloc.jobs.localize_set import codebook_path, global_path, global_tag
    from fuseloc.storage.codebook_file import load_codebook, read_global_descriptors
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses

    out = bench_out(name, out_root, None)
    base = bench_config("vanilla", None)  # the benchmark's own stages: its global and local-only codebook
    db = read_global_descriptors(global_path(out, base.global_descriptor, "db"))
    qs = read_global_descriptors(global_path(out, base.global_descriptor, "queries"))
    codebook = codebook_path(out, base.feature, global_tag(base.global_descriptor), base.fusion)
    book = load_codebook(codebook)
    if list(map(str, book.db_image_names)) != list(map(str, db.names)):
        raise SystemExit(f"{db_file} and {codebook} list other database images")
    db_c, db_a = database_poses(book)
    gt = read_poses(load_manifest(dataset_manifest(name, out)).resolve().ground_truth)
    names = [str(n) for n in qs.names]
    poses = [centre_and_axis(gt[n]) for n in names]

    def correct(q, j):
        return pose_close(*poses[q], db_c[j], db_a[j])

    conditions = sorted({condition_of(n) for n in names})
    rows = []
    X, Q = db.descriptors.astype(np.float32), qs.descriptors.astype(np.float32)
    variants = [(f"full ({X.shape[1]})", X, Q)]
    for t in truncations:
        trunc = make_truncation(TruncationConfig(t), X.shape[1], book.descriptors.shape[1])
        if trunc.needs_fit:
            trunc.fit(X)
        variants.append((t, trunc.apply(X), trunc.apply(Q)))
    for label, x, q in variants:
        hit = recall_at_1(x, q, correct)
        by = collections.defaultdict(list)
        for n, h in zip(names, hit):
            by[condition_of(n)].append(h)
        rows.append([name, label, *[f"{np.mean(by[c]):.2f}" for c in conditions]])
    return [["scene", "descriptor", *conditions]] + rows


def main(argv=None) -> int:
    from bench.common import markdown_table

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=list(BENCH_SCENES), choices=tuple(BENCH_SCENES))
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "bench")
    args = ap.parse_args(argv)
    tables = [scene_table(name, args.out) for name in args.datasets]
    print(markdown_table(tables[0][0], [r for t in tables for r in t[1:]]))
    return 0


if __name__ == "__main__":
    sys.exit(main())

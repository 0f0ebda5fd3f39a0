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
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from bench.fuseloc_benchmark import BENCH_SCENES, ROOT, bench_config, bench_out, condition_of, dataset_manifest

TRUNCATIONS = ("random-0", "pca", "pcaw")


@dataclass(frozen=True)
class SceneRetrieval:
    """A benchmark scene's retrieval inputs, as bench/fuseloc_benchmark.py cached them: the
    database and query global descriptors `[M x G]` / `[Q x G]`, the query names, the database
    cameras (centres and viewing directions `[M x 3]`), the query poses by name, and the local
    descriptors' dimension D."""

    db: np.ndarray
    queries: np.ndarray
    names: list[str]
    db_centres: np.ndarray
    db_axes: np.ndarray
    ground_truth: dict
    local_dim: int

    def top1_correct(self, db: np.ndarray | None = None, queries: np.ndarray | None = None) -> np.ndarray:
        """`[Q]` bool: is each query's cosine top-1 database image a correct retrieval (camera
        within 10 m and 45 deg, bench/oracle_retrieval.py's rule)? `db` / `queries`: other
        descriptors of the same images (e.g. truncated ones); default the cached globals."""
        from bench.oracle_retrieval import centre_and_axis, pose_close
        from fuseloc.pipeline.global_features.base import l2_normalise
        from fuseloc.pipeline.global_features.retrieval import nearest_database_images

        db = self.db if db is None else db
        queries = self.queries if queries is None else queries
        top, _ = nearest_database_images(l2_normalise(queries), l2_normalise(db))
        return np.array([pose_close(*centre_and_axis(self.ground_truth[n]), self.db_centres[j], self.db_axes[j])
                         for n, j in zip(self.names, top[:, 0])])


def load_scene_retrieval(name: str, out_root: Path, feature: dict | None = None) -> SceneRetrieval:
    """A scene's cached retrieval inputs with local features `feature` (bench_feature; None: the
    default), whose VLAD they are."""
    from bench.oracle_retrieval import database_poses
    from fuseloc.jobs.localize_set import codebook_path, global_path, global_tag
    from fuseloc.storage.codebook_file import load_codebook, read_global_descriptors
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses

    out = bench_out(name, out_root, feature) if name in BENCH_SCENES else out_root / name  # city-small: no feature folder
    base = bench_config("vanilla", feature)  # the benchmark's own stages: its global and local-only codebook
    db_file = global_path(out, base.global_descriptor, "db")
    db = read_global_descriptors(db_file)
    qs = read_global_descriptors(global_path(out, base.global_descriptor, "queries"))
    codebook = codebook_path(out, base.feature, global_tag(base.global_descriptor), base.fusion)
    book = load_codebook(codebook)
    if list(map(str, book.db_image_names)) != list(map(str, db.names)):
        raise SystemExit(f"{db_file} and {codebook} list other database images")
    db_c, db_a = database_poses(book)
    gt = read_poses(load_manifest(dataset_manifest(name, out)).resolve().ground_truth)
    return SceneRetrieval(db.descriptors.astype(np.float32), qs.descriptors.astype(np.float32),
                          [str(n) for n in qs.names], db_c, db_a, gt, int(book.descriptors.shape[1]))


def scene_table(name: str, out_root: Path, truncations=TRUNCATIONS) -> list[list[str]]:
    from fuseloc.pipeline.fusion import TruncationConfig, make_truncation

    scene = load_scene_retrieval(name, out_root)
    X, Q = scene.db, scene.queries
    variants = [(f"full ({X.shape[1]})", X, Q)]
    for t in truncations:
        trunc = make_truncation(TruncationConfig(t), X.shape[1], scene.local_dim)
        if trunc.needs_fit:
            trunc.fit(X)
        variants.append((t, trunc.apply(X), trunc.apply(Q)))
    conditions = sorted({condition_of(n) for n in scene.names})
    rows = []
    for label, x, q in variants:
        by = collections.defaultdict(list)
        for n, h in zip(scene.names, scene.top1_correct(x, q)):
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

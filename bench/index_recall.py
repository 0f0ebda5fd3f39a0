"""Recall@1 and speed of approximate FAISS indices against exact (flat) search, on real
descriptors: local features of every Strecha database image (i % 3 != 1, all three scenes) as
the indexed set, and those of the query images (i % 3 == 1) as queries.

    .venv/bin/python -m bench.index_recall --threads 2 [--feature sift] [--resize 1024]
        [--max-keypoints 4096] [--queries 5000] [--cache /tmp/fuseloc-bench]

recall@1: fraction of queries whose approximate nearest neighbour is the exact one (ties of
equal distance count as hits). "also top-2": the exact first and second neighbours both found,
which the ratio test needs. Times are per 1,000 queries. Descriptors are extracted once and
cached (npz) under --cache.

Measured 2026-12-14 on the 2-core development machine while other jobs ran on it (load
average 8-14: wall-clock times are inflated several-fold, ratios are what to read), --threads 2,
SIFT r1024 k4096: 126,976 database x 5,000 query descriptors (float16 storage as in the codebook):

| index | build s | search ms / 1k queries | speed-up | recall@1 | also top-2 |
|---|---|---|---|---|---|
| flat (exact) | 0.5 | 4978 | 1.0x | 1.000 | 1.000 |
| ivf-flat nprobe=4 | 75.2 | 89 | 56.1x | 0.824 | 0.689 |
| ivf-flat nprobe=8 | 75.2 | 104 | 47.8x | 0.904 | 0.810 |
| ivf-flat nprobe=16 | 75.2 | 229 | 21.8x | 0.955 | 0.902 |
| ivf-flat nprobe=32 | 75.2 | 418 | 11.9x | 0.985 | 0.963 |
| ivf-flat nprobe=64 | 75.2 | 892 | 5.6x | 0.995 | 0.989 |
| ivf-fp16 nprobe=16 | 127.9 | 194 | 25.6x | 0.955 | 0.902 |
| ivf-fp16 nprobe=32 | 127.9 | 370 | 13.5x | 0.985 | 0.963 |
| hnsw M=32 ef_search=32 | 69.0 | 304 | 16.4x | 0.988 | 0.974 |
| hnsw M=32 ef_search=64 | 69.0 | 690 | 7.2x | 0.997 | 0.994 |
| hnsw M=32 ef_search=128 | 69.0 | 1042 | 4.8x | 0.999 | 0.998 |
| ivf-pq m=32 nprobe=16 | 177.7 | 286 | 17.4x | 0.820 | 0.614 |
| ivf-pq m=32 nprobe=32 | 177.7 | 558 | 8.9x | 0.836 | 0.638 |

(nlist = 4 sqrt(P) = 1425.) Defaults chosen from it (`IndexConfig`): auto = flat up to 50,000
points (no training, exact; flat search time grows linearly, ~5 s per 1k queries at 127k here),
ivf-flat above with nprobe = 32; hnsw efSearch = 32.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import STRECHA
from fuseloc.core.features import FeatureConfig
from fuseloc.pipeline.features.registry import get_extractor
from fuseloc.pipeline.index import IndexConfig, build_index
from fuseloc.storage.images import read_image

SCENES = ["fountain-P11", "entry-P10", "Herz-Jesus-P25"]

# One build per structure; the search parameters are swept on the built index.
VARIANTS: list[tuple[str, IndexConfig, str, list[int]]] = [
    ("ivf-flat", IndexConfig(kind="ivf-flat"), "nprobe", [4, 8, 16, 32, 64]),
    ("ivf-fp16", IndexConfig(kind="ivf-fp16"), "nprobe", [16, 32]),
    ("hnsw M=32", IndexConfig(kind="hnsw", hnsw_m=32), "ef_search", [32, 64, 128]),
    ("ivf-pq m=32", IndexConfig(kind="ivf-pq", pq_m=32), "nprobe", [16, 32]),
]


def load_descriptors(feature: str, resize: int, max_keypoints: int, cache: Path):
    """(database `[P x D]`, queries `[Q x D]`) float32, extracted once and cached."""
    path = cache / f"strecha-{feature}-r{resize}-k{max_keypoints}.npz"
    if path.is_file():
        data = np.load(path)
        return data["database"], data["queries"]
    extractor = get_extractor(FeatureConfig(name=feature, max_keypoints=max_keypoints, resize_max=resize))
    database, queries = [], []
    from tqdm import tqdm

    images = [p for s in SCENES for p in sorted((STRECHA / s / "images").glob("*.jpg"))]
    if not images:
        sys.exit(f"no Strecha images under {STRECHA}")
    for p in tqdm(images, desc=f"{feature} features"):
        desc = extractor.extract(read_image(p)).descriptors
        (queries if int(p.stem) % 3 == 1 else database).append(desc)
    database, queries = np.concatenate(database), np.concatenate(queries)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(path, database=database, queries=queries)
    return database, queries


def timed_search(index, queries, k):
    index.search(queries[:100], k)  # warm-up
    t = time.perf_counter()
    out = index.search(queries, k)
    return out, (time.perf_counter() - t) * 1000 / len(queries) * 1000


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--feature", default="sift")
    ap.add_argument("--resize", type=int, default=1024)
    ap.add_argument("--max-keypoints", type=int, default=4096)
    ap.add_argument("--queries", type=int, default=5000)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--cache", type=Path, default=Path("/tmp/fuseloc-bench"))
    ap.add_argument("--only", default="", help="comma-separated substrings of variant names")
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)

    database, queries = load_descriptors(args.feature, args.resize, args.max_keypoints, args.cache)
    rng = np.random.default_rng(0)
    queries = queries[np.sort(rng.choice(len(queries), min(args.queries, len(queries)), replace=False))]
    database16 = database.astype(np.float16)  # the codebook's storage type
    queries = queries.astype(np.float32)
    print(f"{args.feature} r{args.resize} k{args.max_keypoints}: database {database.shape}, "
          f"queries {queries.shape}, {args.threads} threads")

    t = time.perf_counter()
    flat = build_index(database16, IndexConfig(kind="flat", num_threads=args.threads))
    flat_build = time.perf_counter() - t
    (d_exact, i_exact), flat_ms = timed_search(flat, queries, 2)
    rows = [("flat (exact)", flat_build, flat_ms, 1.0, 1.0)]
    for name, config, param, values in VARIANTS:
        if args.only and not any(s in name for s in args.only.split(",")):
            continue
        config = IndexConfig(**{**config.__dict__, "num_threads": args.threads})
        t = time.perf_counter()
        index = build_index(database16, config)
        build = time.perf_counter() - t
        for value in values:
            index.set_search_parameters(**{param: value})
            (d, i), ms = timed_search(index, queries, 2)
            # A hit: the same point, or one at the same exact distance (duplicate descriptors).
            hit1 = (i[:, 0] == i_exact[:, 0]) | np.isclose(d[:, 0], d_exact[:, 0], rtol=1e-4, atol=1e-6)
            hit2 = hit1 & ((i[:, 1] == i_exact[:, 1]) | np.isclose(d[:, 1], d_exact[:, 1], rtol=1e-4, atol=1e-6))
            rows.append((f"{name} {param}={value}", build, ms, hit1.mean(), hit2.mean()))
        print(f"  {name}: built in {build:.1f} s", flush=True)

    print("\n| index | build s | search ms / 1k queries | speed-up | recall@1 | also top-2 |")
    print("|---|---|---|---|---|---|")
    for name, build, ms, r1, r2 in rows:
        print(f"| {name} | {build:.1f} | {ms:.0f} | {flat_ms / ms:.1f}x | {r1:.3f} | {r2:.3f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Approximate codebook index vs exact (flat) search: search speed on a >= 1M-point codebook and
localization recall on the real benchmark codebooks.

    .venv/bin/python -m bench.index_localization speed --points 1000000 --queries 2000 --threads 1
    .venv/bin/python -m bench.index_localization recall --datasets city-small strecha --threads 1

`speed`: a synthetic codebook of `--points` 128-D descriptors stored as float16, built from real
SIFT descriptors of the Strecha database images (`bench/index_recall.py`'s cache): each point is
a real descriptor plus Gaussian noise (norm `--noise` times the median nearest-neighbour distance
of the real set), clipped at 0 and L2-normalised like RootSIFT, so the set keeps the clustered
structure of real descriptors instead of uniform noise (on which IVF and HNSW behave very
differently). Queries are real descriptors of the Strecha query images (never in the codebook).
Reported: build time, queries/s of the k=1 search, speed-up over flat, and descriptor recall@1
(the approximate nearest neighbour is the exact one).

`recall`: the codebooks `bench/fuseloc_benchmark.py` built (its caches under outputs/bench/<dataset>),
every query localized from its precomputed features with each index (same PoseConfig as the
benchmark), recall at the three thresholds, the ratio approx / flat at (0.25 m, 2 deg), and the
share of 2D-3D matches identical to flat's. Run the benchmark first for the caches.

Measured 2026-12-14. Speed on the quiet machine (load 1.0-2.0), after the coarse assignment
moved to BLAS (`pipeline.index.CoarseQuantizer`) and fp16 codes became the default, with
`speed --points 1000000 --queries 1000 --threads 2 --kinds ivf-flat ivf-fp16` (nlist 4000):

| index | build s | queries/s | speed-up | descriptor recall@1 |
|---|---|---|---|---|
| flat (exact) | 1.5 | 92 | 1.0x | 1.000 |
| ivf-flat nprobe=8 | 110.4 | 5618 | 60.8x | 0.880 |
| ivf-flat nprobe=16 | 110.4 | 2981 | 32.3x | 0.917 |
| ivf-flat nprobe=32 | 110.4 | 1544 | 16.7x | 0.952 |
| ivf-flat nprobe=64 | 110.4 | 827 | 9.0x | 0.984 |
| ivf-fp16 nprobe=16 | 110.2 | 4224 | 45.7x | 0.917 |
| ivf-fp16 nprobe=32 | 110.2 | 2537 | 27.5x | 0.952 |

After fp16 codes stopped being residuals (`by_residual=False`, exact for fp16 codebooks), `speed
--points 1000000 --queries 1000 --threads 2 --kinds ivf-fp16`: flat 171 queries/s this time (the
flat rate itself swings 92-171 between runs), ivf-fp16 nprobe=16 4605 (26.9x), nprobe=32 2257
(13.2x), same descriptor recall (0.917, 0.952); build 90.6 s.

(An earlier run on the shared machine at load 7-17 gave 84x for ivf-flat nprobe=32: flat had
been timed at the higher load, 10 queries/s; the quiet figure above is the one to quote.)

recall, `recall --datasets strecha --threads 1` and `recall --datasets city-small --indices nprobe=32
--threads 1` on the shared machine; the ivf-fp16 rows from `recall --datasets city-small strecha
--indices fp16 --threads 1` on the quiet machine (city: the 96 queries of 4 conditions; strecha:
5,568-point codebooks, nlist 142):

| dataset | codebook | index | 0.25m/2° | 0.5m/5° | 5m/10° | ratio | matches = flat |
|---|---|---|---|---|---|---|---|
| strecha | light l1 | ivf-flat nprobe=32 | 100.0 | 100.0 | 100.0 | 1.000 | 0.998 |
| strecha | light l1 | ivf-flat nprobe=64 / hnsw ef=64 | 100.0 | 100.0 | 100.0 | 1.000 | 1.000 / 0.999 |
| strecha | light l1 | ivf-fp16 nprobe=32 | 100.0 | 100.0 | 100.0 | 1.000 | 0.998 |
| strecha | heavy unit l0.7 | ivf-flat nprobe=32 | 100.0 | 100.0 | 100.0 | 1.000 | 0.997 |
| strecha | heavy unit l0.7 | ivf-fp16 nprobe=32 | 100.0 | 100.0 | 100.0 | 1.000 | 0.997 |
| city-small | light l1 (25,405 pts) | flat | 30.2 | 30.2 | 30.2 | 1.000 | 1.000 |
| city-small | light l1 | ivf-flat nprobe=32 | 30.2 | 30.2 | 30.2 | 1.000 | 0.987 |
| city-small | light l1 | ivf-fp16 nprobe=32 | 30.2 | 30.2 | 30.2 | 1.000 | 0.987 |
| city-small | heavy unit l0.7 | flat | 37.5 | 37.5 | 38.5 | 1.000 | 1.000 |
| city-small | heavy unit l0.7 | ivf-flat nprobe=32 | 37.5 | 37.5 | 38.5 | 1.000 | 0.946 |
| city-small | heavy unit l0.7 | ivf-fp16 nprobe=32 | 37.5 | 37.5 | 38.5 | 1.000 | 0.946 |

On a benchmark scene with the default fusion, `recall --datasets small-bench-s1 --indices fp16
--variants heavy --threads 1` (2026-12-18, 440 queries, quiet machine, load 1-2.7; the benchmark's
uniform RANSAC, so 53.0 here against the preset's PROSAC 57.0 in docs/benchmark.md):

| dataset | codebook | index | 0.25m/2° | 0.5m/5° | 5m/10° | ratio | matches = flat | search ms/query |
|---|---|---|---|---|---|---|---|---|
| small-bench-s1 | heavy pcaw l0.7 (24,177 pts) | flat | 53.0 | 53.2 | 53.2 | 1.000 | 1.000 | 235.4 |
| small-bench-s1 | heavy pcaw l0.7 | ivf-fp16 nprobe=32 | 53.4 | 53.9 | 53.9 | 1.009 | 0.936 | 22.9 |
| small-bench-s1 | heavy pcaw l0.7 | ivf-fp16 nprobe=64 | 53.0 | 53.4 | 53.4 | 1.000 | 0.976 | 43.5 |
| small-bench-s1 | heavy pcaw l0.7 | ivf-fp16 nprobe=128 | 53.0 | 53.2 | 53.2 | 1.000 | 0.994 | 111.1 |

So the default approximate setting (`auto` above 10k points: ivf-fp16, nlist 4 sqrt(P),
nprobe 32) meets both bars: localization recall unchanged (ratio 1.000) and 13-28x faster search
at 1M points (ivf-flat 16.7x). On the city the fp16 IVF searches a 1,024-descriptor query in
24-26 ms against flat's 332-356 ms (one thread).
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from bench.common import ROOT, load_average, set_threads
from fuseloc.pipeline.index import IndexConfig, build_index

logger = logging.getLogger("index_localization")

BENCH = ROOT / "outputs" / "bench"
SIFT_CACHE = Path("/tmp/fuseloc-bench/strecha-sift-r1024-k4096.npz")

#: (label, config, search-parameter name, values): one build per structure, parameters swept.
SPEED_VARIANTS = {
    "ivf-flat": (IndexConfig(kind="ivf-flat"), "nprobe", [8, 16, 32, 64]),
    "ivf-fp16": (IndexConfig(kind="ivf-fp16"), "nprobe", [16, 32]),
    "hnsw": (IndexConfig(kind="hnsw", hnsw_m=32), "ef_search", [32, 64, 128]),
}
#: approximate settings compared in `recall` (built per codebook: these maps are small)
RECALL_INDICES: list[tuple[str, IndexConfig]] = [
    ("flat", IndexConfig(kind="flat")),
    ("ivf-flat nprobe=32", IndexConfig(kind="ivf-flat", nprobe=32)),
    ("ivf-flat nprobe=64", IndexConfig(kind="ivf-flat", nprobe=64)),
    ("ivf-fp16 nprobe=32", IndexConfig(kind="ivf-fp16", nprobe=32)),  # the `auto` default above 10k points
    ("ivf-fp16 nprobe=64", IndexConfig(kind="ivf-fp16", nprobe=64)),
    ("ivf-fp16 nprobe=128", IndexConfig(kind="ivf-fp16", nprobe=128)),
    ("hnsw ef=64", IndexConfig(kind="hnsw", ef_search=64)),
]
#: (dataset, codebook fusion tag, variant) localized in `recall`
RECALL_RUNS = {
    "city-small": [("fuse-l1-random-0", "light"), ("fuse-l0.7-random-0-gunit", "heavy")],
    "strecha": [("fuse-l1-random-0", "light"), ("fuse-l0.7-random-0-gunit", "heavy")],
    "strecha-hard": [("fuse-l1-random-0", "light"), ("fuse-l0.7-random-0-gunit", "heavy")],
    # the benchmark scenes with the default fusion (pcaw): local-only, light and heavy
    **{scene: [("fuse-l1-random-0", "light"), ("fuse-l0.7-pcaw-gunit", "light"), ("fuse-l0.7-pcaw-gunit", "heavy")]
       for scene in ("small-bench", "small-bench-s1")},
}
CODEBOOK = "codebook-sift-k1024-r1024+vlad64-sift-k1024-r1024+{tag}.npz"
GLOBAL_QUERIES = "global-vlad64-sift-k1024-r1024-queries.npz"


# ----------------------------------------------------------------------------- speed


def synthetic_codebook(points: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """(codebook `[points x 128]` float16, queries `[Q x 128]` float32) from the real SIFT cache."""
    if not SIFT_CACHE.is_file():
        sys.exit(f"{SIFT_CACHE} missing: run bench/index_recall.py once (it extracts and caches it)")
    data = np.load(SIFT_CACHE)
    real, queries = data["database"].astype(np.float32), data["queries"].astype(np.float32)
    rng = np.random.default_rng(seed)
    # scale of the noise: the median distance of a real descriptor to its nearest other one
    sample = real[rng.choice(len(real), 2000, replace=False)]
    flat = build_index(real, IndexConfig(kind="flat"))
    d2, _ = flat.search(sample, 2)
    nn = float(np.median(np.sqrt(d2[:, 1])))
    sigma = noise * nn / np.sqrt(real.shape[1])
    out = np.empty((points, real.shape[1]), np.float16)
    for lo in range(0, points, 200_000):  # in chunks: float32 temporaries stay small
        hi = min(points, lo + 200_000)
        x = real[rng.integers(0, len(real), hi - lo)] + rng.normal(0, sigma, (hi - lo, real.shape[1])).astype(np.float32)
        np.clip(x, 0, None, out=x)
        x /= np.linalg.norm(x, axis=1, keepdims=True) + 1e-12
        out[lo:hi] = x
    logger.info("synthetic codebook %s from %d real descriptors, noise sigma %.4f (NN distance %.3f)",
                out.shape, len(real), sigma, nn)
    return out, queries


def timed_search(index, queries: np.ndarray):
    index.search(queries[:50], 1)  # warm-up
    t = time.perf_counter()
    dist, ids = index.search(queries, 1)
    return dist[:, 0], ids[:, 0], len(queries) / (time.perf_counter() - t)


def run_speed(args) -> int:
    set_threads(args.threads)
    codebook, queries = synthetic_codebook(args.points, args.noise)
    rng = np.random.default_rng(1)
    queries = queries[np.sort(rng.choice(len(queries), min(args.queries, len(queries)), replace=False))]
    print(f"codebook {codebook.shape} {codebook.dtype}, {len(queries)} real query descriptors, "
          f"{args.threads} thread(s); {load_average()}", flush=True)
    t = time.perf_counter()
    flat = build_index(codebook, IndexConfig(kind="flat", num_threads=args.threads))
    build = time.perf_counter() - t
    d_exact, i_exact, flat_qps = timed_search(flat, queries)
    del flat
    rows = [("flat (exact)", build, flat_qps, 1.0)]
    print(f"  flat: {flat_qps:.0f} queries/s", flush=True)
    for name in args.kinds:
        config, param, values = SPEED_VARIANTS[name]
        t = time.perf_counter()
        index = build_index(codebook, replace(config, num_threads=args.threads))
        build = time.perf_counter() - t
        for value in values:
            index.set_search_parameters(**{param: value})
            d, i, qps = timed_search(index, queries)
            hit = (i == i_exact) | np.isclose(d, d_exact, rtol=1e-4, atol=1e-6)
            rows.append((f"{name} {param}={value}", build, qps, float(hit.mean())))
            print(f"  {rows[-1][0]}: {qps:.0f} queries/s, recall@1 {hit.mean():.3f}", flush=True)
        del index
    print(f"\nafter: {load_average()}")
    print("\n| index | build s | queries/s | speed-up | descriptor recall@1 |\n|---|---|---|---|---|")
    for name, build, qps, r in rows:
        print(f"| {name} | {build:.1f} | {qps:.0f} | {qps / flat_qps:.1f}x | {r:.3f} |")
    return 0


# ----------------------------------------------------------------------------- recall


@dataclass
class QuerySet:
    """Precomputed query features of a benchmark dataset: query entries, a FeatureStore of their
    local features, their global descriptors by name, and the ground truth."""

    queries: list
    store: object
    globals: dict
    ground_truth: dict


def cache_dir(dataset: str) -> Path:
    """Where bench/fuseloc_benchmark.py caches `dataset`: OUT/<dataset>, and for a benchmark
    scene (small-bench, small-bench-s1) its SIFT folder OUT/<scene>/sift-k1024-r1024."""
    from bench.fuseloc_benchmark import BENCH_SCENES, bench_out

    return bench_out(dataset, BENCH, None) if dataset in BENCH_SCENES else BENCH / dataset


def load_queries(dataset: str) -> QuerySet:
    from fuseloc.storage.codebook_file import read_global_descriptors
    from fuseloc.storage.feature_store import FeatureStore
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.poses import read_poses
    from fuseloc.storage.queries import read_query_list

    from bench.fuseloc_benchmark import BENCH_SCENES, dataset_manifest

    out = cache_dir(dataset)
    manifest = Path(dataset_manifest(dataset, out)) if dataset in BENCH_SCENES else out / "data" / "dataset.json"
    if dataset == "strecha-hard":  # same queries (and feature store) as strecha
        out = BENCH / "strecha"
    if not manifest.is_file() or not (out / GLOBAL_QUERIES).is_file():
        sys.exit(f"{out}: benchmark caches missing; run bench/fuseloc_benchmark.py --datasets {dataset} first")
    m = load_manifest(manifest).resolve()
    return QuerySet(read_query_list(m.queries), FeatureStore(out / "features" / "sift-k1024-r1024"),
                    read_global_descriptors(out / GLOBAL_QUERIES).as_dict(), read_poses(m.ground_truth))


def localize_all(localizer, qs: QuerySet):
    """Every query localized from its precomputed features -> (results, matches per query)."""
    results, matches = [], {}
    for q in qs.queries:
        local = qs.store.get(q.name)
        results.append(localizer.localize_features(local, qs.globals[q.name], q.camera, q.name))
        matches[q.name] = localizer.matches(local, qs.globals[q.name], q.camera, q.name)[1]
    return results, matches


def run_recall(args) -> int:
    from bench.fuseloc_benchmark import POSE
    from fuseloc.pipeline.evaluation import (
        estimates_from_records,
        evaluate,
        threshold_label,
    )
    from fuseloc.pipeline.localize import Localizer, LocalizerConfig
    from fuseloc.storage.codebook_file import load_codebook

    set_threads(args.threads)
    print(f"{args.threads} thread(s); {load_average()}", flush=True)
    lines = []
    for dataset in args.datasets:
        qs = load_queries(dataset)
        for tag, variant in RECALL_RUNS[dataset]:
            if args.variants and variant not in args.variants:
                continue
            path = cache_dir(dataset) / CODEBOOK.format(tag=tag)
            codebook = load_codebook(path)
            flat_recall, flat_matches = None, None
            for label, config in RECALL_INDICES:
                if args.indices and label != "flat" and not any(x in label for x in args.indices):
                    continue
                t = time.perf_counter()
                index = build_index(codebook.descriptors, replace(config, num_threads=args.threads))
                build = time.perf_counter() - t
                localizer = Localizer(codebook, config=LocalizerConfig(variant=variant, pose=POSE), index=index)
                t = time.perf_counter()
                results, matches = localize_all(localizer, qs)
                seconds = time.perf_counter() - t
                e = evaluate(estimates_from_records(results), qs.ground_truth)
                search_s = sum(r.timings.get("search", 0.0) for r in results)
                if flat_recall is None:
                    flat_recall, flat_matches = e.recall, matches
                same = np.mean(np.concatenate([
                    (matches[n] == flat_matches[n]) for n in matches]).astype(float)) if matches else 1.0
                ratio = e.recall[0] / flat_recall[0] if flat_recall[0] > 0 else float("nan")
                row = (f"| {dataset} | {variant} {tag} ({codebook.num_points} pts) | {label} | "
                       + " | ".join(f"{100 * r:.1f}" for r in e.recall)
                       + f" | {ratio:.3f} | {same:.3f} | {1000 * search_s / len(results):.1f} | {build:.1f} |")
                lines.append(row)
                print(row, f"({seconds:.0f} s)", flush=True)
    th = " | ".join(threshold_label(t, r) for t, r in ((0.25, 2), (0.5, 5), (5, 10)))
    print(f"\nafter: {load_average()}")
    print(f"\n| dataset | codebook | index | {th} | recall ratio (0.25m/2°) | matches = flat | search ms/query | build s |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    print("\n".join(lines))
    return 0


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = ap.add_subparsers(dest="command", required=True)
    s = sub.add_parser("speed", help="search speed on a synthetic >= 1M-point codebook")
    s.add_argument("--points", type=int, default=1_000_000)
    s.add_argument("--queries", type=int, default=2000)
    s.add_argument("--noise", type=float, default=0.5, help="noise norm / median real NN distance")
    s.add_argument("--kinds", nargs="+", default=["ivf-flat"], choices=list(SPEED_VARIANTS))
    s.add_argument("--threads", type=int, default=1)
    s.set_defaults(func=run_speed)
    r = sub.add_parser("recall", help="localization recall, approximate vs flat, on the benchmark codebooks")
    r.add_argument("--datasets", nargs="+", default=["city-small", "strecha"], choices=list(RECALL_RUNS))
    r.add_argument("--indices", nargs="*", default=[], help="substrings of RECALL_INDICES labels (flat always runs)")
    r.add_argument("--variants", nargs="*", default=[], help="light and/or heavy (default both)")
    r.add_argument("--threads", type=int, default=1)
    r.set_defaults(func=run_recall)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    logger.setLevel(logging.INFO)
    return args.func(args)


if __name__ == "__main__":
    sys.exit(main())

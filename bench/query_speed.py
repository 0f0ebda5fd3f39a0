"""Time per query of matching + PnP for light, heavy and hierarchical localization, in one run on
the same queries (feature extraction excluded, as in the paper).

    .venv/bin/python -m bench.query_speed --dataset city-small --threads 1 [--index auto|exact|ivf|hnsw]

Inputs: `bench/fuseloc_benchmark.py`'s caches under outputs/bench/<dataset> (precomputed query
local features and global descriptors, codebooks, the map). light and heavy use the codebook
`--fusion` (default the benchmark's best heavy, unit l0.7) with the index preset `--index`
(default `auto`, the pipeline default for the map's size); hloc uses the vanilla codebook's
database global descriptors and the map and database features that codebook records (top-10
retrieval, mutual-NN 2D-2D matching with ratio 0.8, lifting, PnP). All three share one PoseConfig (the benchmark's: 8 px, at most 10k
iterations). What is timed per query (wall clock around `localize_features`):
light = fusion + codebook search + PnP; heavy = retrieval of the nearest database image +
fusion + search + PnP; hloc = retrieval + matching to the k images + lifting to 3D + PnP.

For hloc the database features are preloaded into memory and the per-image 2D->3D lifting
tables are built before timing (steady state of a service; favourable to hloc: otherwise it
would also read ~k feature files per query). Methods run interleaved per query, in a rotating
order, so load changes on the shared machine hit all three alike; FAISS and torch get
`--threads` threads. Reported: median and mean ms per query, the breakdown of the medians
(search/match vs pose), localized counts, and the ratios to hloc.

Measured 2026-12-14, all 96 city-small queries, 1 thread, codebook unit l0.7 (25,405 points).
Earlier, on the shared machine (load 7-13, 24 queries): `--index auto` (then flat) light 2550 ms
median vs hloc 636; `--index ivf` light 260 vs hloc 382 — load inflated hloc's torch matching
far more than the rest, so those ratios were wrong. On the quiet machine (load 1.1-1.9), before
the two changes below:

| run | light | heavy | light-covis | heavy-covis | hloc | hloc / light-covis (median, mean) |
|---|---|---|---|---|---|---|
| `--index ivf` (nprobe 32) | 92.7 | 88.5 | 59.8 | 76.0 | 43.4 | 0.72x, 1.00x |
| `--index ivf --nprobe 8` | 65.9 | 66.2 | 34.2 | 48.2 | 41.8 | 1.22x, 1.68x |
| `... --nprobe 8 --min-iterations 100` | 55.2 | 58.0 | 27.3 | 39.1 | 38.8 | 1.42x, 1.76x |
| `... --nprobe 8 --hloc-features disk` | 60.5 | 58.3 | 29.7 | 42.3 | 57.4 | 1.93x, 2.23x |
| `--index ivf --nprobe 4 --covisibility 5` | 45.1 | 45.9 | 18.8 | 25.9 | 33.4 | 1.78x, 2.70x |
| `--index ivf --nprobe 4 --covisibility 3` (3 runs) | 44.5-51.8 | 45.5-51.5 | 16.0-18.3 | 23.8-27.9 | 33.8-42.2 | 2.11-2.31x, 2.86-3.10x |
| `--index ivf --nlist 256 --nprobe 2 --covisibility 3` | 53.6 | 48.5 | 15.7 | 23.8 | 37.6 | 2.40x, 3.48x |
| `... --nlist 256 --nprobe 2 --covisibility 3 --min-iterations 100` (2 runs) | 41.2-45.0 | 40.6-43.8 | 12.8-14.0 | 19.9-21.9 | 33.2-34.5 | 2.36-2.68x, 3.67-3.85x |

Where the time went (nprobe 8): search 12-15 ms for every FUSELOC variant (1,024 descriptors,
IVF); PnP 43-51 ms without the vote (1-NN matches ~10% inliers, RANSAC to its cap), 15-17 ms with
it (~180 matches kept, ~25% inliers, ~1,650 iterations); hloc's ten 1k x 1k mutual-NN matchings
35 ms + PnP 3 ms. At the fastest point the search still cost ~5 ms (FAISS's flat quantizer: ~2.5
ms of it) and PnP ~5 ms, most of it on the night queries that cannot be localized, whose
RANSAC ran to the 10k cap. Two changes followed: `PoseConfig.bound_by_min_inliers` (RANSAC stops
after the iterations that would find a pose of just min_inliers inliers; for every method) and
the IVF coarse assignment through numpy's BLAS (`pipeline.index.CoarseQuantizer`), with IVF
storing fp16 codes by default (`auto`). Same quiet machine, after them (load 0.8-1.0;
`set_threads` now also caps numpy's BLAS at `--threads`):

| run | light | heavy | light-covis | heavy-covis | hloc | hloc / light-covis (median, mean) |
|---|---|---|---|---|---|---|
| `--index auto --covisibility 10` (nprobe 32, fp16) | 50.5 | 50.4 | 29.6 | 42.1 | 34.8 | 1.18x, 1.76x |
| `--index auto --nprobe 8 --covisibility 3` | 40.2 | 38.4 | 10.9 | 21.4 | 33.8 | 3.11x, 4.45x |
| `--index auto --nprobe 4 --covisibility 3` (the `*-fast` pipeline presets) | 43.2 | 42.3 | 9.9 | 18.2 | 41.3 | 4.19x, 5.30x |
| `--index auto --nprobe 2 --covisibility 3` | 49.5 | 46.8 | 8.9 | 16.3 | 45.7 | 5.15x, 6.06x |
| `--index auto --nlist 256 --nprobe 2 --covisibility 3` (2 runs) | 38.5-40.7 | 37.6-41.1 | 7.0-8.3 | 15.3-15.7 | 34.7-36.1 | 4.19-5.13x, 5.62-6.08x |
| `... --min-iterations 100` (2 runs) | 37.7-42.8 | 37.2-44.2 | 6.8-7.7 | 14.1-15.7 | 36.9-37.9 | 4.77-5.59x, 6.13-6.33x |
| `--index ivf --nlist 256 --nprobe 2 --covisibility 3 --min-iterations 100` (2 runs) | 39.5-42.9 | 37.4-41.3 | 8.1-8.6 | 16.2-16.8 | 32.8-34.9 | 4.04-4.05x, 5.38-5.42x |

(median ms per query.) Recall within (0.25 m, 2 deg) is unchanged by both changes: at nlist 256
/ nprobe 2 / top 3 light-covis localizes 28 of 96, as plain light does with exact search
(29.2 %), heavy-covis 35 (36.5 %), hloc 32; at nprobe 8 light-covis 28, heavy-covis 36; with
the default 638 cells, nprobe 4: light-covis 28, heavy-covis 35; nprobe 2: 28 and 34. The
issue's 3x for the light variant holds at nlist 256 / nprobe 2 / top 3 in every run, on the
median (4.0-5.6x) and the mean (5.4-6.3x): search ~3-4 ms, vote + PnP ~3-4 ms; and at nprobe 8
/ top 3 (3.1x, 4.5x). Plain light (no vote) stays near 1x: its RANSAC over 1,024 matches at
~10% inliers is the cost. Our hierarchical baseline is cheap (SIFT + mutual NN in memory, not
SuperGlue as in the paper's 1.6x); hloc's mean is raised by a tail of slow RANSACs.
"""
from __future__ import annotations

import argparse
import logging
import sys
import time
from dataclasses import replace

import numpy as np

from bench.fuseloc_benchmark import POSE  # noqa: E402  (one pose setup for the whole benchmark)
from bench.index_localization import BENCH, CODEBOOK, load_average, load_queries, set_threads  # noqa: E402
from fuseloc.core.geometry import pose_error

METHODS = ("light", "heavy", "light-covis", "heavy-covis", "hloc")


class InMemoryStore:
    """A FeatureStore's features held in memory: `.get(name) -> LocalFeatures`."""

    def __init__(self, store, names):
        self._features = {n: store.get(n) for n in names}

    def get(self, name):
        return self._features[name]


def build_localizers(dataset: str, fusion_tag: str, index_preset: str, ratio: float | None = None,
                     covisibility: int = 10, nprobe: int | None = None, hloc_features: str = "memory",
                     pose=POSE, nlist: int | None = None):
    from fuseloc.jobs.localize_set import _localizer
    from fuseloc.pipeline.covisibility import CovisibilityFilterConfig, PointVisibility
    from fuseloc.pipeline.hloc_baseline import HierarchicalConfig
    from fuseloc.pipeline.index import INDEX_PRESETS, build_index
    from fuseloc.pipeline.localize import Localizer, LocalizerConfig
    from fuseloc.pipeline.matchers import MatcherConfig
    from fuseloc.storage.codebook_file import load_codebook
    from fuseloc.storage.feature_store import FeatureStore

    fused = load_codebook(BENCH / dataset / CODEBOOK.format(tag=fusion_tag))
    vanilla = load_codebook(BENCH / dataset / CODEBOOK.format(tag="fuse-l1-random-0"))
    meta = vanilla.meta["local_features"]
    hloc = _localizer(vanilla, "hloc", None, HierarchicalConfig(num_retrieved=10, pose=pose), MatcherConfig(),
                      meta["model"], meta["store"])
    if hloc_features == "memory":
        hloc.feature_store = InMemoryStore(FeatureStore(meta["store"]), hloc.db_names)
    for image_id in hloc.image_ids:
        hloc.lift(image_id)
    index_config = INDEX_PRESETS[index_preset]
    if nprobe is not None:
        index_config = replace(index_config, nprobe=nprobe)
    if nlist is not None:
        index_config = replace(index_config, nlist=nlist)
    index = build_index(fused.descriptors, index_config)  # one index, shared by the FUSELOC variants
    visibility = PointVisibility.from_codebook(fused)
    covis = CovisibilityFilterConfig(top_images=covisibility)
    localizers = {"hloc": hloc}
    for variant in ("light", "heavy"):
        config = LocalizerConfig(variant=variant, ratio=ratio, index=index_config, pose=pose)
        localizers[variant] = Localizer(fused, config=config, index=index)
        localizers[f"{variant}-covis"] = Localizer(fused, config=replace(config, covisibility=covis), index=index,
                                                   visibility=visibility)
    return localizers, visibility.nbytes


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="city-small", choices=["city-small", "strecha", "strecha-hard"])
    ap.add_argument("--fusion", default="fuse-l0.7-random-0-gunit", help="codebook tag for light and heavy")
    ap.add_argument("--index", default="auto", help="index preset (pipeline.index.INDEX_PRESETS) for light/heavy")
    ap.add_argument("--ratio", type=float, default=None, help="ratio test for light/heavy (default off, the paper's)")
    ap.add_argument("--nprobe", type=int, default=None, help="IVF cells visited (default: the index preset's)")
    ap.add_argument("--nlist", type=int, default=None, help="IVF cells (default: the index's rule, 4 sqrt(points))")
    ap.add_argument("--covisibility", type=int, default=10, help="top images of the *-covis variants (default: 10)")
    ap.add_argument("--hloc-features", default="memory", choices=["memory", "disk"],
                    help="hloc's database features preloaded (default) or read from the feature store per query")
    ap.add_argument("--min-iterations", type=int, default=None,
                    help="RANSAC minimum iterations for every method (default: the benchmark's, PoseLib's 1000)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-queries", type=int, default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    set_threads(args.threads)
    qs = load_queries(args.dataset)
    pose = POSE if args.min_iterations is None else replace(POSE, min_iterations=args.min_iterations)
    queries = qs.queries
    if args.max_queries and args.max_queries < len(queries):  # evenly spaced: every condition
        queries = [queries[i] for i in np.linspace(0, len(queries) - 1, args.max_queries).round().astype(int)]
    localizers, visibility_bytes = build_localizers(args.dataset, args.fusion, args.index, args.ratio,
                                                    args.covisibility, args.nprobe, args.hloc_features,
                                                    pose, args.nlist)
    index = localizers["light"].index
    print(f"{args.dataset}: {len(queries)} queries, light/heavy codebook {args.fusion} "
          f"({localizers['light'].codebook.num_points} points, {index}), *-covis: top {args.covisibility} "
          f"images ({visibility_bytes / 1e6:.2f} MB of point visibility); hloc features in {args.hloc_features}; "
          f"{args.threads} thread(s)")
    print(f"before: {load_average()}", flush=True)
    warm = queries[0]  # untimed: first-call costs (BLAS/OpenMP start-up, allocations)
    for m in METHODS:
        localizers[m].localize_features(qs.store.get(warm.name), qs.globals[warm.name], warm.camera, warm.name)
    times = {m: [] for m in METHODS}
    parts = {m: {"search": [], "pose": []} for m in METHODS}
    localized = {m: 0 for m in METHODS}
    accurate = {m: 0 for m in METHODS}  # within (0.25 m, 2 deg) of the ground truth
    for k, q in enumerate(queries):
        local, g = qs.store.get(q.name), qs.globals[q.name]
        j = k % len(METHODS)
        for m in METHODS[j:] + METHODS[:j]:  # rotating order
            t = time.perf_counter()
            r = localizers[m].localize_features(local, g, q.camera, q.name)
            times[m].append(time.perf_counter() - t)
            localized[m] += r.localized
            if r.localized:
                dt, dr = pose_error(r.cam_from_world, qs.ground_truth[q.name])
                accurate[m] += dt < 0.25 and dr < 2.0
            parts[m]["search"].append(r.timings.get("search", r.timings.get("match", 0.0)))
            parts[m]["pose"].append(r.timings.get("pose", 0.0) + r.timings.get("covisibility", 0.0))
    print(f"after: {load_average()}\n")
    ms = {m: 1000 * np.asarray(times[m]) for m in METHODS}
    print("| method | localized | (0.25 m, 2 deg) | median ms | mean ms | median search/match ms | median PnP ms | "
          "hloc / method (median) | hloc / method (mean) |")
    print("|---|---|---|---|---|---|---|---|---|")
    for m in METHODS:
        print(f"| {m} | {localized[m]}/{len(queries)} | {accurate[m]} | {np.median(ms[m]):.1f} | {ms[m].mean():.1f} | "
              f"{1000 * np.median(parts[m]['search']):.1f} | {1000 * np.median(parts[m]['pose']):.1f} | "
              f"{np.median(ms['hloc']) / np.median(ms[m]):.2f}x | {ms['hloc'].mean() / ms[m].mean():.2f}x |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

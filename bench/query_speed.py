"""Time per query of matching + PnP for FUSELOC's localizer presets and hierarchical
localization, in one run on the same queries (feature extraction excluded, as in the paper).

    .venv/bin/python -m bench.query_speed --dataset small-bench --threads 1
    .venv/bin/python -m bench.query_speed --dataset city-small-s1 --fusion fuse-l0.7-random-0-gunit --threads 1
    .venv/bin/python -m bench.query_speed --dataset city-small --methods light-fast heavy hloc --pose preset

Inputs: `bench/fuseloc_benchmark.py`'s caches under outputs/bench/<dataset> (precomputed query
local features and global descriptors, codebooks, the map). `--methods` are localizer presets
(`pipeline.localize.LOCALIZER_PRESETS`, as shipped: index, covisibility vote, RANSAC,
verification) and `hloc`; the default is the issue's pair, the default fast light preset
`light-fast` against hloc (top-10 retrieval, mutual-NN 2D-2D matching with ratio 0.8, lifting,
PnP), plus `heavy`. The FUSELOC methods use the codebook `--fusion` (default: the default
fusion's: pcaw, unit norm, lambda 0.7); hloc the vanilla codebook's database global descriptors and the map and
database features that codebook records. `--pose`: `preset` (each FUSELOC preset's own
RANSAC, hloc the pipeline's, `LOCALIZER_POSE`) or a `pipeline.pose.POSE_PRESETS` name for every
method. Index and vote flags (`--index`, `--nprobe`, `--nlist`, `--covisibility`) override the
FUSELOC presets when given. What is timed per query (wall clock around
`localize_features`): light = fusion + codebook search + vote + PnP + verification; heavy =
retrieval of the nearest database image(s) + the same; hloc = retrieval + matching to the k
images + lifting to 3D + PnP + verification.

For hloc the database features are preloaded into memory and the per-image 2D->3D lifting
tables are built before timing (steady state of a service; favourable to hloc: otherwise it
would also read ~k feature files per query). Methods run interleaved per query, in a rotating
order, so load changes on the shared machine hit all alike; FAISS, torch and numpy's BLAS get
`--threads` threads. Reported: p50 / p90 / p99 and mean ms per query, the breakdown of the
medians (search/match vs vote + pose), the PnP iterations (median, max), localized counts,
recall at (0.25 m, 2 deg) and (5 m, 10 deg), precision, and hloc's time over each method's
(median and mean).

The issue-17 bar on the benchmark scenes with the current defaults (SIFT, the pcaw fusion),
measured 2026-12-18 on the quiet machine (load average 0.6-1.0, nothing else running), all 440
queries per seed, one thread: `--dataset small-bench` and `--dataset small-bench-s1`, the
default methods, each preset's own RANSAC; recall in queries of 440:

| seed | method | localized | (0.25 m, 2°) | (5 m, 10°) | precision | p50 ms | p90 ms | p99 ms | mean ms | hloc / method (median, mean) |
|---|---|---|---|---|---|---|---|---|---|---|
| 0 | light-fast | 286/440 | 194 | 196 | 68.5 | 15.7 | 26.8 | 48.7 | 16.9 | 5.63x, 4.36x |
| 0 | heavy | 294/440 | 211 | 213 | 72.4 | 65.8 | 91.7 | 101.6 | 65.7 | 1.34x, 1.12x |
| 0 | hloc | 294/440 | 183 | 183 | 62.2 | 88.4 | 114.3 | 126.7 | 73.9 | |
| 1 | light-fast | 298/440 | 240 | 240 | 80.5 | 14.6 | 23.9 | 40.0 | 15.5 | 5.09x, 4.42x |
| 1 | heavy | 304/440 | 251 | 252 | 82.9 | 62.1 | 88.7 | 97.5 | 62.1 | 1.20x, 1.10x |
| 1 | hloc | 304/440 | 217 | 217 | 71.4 | 74.3 | 106.0 | 114.4 | 68.3 | |

The bar is met on both seeds by the mean (4.4x) as by the median (5.1-5.6x), and light-fast
localizes more queries within (0.25 m, 2°) than hloc on both (194 against 183, 240 against
217). Heavy (no vote, nprobe 32, 1,024 1-NN matches, RANSAC to its cap) costs about hloc's time.

The same bar on the city-small caches (the `random-unit` fusion, the default then), measured 2026-12-17 with the SIFT caches, all 96 queries per seed, one
thread, on the shared machine under other engineers' work (load average 18-28: hloc's torch
matching is slowed by load more than FUSELOC's numpy/FAISS work, see below, so the ratios are
indicative). Before: `--methods light-fast hloc --pose strict` (every method at the RANSAC the
presets had, 8 px, uniform, at most 10^5 iterations); after: `--methods light-fast heavy hloc`
(the presets as shipped: PROSAC, at most 10^4 iterations; hloc the same cap, uniform):

| seed | run | method | localized | (0.25 m, 2°) | (5 m, 10°) | precision | p50 ms | p90 ms | p99 ms | mean ms | hloc / method (median, mean) |
|---|---|---|---|---|---|---|---|---|---|---|---|
| 0 | before (load 25-28) | light-fast | 34/96 | 26 | 26 | 76.5 | 250.7 | 667.6 | 2653.3 | 376.7 | 5.82x, 3.77x |
| 0 | before | hloc | 42/96 | 29 | 29 | 69.0 | 1459.1 | 2832.2 | 3355.8 | 1421.7 | |
| 0 | after (load 18-24) | light-fast | 34/96 | 26 | 26 | 76.5 | 149.1 | 254.8 | 312.5 | 145.9 | 4.97x, 5.39x |
| 0 | after | heavy | 40/96 | 35 | 35 | 87.5 | 746.0 | 1118.3 | 2555.0 | 712.1 | 0.99x, 1.10x |
| 0 | after | hloc | 42/96 | 29 | 29 | 69.0 | 740.5 | 1586.9 | 2452.1 | 786.6 | |
| 1 | before (load 25-28) | light-fast | 38/96 | 26 | 26 | 68.4 | 236.7 | 689.4 | 1716.6 | 321.1 | 5.93x, 4.46x |
| 1 | before | hloc | 42/96 | 28 | 28 | 66.7 | 1404.6 | 2843.5 | 3359.1 | 1433.2 | |
| 1 | after (load 22-27) | light-fast | 38/96 | 26 | 26 | 68.4 | 128.7 | 336.6 | 656.0 | 158.9 | 5.56x, 5.53x |
| 1 | after | heavy | 44/96 | 35 | 35 | 79.5 | 754.1 | 1403.2 | 2886.4 | 815.4 | 0.95x, 1.08x |
| 1 | after | hloc | 42/96 | 28 | 28 | 66.7 | 715.8 | 2132.6 | 2887.8 | 878.3 | |

Recall is unchanged for light-fast and hloc on both seeds. Before, light-fast's mean was pulled
up by its tail (p99 7-11x its median: RANSAC running to the min_inliers bound, ~3 x 10^4
iterations on ~200 voted matches, on the queries that cannot be localized); after, the tail
is cut (p99 2-5x the median) and the mean ratio is 5.4-5.5x, above the bar on both seeds,
with the median ratio near where it was. heavy (no vote, nprobe 32, 1,024 1-NN matches) is
about hloc's cost. The figures are from this loaded machine: on the quiet one (2026-12-14
rows below) the same preset ran 9.9 ms against hloc's 41.3 ms.

Older measurements (before the presets were timed as shipped; `--index`/`--nprobe` variants of
light and heavy at the benchmark's RANSAC, 8 px and at most 10^4 iterations):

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

from bench.common import load_average, set_threads
from bench.index_localization import CODEBOOK, cache_dir, load_queries
from fuseloc.core.geometry import pose_error
from fuseloc.pipeline.evaluation import PRECISION_THRESHOLD

DEFAULT_METHODS = ("light-fast", "heavy", "hloc")
FINE = (0.25, 2.0)


class InMemoryStore:
    """A FeatureStore's features held in memory: `.get(name) -> LocalFeatures`."""

    def __init__(self, store, names):
        self._features = {n: store.get(n) for n in names}

    def get(self, name):
        return self._features[name]


def build_localizers(dataset: str, methods, fusion_tag: str, pose_name: str = "preset", index: str | None = None,
                     nprobe: int | None = None, nlist: int | None = None, covisibility: int | None = None,
                     hloc_features: str = "memory", min_iterations: int | None = None):
    """{method: localizer} over the benchmark caches of `dataset` (see the module docstring)."""
    from fuseloc.jobs.localize_set import _localizer
    from fuseloc.pipeline.covisibility import CovisibilityFilterConfig, PointVisibility
    from fuseloc.pipeline.hloc_baseline import HierarchicalConfig
    from fuseloc.pipeline.index import INDEX_PRESETS, build_index
    from fuseloc.pipeline.localize import LOCALIZER_POSE, Localizer, localizer_preset
    from fuseloc.pipeline.matchers import MatcherConfig
    from fuseloc.pipeline.pose import POSE_PRESETS
    from fuseloc.storage.codebook_file import load_codebook
    from fuseloc.storage.feature_store import FeatureStore

    def pose_of(preset_pose):
        pose = preset_pose if pose_name == "preset" else POSE_PRESETS[pose_name]
        return pose if min_iterations is None else replace(pose, min_iterations=min_iterations)

    fused = load_codebook(cache_dir(dataset) / CODEBOOK.format(tag=fusion_tag))
    localizers, indexes, visibility = {}, {}, None
    for m in methods:
        if m == "hloc":
            vanilla = load_codebook(cache_dir(dataset) / CODEBOOK.format(tag="fuse-l1-random-0"))
            meta = vanilla.meta["local_features"]
            hloc = _localizer(vanilla, "hloc", None, HierarchicalConfig(num_retrieved=10, pose=pose_of(LOCALIZER_POSE)),
                              MatcherConfig(), meta["model"], meta["store"])
            if hloc_features == "memory":
                hloc.feature_store = InMemoryStore(FeatureStore(meta["store"]), hloc.db_names)
            for image_id in hloc.image_ids:
                hloc.lift(image_id)
            localizers[m] = hloc
            continue
        config = localizer_preset(m)
        index_config = INDEX_PRESETS[index] if index is not None else config.index
        index_config = replace(index_config, **{k: v for k, v in (("nprobe", nprobe), ("nlist", nlist)) if v is not None})
        changes = {"index": index_config, "pose": pose_of(config.pose)}
        if covisibility is not None:
            changes["covisibility"] = CovisibilityFilterConfig(top_images=covisibility) if covisibility else None
        config = config.replace(**changes)
        if index_config not in indexes:  # one index per setting, shared by the presets
            indexes[index_config] = build_index(fused.descriptors, index_config)
        if config.covisibility is not None and visibility is None:
            visibility = PointVisibility.from_codebook(fused)
        localizers[m] = Localizer(fused, config=config, index=indexes[index_config],
                                  visibility=visibility if config.covisibility is not None else None)
    return localizers


def percentiles(ms: np.ndarray) -> tuple[float, float, float]:
    return tuple(float(np.percentile(ms, q)) for q in (50, 90, 99))


def main(argv=None) -> int:
    from fuseloc.pipeline.fusion import DEFAULT_FUSION

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--dataset", default="small-bench",
                    choices=["small-bench", "small-bench-s1", "city-small", "city-small-s1", "strecha", "strecha-hard"])
    ap.add_argument("--methods", nargs="+", default=list(DEFAULT_METHODS),
                    help="localizer presets and/or hloc (default: light-fast heavy hloc)")
    ap.add_argument("--fusion", default=DEFAULT_FUSION.tag, help="codebook tag of the FUSELOC methods")
    ap.add_argument("--pose", default="preset",
                    help="RANSAC-PnP of every method: preset (each one's own) or a POSE_PRESETS name")
    ap.add_argument("--index", default=None, help="index preset for the FUSELOC methods (default: each preset's)")
    ap.add_argument("--nprobe", type=int, default=None, help="IVF cells visited (default: each preset's)")
    ap.add_argument("--nlist", type=int, default=None, help="IVF cells (default: the index's rule, 4 sqrt(points))")
    ap.add_argument("--covisibility", type=int, default=None, help="vote's top images (0: off; default: each preset's)")
    ap.add_argument("--hloc-features", default="memory", choices=["memory", "disk"],
                    help="hloc's database features preloaded (default) or read from the feature store per query")
    ap.add_argument("--min-iterations", type=int, default=None, help="RANSAC minimum iterations for every method")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-queries", type=int, default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.WARNING)
    set_threads(args.threads)
    methods = list(args.methods)
    qs = load_queries(args.dataset)
    queries = qs.queries
    if args.max_queries and args.max_queries < len(queries):  # evenly spaced: every condition
        queries = [queries[i] for i in np.linspace(0, len(queries) - 1, args.max_queries).round().astype(int)]
    localizers = build_localizers(args.dataset, methods, args.fusion, args.pose, args.index, args.nprobe, args.nlist,
                                  args.covisibility, args.hloc_features, args.min_iterations)
    print(f"{args.dataset}: {len(queries)} queries, FUSELOC codebook {args.fusion}; pose {args.pose}; hloc features "
          f"in {args.hloc_features}; {args.threads} thread(s)")
    for m in methods:
        c = localizers[m].config
        print(f"  {m}: " + (f"index {localizers[m].index}, covisibility {c.covisibility}, " if m != "hloc" else "")
              + f"pose {c.pose}")
    print(f"before: {load_average()}", flush=True)
    warm = queries[0]  # untimed: first-call costs (BLAS/OpenMP start-up, allocations)
    for m in methods:
        localizers[m].localize_features(qs.store.get(warm.name), qs.globals[warm.name], warm.camera, warm.name)
    times = {m: [] for m in methods}
    parts = {m: {"search": [], "pose": [], "iterations": []} for m in methods}
    counts = {m: {"localized": 0, "fine": 0, "coarse": 0} for m in methods}
    for k, q in enumerate(queries):
        local, g = qs.store.get(q.name), qs.globals[q.name]
        j = k % len(methods)
        for m in methods[j:] + methods[:j]:  # rotating order
            t = time.perf_counter()
            r = localizers[m].localize_features(local, g, q.camera, q.name)
            times[m].append(time.perf_counter() - t)
            counts[m]["localized"] += r.localized
            if r.localized:
                dt, dr = pose_error(r.cam_from_world, qs.ground_truth[q.name])
                counts[m]["fine"] += dt <= FINE[0] and dr <= FINE[1]
                counts[m]["coarse"] += dt <= PRECISION_THRESHOLD[0] and dr <= PRECISION_THRESHOLD[1]
            parts[m]["search"].append(r.timings.get("search", r.timings.get("match", 0.0)))
            parts[m]["pose"].append(r.timings.get("pose", 0.0) + r.timings.get("covisibility", 0.0))
            parts[m]["iterations"].append(r.info.get("pose", {}).get("iterations", 0))
    print(f"after: {load_average()}\n")
    ms = {m: 1000 * np.asarray(times[m]) for m in methods}
    ref = ms.get("hloc")
    print("| method | localized | (0.25 m, 2 deg) | (5 m, 10 deg) | precision | p50 ms | p90 ms | p99 ms | mean ms | "
          "median search/match ms | median vote + PnP ms | PnP iterations (median, max) | hloc / method (median) | "
          "hloc / method (mean) |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|---|---|")
    for m in methods:
        c, n = counts[m], len(queries)
        p50, p90, p99 = percentiles(ms[m])
        it = np.asarray(parts[m]["iterations"])
        ratios = (f"{np.median(ref) / p50:.2f}x | {ref.mean() / ms[m].mean():.2f}x" if ref is not None else "- | -")
        print(f"| {m} | {c['localized']}/{n} | {c['fine']} | {c['coarse']} | "
              f"{100 * c['coarse'] / max(c['localized'], 1):.1f} | {p50:.1f} | {p90:.1f} | {p99:.1f} | "
              f"{ms[m].mean():.1f} | {1000 * np.median(parts[m]['search']):.1f} | "
              f"{1000 * np.median(parts[m]['pose']):.1f} | {int(np.median(it))}, {int(it.max())} | {ratios} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())

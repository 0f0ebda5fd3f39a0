"""Heavy over several retrieved candidates: what k database images buy against their time.

    .venv/bin/python -m bench.heavy_candidates --datasets city-small city-small-s1 --threads 1

Inputs: `bench/fuseloc_benchmark.py`'s caches under outputs/bench/<dataset>, read only (the
map's codebook with the fusion preset `--fusion`, the shipped default unless told, the tables
below name theirs; the queries' precomputed SIFT features and VLAD descriptors; the ground
truth). Every
configuration is the `--localizer` preset (default `heavy`, as shipped: its index and
verification; RANSAC-PnP `--pose`: `benchmark`, the setup of every table in docs/benchmark.md,
8 px and at most 10^4 iterations, or `preset`, the preset's own) with `candidates` = k and `candidate_mode` best (one RANSAC-PnP per candidate,
the best verified pose wins) or merged (one RANSAC-PnP over the union of the candidates'
matches); k = 1 is the paper's heavy. The configurations share one index and run interleaved
per query, in a rotating order, so load changes on the shared machine hit them alike.

Reported per configuration: recall at (0.25 m, 2 deg) and (5 m, 10 deg), precision (share of
returned poses within (5 m, 10 deg)), the same recall without verification (the RANSAC pose of
every query), per query condition, and the time per query (matching + PnP: retrieval, fusion,
search, vote, PnP, verification; extraction excluded) as mean / p50 / p90 and the ratio of the
mean to k = 1's. Records go to `--out`/<dataset>/<config>.parquet, the summary beside them
(<config>.json).

Measured 2026-12-18 on the benchmark scenes with the shipped default fusion (pcaw), the presets
as shipped: `--datasets small-bench --pose preset --modes best --out outputs/topk-pcaw/prosac`
and the same for small-bench-s1, one thread each, side by side, quiet machine (load 1-2), all
440 queries per seed (k1 equals the benchmark's fuseloc-heavy row, docs/benchmark.md):

| seed | config | localized | (0.25 m, 2°) | (5 m, 10°) | precision | unverified (0.25 m, 2°) / (5 m, 10°) | mean ms | p50 ms | p90 ms | mean / k1 |
|---|---|---|---|---|---|---|---|---|---|---|
| 0 | k1 | 294/440 | 48.0 | 48.4 | 72.4 | 49.3 / 50.0 | 83 | 84 | 126 | 1.00x |
| 0 | k2-best | 299/440 | 45.9 | 46.1 | 67.9 | 47.0 / 47.5 | 165 | 165 | 248 | 1.98x |
| 0 | k3-best | 300/440 | 45.7 | 45.7 | 67.0 | 46.8 / 46.8 | 249 | 251 | 374 | 3.00x |
| 0 | k5-best | 306/440 | 45.2 | 45.2 | 65.0 | 45.9 / 45.9 | 419 | 431 | 604 | 5.03x |
| 1 | k1 | 304/440 | 57.0 | 57.3 | 82.9 | 58.2 / 58.9 | 78 | 75 | 126 | 1.00x |
| 1 | k2-best | 308/440 | 56.4 | 56.8 | 81.2 | 57.7 / 58.6 | 157 | 152 | 243 | 2.01x |
| 1 | k3-best | 310/440 | 56.1 | 56.1 | 79.7 | 57.3 / 57.7 | 241 | 237 | 362 | 3.07x |
| 1 | k5-best | 311/440 | 55.5 | 55.5 | 78.5 | 56.4 / 56.8 | 406 | 396 | 608 | 5.17x |

Every k > 1 loses recall on both seeds (-0.6 to -2.8 points) and precision (-1.7 to -7.4),
at k times the time: the later candidates add poses, mostly wrong ones, as on city-small
below. With the benchmark's uniform RANSAC (`--pose benchmark`, `--out outputs/topk-pcaw`,
merged mode too) k1 is 46.8 / 53.4, k2-k5 best 45.2-45.7 / 53.0-53.4, merged 30.7-38.6 /
35.7-48.0. k = 1 stays.

Measured 2026-12-17 with `--fusion random-unit` (the default then), the presets as shipped: `--datasets city-small --pose preset --modes best
--out outputs/topk/prosac` and the same for city-small-s1 (one process each, `--threads 1`, at
the same time; RANSAC-PnP `LOCALIZER_POSE`: PROSAC, at most 10^4 iterations), all 96 queries
per seed, shared machine at load average 18-27 (times: ratios within a seed):

| seed | config | localized | (0.25 m, 2°) | (5 m, 10°) | precision | unverified (0.25 m, 2°) / (5 m, 10°) | mean ms | p50 ms | p90 ms | mean / k1 |
|---|---|---|---|---|---|---|---|---|---|---|
| 0 | k1 | 40/96 | 36.5 | 36.5 | 87.5 | 36.5 / 38.5 | 694 | 586 | 1537 | 1.00x |
| 0 | k2-best | 40/96 | 35.4 | 35.4 | 85.0 | 36.5 / 38.5 | 1360 | 967 | 2659 | 1.96x |
| 0 | k3-best | 44/96 | 37.5 | 37.5 | 81.8 | 37.5 / 38.5 | 2094 | 1590 | 4701 | 3.02x |
| 0 | k5-best | 44/96 | 37.5 | 37.5 | 81.8 | 37.5 / 39.6 | 3579 | 2922 | 7286 | 5.16x |
| 1 | k1 | 44/96 | 36.5 | 36.5 | 79.5 | 38.5 / 40.6 | 675 | 554 | 1360 | 1.00x |
| 1 | k2-best | 46/96 | 35.4 | 35.4 | 73.9 | 36.5 / 37.5 | 1370 | 1135 | 2887 | 2.03x |
| 1 | k3-best | 46/96 | 34.4 | 34.4 | 71.7 | 35.4 / 37.5 | 2033 | 1820 | 3993 | 3.01x |
| 1 | k5-best | 47/96 | 34.4 | 34.4 | 70.2 | 35.4 / 36.5 | 3533 | 3021 | 7384 | 5.24x |

Per condition, (0.25 m, 2°) / (5 m, 10°) / precision, % (night: 0 for every row, no pose):

| seed | config | blur | day | underexposed |
|---|---|---|---|---|
| 0 | k1 | 54 / 54 / 93 | 54 / 54 / 87 | 38 / 38 / 82 |
| 0 | k2-best | 50 / 50 / 86 | 58 / 58 / 93 | 33 / 33 / 73 |
| 0 | k3-best | 50 / 50 / 86 | 58 / 58 / 88 | 42 / 42 / 71 |
| 0 | k5-best | 50 / 50 / 86 | 58 / 58 / 88 | 42 / 42 / 71 |
| 1 | k1 | 50 / 50 / 80 | 54 / 54 / 81 | 42 / 42 / 77 |
| 1 | k2-best | 46 / 46 / 73 | 50 / 50 / 75 | 46 / 46 / 73 |
| 1 | k3-best | 46 / 46 / 73 | 50 / 50 / 75 | 42 / 42 / 67 |
| 1 | k5-best | 46 / 46 / 69 | 50 / 50 / 75 | 42 / 42 / 67 |

What k buys: nothing both seeds agree on. Averaged over the seeds, (0.25 m, 2°) is 36.5 at
k = 1, 35.4 at k = 2, 35.9 at k = 3 and 5 (seed 0 +1.0 point, seed 1 -2.1), while precision
falls 6-9 points and the time grows with k (2x, 3x, 5x). The candidates beyond the first add
poses that pass verification, mostly wrong ones (seed 0 at k = 3: 4 more localized, 1 more
right; seed 1: 2 more localized, 2 fewer right, a later candidate's facade twin out-scoring
the first one's right pose: twins have right-looking coverage and reprojection,
docs/verification.md). Merged (one RANSAC over every candidate's
matches, measured at the benchmark's RANSAC below) is worse at every k > 1: the wrong places'
matches dilute the inliers (seed 1 at k = 5: 19.8 against 34.4). So no preset takes k > 1,
and the default heavy stays the paper's k = 1; `--candidates` is there to try it on maps where
retrieval's top 1 is more often wrong than here (night: 0 at every k; with SIFT the local
features fail there even with oracle retrieval, docs/benchmark.md).

The earlier run, `--datasets city-small` and `--datasets city-small-s1` (one process each,
`--threads 1`, at the same time), all 96 queries per seed, `--pose benchmark` (uniform
sampling, at most 10^4 iterations), heavy's index as shipped (IVF fp16, nprobe 32), default
verification; shared machine at load average 15-27, so times are ratios within a seed:

| seed | config | localized | (0.25 m, 2°) | (5 m, 10°) | precision | unverified (0.25 m, 2°) / (5 m, 10°) | mean ms | p50 ms | p90 ms | mean / k1 |
|---|---|---|---|---|---|---|---|---|---|---|
| 0 | k1 | 37/96 | 32.3 | 33.3 | 86.5 | 32.3 / 36.5 | 822 | 758 | 1437 | 1.00x |
| 0 | k2-best | 38/96 | 31.2 | 32.3 | 81.6 | 31.2 / 35.4 | 1619 | 1507 | 2862 | 1.97x |
| 0 | k3-best | 42/96 | 34.4 | 35.4 | 81.0 | 34.4 / 36.5 | 2561 | 2325 | 5064 | 3.12x |
| 0 | k5-best | 42/96 | 35.4 | 36.5 | 83.3 | 35.4 / 37.5 | 4143 | 3964 | 8001 | 5.04x |
| 0 | k2-merged | 37/96 | 30.2 | 31.2 | 81.1 | 30.2 / 32.3 | 1510 | 1413 | 2971 | 1.84x |
| 0 | k3-merged | 37/96 | 28.1 | 29.2 | 75.7 | 28.1 / 31.2 | 2225 | 2137 | 4452 | 2.71x |
| 0 | k5-merged | 34/96 | 22.9 | 25.0 | 70.6 | 22.9 / 26.0 | 3332 | 3280 | 6617 | 4.05x |
| 1 | k1 | 42/96 | 34.4 | 34.4 | 78.6 | 35.4 / 36.5 | 776 | 665 | 1273 | 1.00x |
| 1 | k2-best | 44/96 | 33.3 | 33.3 | 72.7 | 33.3 / 34.4 | 1512 | 1425 | 2718 | 1.95x |
| 1 | k3-best | 45/96 | 33.3 | 33.3 | 71.1 | 33.3 / 34.4 | 2370 | 2102 | 4376 | 3.05x |
| 1 | k5-best | 45/96 | 33.3 | 33.3 | 71.1 | 33.3 / 34.4 | 3847 | 3688 | 6624 | 4.96x |
| 1 | k2-merged | 44/96 | 33.3 | 33.3 | 72.7 | 33.3 / 33.3 | 1495 | 1422 | 2499 | 1.93x |
| 1 | k3-merged | 39/96 | 27.1 | 27.1 | 66.7 | 27.1 / 28.1 | 2088 | 1988 | 3621 | 2.69x |
| 1 | k5-merged | 32/96 | 19.8 | 19.8 | 59.4 | 19.8 / 21.9 | 3259 | 3172 | 5991 | 4.20x |

Per condition, (0.25 m, 2°) / (5 m, 10°) / precision, % (night: 0 for every row, no pose):

| seed | config | blur | day | underexposed |
|---|---|---|---|---|
| 0 | k1 | 50 / 54 / 93 | 50 / 50 / 92 | 29 / 29 / 70 |
| 0 | k2-best | 46 / 50 / 86 | 50 / 50 / 92 | 29 / 29 / 64 |
| 0 | k3-best | 50 / 54 / 93 | 54 / 54 / 87 | 33 / 33 / 62 |
| 0 | k5-best | 50 / 54 / 93 | 54 / 54 / 87 | 38 / 38 / 69 |
| 0 | k2-merged | 42 / 46 / 92 | 46 / 46 / 79 | 33 / 33 / 73 |
| 0 | k3-merged | 42 / 42 / 83 | 38 / 38 / 64 | 33 / 38 / 82 |
| 0 | k5-merged | 29 / 33 / 80 | 33 / 33 / 57 | 29 / 33 / 80 |
| 1 | k1 | 50 / 50 / 80 | 50 / 50 / 80 | 38 / 38 / 75 |
| 1 | k2-best | 46 / 46 / 73 | 46 / 46 / 73 | 42 / 42 / 71 |
| 1 | k3-best | 46 / 46 / 73 | 50 / 50 / 75 | 38 / 38 / 64 |
| 1 | k5-best | 46 / 46 / 73 | 50 / 50 / 75 | 38 / 38 / 64 |
| 1 | k2-merged | 42 / 42 / 67 | 54 / 54 / 81 | 38 / 38 / 69 |
| 1 | k3-merged | 33 / 33 / 62 | 50 / 50 / 75 | 25 / 25 / 60 |
| 1 | k5-merged | 25 / 25 / 50 | 38 / 38 / 69 | 17 / 17 / 57 |
"""
from __future__ import annotations

import argparse
import json
import logging
import sys
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, load_average, markdown_table, set_threads
from bench.fuseloc_benchmark import condition_of
from bench.index_localization import CODEBOOK, cache_dir, load_queries

logger = logging.getLogger("heavy_candidates")

FINE, COARSE = (0.25, 2.0), (5.0, 10.0)
DEFAULT_KS = (1, 2, 3, 5)


def configurations(ks, modes) -> list[tuple[str, int, str]]:
    """(label, k, mode): k = 1 once (both modes are the same there), then each k > 1 per mode."""
    out = [("k1", 1, "best")] if 1 in ks else []
    out += [(f"k{k}-{m}", k, m) for m in modes for k in ks if k > 1]
    return out


def within(t: np.ndarray, r: np.ndarray, th) -> np.ndarray:
    return (t <= th[0]) & (r <= th[1])


def summarize(names, results, ground_truth, seconds) -> dict:
    """Recall (verified and not), precision, per condition and time of one configuration."""
    from fuseloc.core.geometry import pose_error
    from fuseloc.pipeline.evaluation import scored_pose

    err = {"verified": [], "unverified": []}
    for r in results:
        gt = ground_truth[r.name]
        for key, pose in (("verified", r.cam_from_world), ("unverified", scored_pose(r))):
            err[key].append(pose_error(pose, gt) if pose is not None else (np.inf, np.inf))
    t, rot = (np.array(x) for x in zip(*err["verified"]))
    tu, ru = (np.array(x) for x in zip(*err["unverified"]))
    localized = np.isfinite(t)
    conds = np.array([condition_of(n) for n in names])
    ms = 1000 * np.asarray(seconds)
    out = {
        "queries": len(names),
        "localized": int(localized.sum()),
        "fine": 100 * float(within(t, rot, FINE).mean()),
        "coarse": 100 * float(within(t, rot, COARSE).mean()),
        "precision": 100 * float(within(t, rot, COARSE)[localized].mean()) if localized.any() else float("nan"),
        "fine_unverified": 100 * float(within(tu, ru, FINE).mean()),
        "coarse_unverified": 100 * float(within(tu, ru, COARSE).mean()),
        "mean_ms": float(ms.mean()), "p50_ms": float(np.percentile(ms, 50)), "p90_ms": float(np.percentile(ms, 90)),
        "p99_ms": float(np.percentile(ms, 99)),
        "conditions": {},
    }
    for c in sorted(set(conds)):
        m = conds == c
        loc = localized[m]
        out["conditions"][c] = {
            "fine": 100 * float(within(t[m], rot[m], FINE).mean()),
            "coarse": 100 * float(within(t[m], rot[m], COARSE).mean()),
            "precision": 100 * float(within(t[m], rot[m], COARSE)[loc].mean()) if loc.any() else float("nan"),
        }
    winners = [r.info.get("winner") for r in results if r.info.get("winner") is not None]
    if winners:
        retrieved = [r.info.get("retrieved") for r in results if r.info.get("winner") is not None]
        out["winner_not_top1"] = int(sum(w != t1 for w, t1 in zip(winners, retrieved)))
    return out


def run_dataset(dataset: str, base: str, ks, modes, out: Path, max_queries: int | None,
                pose: str = "benchmark", fusion_preset: str = "default") -> dict[str, dict]:
    from fuseloc.pipeline.fusion import FUSION_PRESETS
    from fuseloc.pipeline.index import build_index
    from fuseloc.pipeline.localize import Localizer, localizer_preset
    from fuseloc.storage.codebook_file import load_codebook
    from fuseloc.storage.records import write_records

    fusion = FUSION_PRESETS[fusion_preset]

    qs = load_queries(dataset)
    queries = qs.queries
    if max_queries and max_queries < len(queries):  # evenly spaced: every condition
        queries = [queries[i] for i in np.linspace(0, len(queries) - 1, max_queries).round().astype(int)]
    codebook = load_codebook(cache_dir(dataset) / CODEBOOK.format(tag=fusion.tag))
    configs = configurations(ks, modes)
    preset = localizer_preset(base)
    if pose == "benchmark":
        from bench.fuseloc_benchmark import POSE

        preset = preset.replace(pose=POSE)
    index = build_index(codebook.descriptors, preset.index)
    localizers = {label: Localizer(codebook, preset.replace(candidates=k, candidate_mode=mode), index=index)
                  for label, k, mode in configs}
    logger.info("%s: %d queries, codebook %s (%d points, %s), preset %s, %s; %s", dataset, len(queries),
                fusion.tag, codebook.num_points, index, base, preset.pose, load_average())
    warm = queries[0]  # untimed: first-call costs
    for loc in localizers.values():
        loc.localize_features(qs.store.get(warm.name), qs.globals[warm.name], warm.camera, warm.name)
    results = {label: [] for label, *_ in configs}
    seconds = {label: [] for label, *_ in configs}
    labels = [label for label, *_ in configs]
    for i, q in enumerate(queries):
        local, g = qs.store.get(q.name), qs.globals[q.name]
        j = i % len(labels)
        for label in labels[j:] + labels[:j]:  # rotating order
            t = time.perf_counter()
            r = localizers[label].localize_features(local, g, q.camera, q.name)
            seconds[label].append(time.perf_counter() - t)
            results[label].append(r)
        if (i + 1) % 12 == 0:
            logger.info("%s: %d/%d queries; %s", dataset, i + 1, len(queries), load_average())
    names = [q.name for q in queries]
    folder = out / dataset
    folder.mkdir(parents=True, exist_ok=True)
    summary = {}
    for label in labels:
        summary[label] = summarize(names, results[label], qs.ground_truth, seconds[label])
        write_records(results[label], folder / f"{label}.parquet")
        (folder / f"{label}.json").write_text(json.dumps({"summary": summary[label], "seconds": seconds[label]}))
    return summary


def format_tables(dataset: str, summary: dict[str, dict]) -> str:
    base = summary.get("k1", next(iter(summary.values())))["mean_ms"]
    head = ["config", "localized", "(0.25 m, 2°)", "(5 m, 10°)", "precision", "unverified (0.25 m, 2°) / (5 m, 10°)",
            "mean ms", "p50 ms", "p90 ms", "mean / k1"]
    rows = [[label, f"{s['localized']}/{s['queries']}", f"{s['fine']:.1f}", f"{s['coarse']:.1f}",
             f"{s['precision']:.1f}", f"{s['fine_unverified']:.1f} / {s['coarse_unverified']:.1f}",
             f"{s['mean_ms']:.0f}", f"{s['p50_ms']:.0f}", f"{s['p90_ms']:.0f}", f"{s['mean_ms'] / base:.2f}x"]
            for label, s in summary.items()]
    conds = list(next(iter(summary.values()))["conditions"])
    crows = [[label, *[f"{s['conditions'][c]['fine']:.0f} / {s['conditions'][c]['coarse']:.0f} / "
                       f"{s['conditions'][c]['precision']:.0f}" for c in conds]] for label, s in summary.items()]
    return (f"### {dataset}\n\n" + markdown_table(head, rows) + "\n\nPer condition, (0.25 m, 2°) / (5 m, 10°) / "
            "precision, %:\n\n" + markdown_table(["config", *conds], crows) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--datasets", nargs="+", default=["city-small", "city-small-s1"])
    ap.add_argument("--localizer", default="heavy", help="the localizer preset the candidates are added to")
    ap.add_argument("--ks", type=int, nargs="+", default=list(DEFAULT_KS))
    ap.add_argument("--modes", nargs="+", default=["best", "merged"], choices=["best", "merged"])
    ap.add_argument("--out", type=Path, default=ROOT / "outputs" / "topk")
    ap.add_argument("--pose", default="benchmark", choices=["benchmark", "preset"],
                    help="RANSAC-PnP: the benchmark's (8 px, at most 10^4 iterations) or the preset's own")
    ap.add_argument("--fusion", default="default",
                    help="fusion preset of the codebook (the tables above: random-unit, the default then)")
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--max-queries", type=int, default=None)
    args = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", datefmt="%H:%M:%S")
    logging.getLogger("fuseloc").setLevel(logging.WARNING)
    set_threads(args.threads)
    print(f"{args.threads} thread(s); before: {load_average()}", flush=True)
    for dataset in args.datasets:
        summary = run_dataset(dataset, args.localizer, args.ks, args.modes, args.out, args.max_queries,
                              args.pose, args.fusion)
        print(f"after {dataset}: {load_average()}\n\n" + format_tables(dataset, summary), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())

"""Throughput of the batch localization job (jobs.batch_localize) from precomputed descriptors,
for comparison with the service's load test (bench/load_test.py; the issue's bar: batch
throughput >= 80% of the service's best localizations/s).

    .venv/bin/python -m bench.batch_throughput                        # scene picked as below
    .venv/bin/python -m bench.batch_throughput --batch-sizes 8 32 --match-actors 1 2 --repeat 50
    .venv/bin/python -m bench.batch_throughput --service-rate 21.3     # prints the ratio to the bar

The map and query features are the load test's own (SIFT 1024 at 640 px, VLAD-16, lambda 0.5,
built once into outputs/serve-bench/<scene>/ by the load test's `build_inputs`), so both
benches localize the same queries against the same codebook with the same pose preset. The
scene: `--scene`, else the rendered `small` city when its map is already built there, else
Strecha fountain-P11. The query list is repeated `--repeat` times under new names
(`rep003/<name>`, the feature files linked, not copied) so that the job runs long enough to
reach a steady state; the job reads the features from the store (no extraction).

Per cell it runs the job twice, on `--repeat` / 10 and on `--repeat` copies, and prints the
long run's wall time and queries/s (Ray Data start-up, actors, models and index included) and
the steady-state rate (queries of the long run minus the short one, over their time
difference: the fixed start-up cancels; the number to hold against the service, whose load
test also warms up first). The single-process rate (`Localizer.localize_features` in a loop,
matching + pose only, one FAISS thread, one query per search) is the in-process reference;
`match cap.` is what the matching actors sustain by their own clocks (actors / mean per-query
busy time from the records), a second steady-state estimate that start-up noise cannot touch.
"""
from __future__ import annotations

import argparse
import json
import logging
import os
import sys
import tempfile
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from bench.common import ROOT, SHARED

BAR_FRACTION = 0.8


def replicated_inputs(codebook_path: Path, manifest: Path, out: Path, repeat: int):
    """Manifest (no ground truth), feature store and global descriptors holding the scene's
    queries `repeat` times; feature files are symlinks into the load test's store."""
    from fuseloc.storage.codebook_file import (
        load_codebook,
        read_global_descriptors,
        write_global_descriptors,
    )
    from fuseloc.storage.feature_store import FeatureStore
    from fuseloc.storage.manifest import DatasetManifest, load_manifest, save_manifest
    from fuseloc.storage.queries import QueryEntry, read_query_list, write_query_list

    meta = load_codebook(codebook_path).meta
    work = codebook_path.parent
    store = FeatureStore(work / "features" / meta["local_features"]["tag"])
    qglobal = read_global_descriptors(work / f"global-{meta['global_descriptor']['tag']}-queries.npz")
    m = load_manifest(manifest).resolve()
    queries = read_query_list(m.queries)
    rep_store = FeatureStore(out / "features")
    entries, names, descs = [], [], []
    table = qglobal.as_dict()
    for k in range(repeat):
        for q in queries:
            name = f"rep{k:03d}/{q.name}"
            link = rep_store.path(name)
            if not link.exists():
                link.parent.mkdir(parents=True, exist_ok=True)
                os.symlink(store.path(q.name).resolve(), link)
            entries.append(QueryEntry(name, q.camera))
            names.append(name)
            descs.append(table[q.name])
    globals_path = write_global_descriptors(out / "global-queries.npz", names, np.stack(descs))
    rep = DatasetManifest(name=f"{m.name}-x{repeat}", images=m.images, model=m.model,
                          queries=write_query_list(entries, out / "queries.txt"))
    return save_manifest(rep, out), rep_store.root, globals_path, queries, store, table


def single_process_rate(codebook_path: Path, queries, store, table, localizer_config, repeat: int = 3) -> float:
    """Queries/s of the plain in-process Localizer (matching + pose; index built beforehand)."""
    from fuseloc.pipeline.localize import Localizer
    from fuseloc.storage.codebook_file import load_codebook

    localizer = Localizer(load_codebook(codebook_path), config=localizer_config)
    feats = [(store.get(q.name), table[q.name], q.camera, q.name) for q in queries]
    t = time.perf_counter()
    for _ in range(repeat):
        for f in feats:
            localizer.localize_features(*f)
    return repeat * len(feats) / (time.perf_counter() - t)


def choose_scene(name: str | None, pick_scene) -> tuple[str, Path]:
    """`name` (city-small, city-tiny, strecha-fountain), else the small city when its map is
    already built (outputs/serve-bench/city-small holds a codebook), else Strecha fountain-P11:
    building the small city's map takes many minutes, so a bench run never starts it unasked."""
    strecha = ("strecha-fountain", SHARED / "data" / "strecha" / "fountain-P11")
    if name is None:
        built = any((ROOT / "outputs" / "serve-bench" / "city-small").glob("codebook-*.npz"))
        name = "city-small" if built else strecha[0]
    if name == strecha[0]:
        return strecha
    scene, source = pick_scene()
    if scene != name:
        raise SystemExit(f"scene {name} is not available (outputs/{name} incomplete); the load test would pick {scene}")
    return scene, source


def run_job(manifest, codebook, config, run_dir) -> dict:
    from fuseloc.jobs.batch_localize import localize_batch

    return json.loads(localize_batch(manifest, codebook, config, run_dir, resume=False).read_text())


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--batch-sizes", type=int, nargs="+", default=[8, 32])
    p.add_argument("--match-actors", type=int, nargs="+", default=[1])
    p.add_argument("--repeat", type=int, default=100, help="copies of the query list in the long run (default: 100)")
    p.add_argument("--localizer", default="light", help="localizer preset (default: light)")
    p.add_argument("--scene", default=None, choices=["city-small", "city-tiny", "strecha-fountain"],
                   help="map to measure (default: city-small if its map is built, else strecha-fountain)")
    p.add_argument("--bench-cache", action="store_true",
                   help="the benchmark's caches of the small city (outputs/bench/city-small), as the load test's default")
    p.add_argument("--serve-preset", default=None,
                   help="take pose, index, nprobe and covisibility from this serve preset (e.g. city, the load test's)")
    p.add_argument("--service-rate", type=float, default=None, help="the service's best loc/s from bench/load_test.py")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from bench.load_test import bench_cache, build_inputs, pick_scene
    from fuseloc.jobs.batch_localize import BatchConfig
    from fuseloc.jobs.ray_runtime import init_ray
    from fuseloc.pipeline.localize import localizer_preset, localizer_preset_name
    from fuseloc.storage.records import read_records

    if args.bench_cache:  # the load test's default inputs: the same codebook and queries
        cache = bench_cache("city-small")
        if cache is None:
            raise SystemExit("outputs/bench/city-small: run bench/fuseloc_benchmark.py --datasets city-small first")
        scene, codebook = "city-small-bench", Path(cache["codebook"])
        scene_manifest = codebook.parent / "data" / "dataset.json"
    else:
        scene, source = choose_scene(args.scene, pick_scene)
        work = ROOT / "outputs" / "serve-bench" / scene
        codebook, _ = build_inputs(scene, source, work)
        scene_manifest = work / "data" / "dataset.json" if scene.startswith("strecha") else source  # as build_inputs
    out = ROOT / "outputs" / "batch-bench" / scene
    localizer = localizer_preset(args.localizer)
    if args.serve_preset:  # exactly the service's query-side settings
        from fuseloc.serving.config import serve_preset

        localizer = serve_preset(args.serve_preset).localizer_config(localizer.variant)
        args.localizer = f"{localizer_preset_name(localizer) or 'custom'} (serve preset {args.serve_preset})"
    # One FAISS thread, as in the actors and the service's replicas (OpenMP spinning on shared cores
    # would otherwise make the reference look slow).
    single_config = replace(localizer, index=replace(localizer.index, num_threads=1))

    init_ray(num_cpus=2, temp_dir=tempfile.mkdtemp(prefix="ray-batch-"))
    rows = []
    for match_actors in args.match_actors:
        for batch_size in args.batch_sizes:
            # 2 cores: the feature-reading actor and the matching actors share them
            cpus = 2.0 / (1 + match_actors)
            config = BatchConfig(localizer=localizer, batch_size=batch_size, match_actors=match_actors,
                                 extract_cpus=cpus, match_cpus=cpus)
            runs = {}
            # a short and a long run: their difference cancels the fixed start-up cost
            for repeat in (max(1, args.repeat // 10), args.repeat):
                manifest, features, globals_path, queries, store, table = replicated_inputs(
                    codebook, scene_manifest, out / f"x{repeat}", repeat)
                runs[repeat] = run_job(manifest, codebook, replace(config, features=features, global_descriptors=globals_path,
                                                                    label=f"b{batch_size}-m{match_actors}"),
                                       out / "runs" / f"b{batch_size}-m{match_actors}-x{repeat}")
            short, long_ = runs[min(runs)], runs[max(runs)]
            steady = (long_["computed"] - short["computed"]) / max(long_["seconds"] - short["seconds"], 1e-9)
            # what the matching actors sustain: their busy time per query, from the records
            busy = float(np.mean([r.timings["localize"] for r in read_records(long_["records"])]))
            rows.append({"batch": batch_size, "match_actors": match_actors, "queries": long_["computed"],
                         "localized": long_["localized"], "seconds": long_["seconds"], "rate": long_["queries_per_s"],
                         "short_s": short["seconds"], "steady": steady, "capacity": match_actors / busy})
            print(f"  batch {batch_size} match actors {match_actors}: {long_['queries_per_s']:.1f} q/s overall, "
                  f"{steady:.1f} q/s steady", flush=True)
    single = single_process_rate(codebook, queries, store, table, single_config)

    print(f"\nscene {scene}: {len(queries)} queries x {args.repeat}, codebook {codebook.name}, "
          f"localizer {args.localizer}; single process (matching + pose, 1 thread): {single:.1f} q/s")
    print(f"{'batch':>5} {'m.act':>5} {'queries':>7} {'localized':>9} {'wall s':>7} {'q/s':>6} "
          f"{'short run s':>11} {'steady q/s':>10} {'match cap. q/s':>14}")
    for r in rows:
        print(f"{r['batch']:>5} {r['match_actors']:>5} {r['queries']:>7} {r['localized']:>9} {r['seconds']:>7.1f} "
              f"{r['rate']:>6.1f} {r['short_s']:>11.1f} {r['steady']:>10.1f} {r['capacity']:>14.1f}")
    # the bar is judged on the smaller of the two steady-state estimates (start-up on a loaded
    # machine varies by seconds, which the two-run difference does not always cancel)
    best = max(min(r["steady"], r["capacity"]) for r in rows)
    if args.service_rate:
        ok = best >= BAR_FRACTION * args.service_rate
        print(f"bar (steady batch >= {BAR_FRACTION:.0%} of the service's {args.service_rate:g}/s = "
              f"{BAR_FRACTION * args.service_rate:.1f}/s): {'met' if ok else 'NOT met'} ({best:.1f}/s)")
        return 0 if ok else 1
    return 0


if __name__ == "__main__":
    sys.exit(main())

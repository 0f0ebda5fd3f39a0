"""Load test of the localization service: throughput and p50/p95/p99 latency against the number
of replicas and of concurrent clients, from precomputed query descriptors, over loopback HTTP.

    .venv/bin/python -m bench.load_test                       # city-small from the benchmark's caches
    .venv/bin/python -m bench.load_test --replicas 1 2 --clients 1 4 8 --seconds 8 --requests 300
    .venv/bin/python -m bench.load_test --codebook X.npz --query-features FEATURES/ \
        --query-globals Q.npz --queries queries.txt [--ground-truth queries_gt.txt]

The map: by default the benchmark's caches of the rendered `small` city under
outputs/bench/city-small (bench/fuseloc_benchmark.py: light lambda-0.5 codebook of 25,405
points, SIFT 1024 query features, VLAD-64 query globals, 96 queries), used as they are (no
rebuild); or the four paths above; else (no cache) the first rendered scene of outputs/city-small,
outputs/city-tiny, Strecha fountain-P11, whose codebook and query features are built once into
outputs/serve-bench/<scene>/. With a ground truth (the cache's by default, `--no-score` skips it)
every query is first sent once and scored, so the recall of the settings under test can be set
beside the batch benchmark's. The service settings default to the "city" serve preset
(`serving.config.SERVE_PRESETS`): pose preset "capped" (8 px, RANSAC <= 10^4 iterations, the
benchmark's), IVF index with nprobe 12.

Bounded: every (replicas, clients) cell stops after `--seconds` or `--requests`, whichever
comes first, and the whole run after the grid; Serve binds 127.0.0.1 only. The issue's bar:
>= 15 localizations/s with p99 < 300 ms at 4 concurrent clients on this machine (2 cores).

Measured 2026-12-14 14:46 UTC on the quiet 2-core machine (load average 1.1-2.5), city-small,
8 s or 300 requests per cell, city preset (covisibility vote on, per-request PnP):

    .venv/bin/python -m bench.load_test --replicas 1 2 --clients 1 4 8 --seconds 8 --requests 300

    scored 96 of 96 queries: localized 57, recall 0.25m/2deg 31.2% 0.5m/5deg 31.2% 5m/10deg 34.4%
    replicas clients requests errors   loc/s  p50 ms  p95 ms  p99 ms batch  queue search   pose pose99   http  load
           1       1      142      0    17.7    59.4    79.8    90.0  1.00    5.8   20.9    7.0     30   10.9   1.1
           1       4      217      0    26.7   143.7   205.8   215.3  2.11   25.6   66.0   14.5     63   18.8   1.3
           1       8      213      0    25.8   292.4   414.8   567.1  4.53   47.8  130.7   20.8     98   41.8   1.3
           2       1      136      0    17.0    60.6    86.9    98.7  1.00    5.9   21.4    7.0     28   10.9   1.7
           2       4      274      0    34.1   110.7   180.3   227.1  1.35    7.6   42.1   15.8     73   20.4   1.9
           2       8      300      0    37.5   203.0   317.6   349.7  2.14   23.6   80.6   24.3    115   24.5   2.5
    bar (>= 15/s, p99 < 300 ms at 4 clients): met

A rerun of the 2 x 4 cell: 35.8/s, p99 193 ms. Before the covisibility vote and per-request PnP
(same machine, quiet): 2 x 4 20.8/s, p99 367 ms, in-replica pose p99 ~136 ms: one slow RANSAC
(~10% inliers, 10^4 iterations) held up its whole batch. Without the vote the recall is
30.2 / 30.2 / 32.3 % with 71 localized (the vote drops wrong poses, not right ones). Under load
(7-13 on the shared machine) the old settings gave 13-19/s, p99 411-872 ms.
"""
from __future__ import annotations

import argparse
import logging
import os
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from bench.common import ROOT, SHARED

logger = logging.getLogger("load_test")
BAR_RATE, BAR_P99_MS, BAR_CLIENTS = 15.0, 300.0, 4


SCENES = ("city-small", "city-tiny", "strecha-fountain")


def pick_scene(name: str | None = None) -> tuple[str, Path]:
    """(name, manifest or Strecha scene folder) of the map to test against: `name`, or the
    first of SCENES that is there."""
    if name == "strecha-fountain":
        return name, SHARED / "data" / "strecha" / "fountain-P11"
    for candidate in ((name,) if name else SCENES[:2]):
        manifest = ROOT / "outputs" / candidate / "dataset.json"
        if manifest.is_file() and (ROOT / "outputs" / candidate / "queries.txt").is_file():
            return candidate, manifest
    if name:
        raise SystemExit(f"scene {name}: no rendered dataset under outputs/{name} (render it with `fuseloc scene`)")
    return "strecha-fountain", SHARED / "data" / "strecha" / "fountain-P11"


def build_inputs(scene: str, source: Path, out: Path):
    """Codebook (.npz) and encoded query bodies for `scene`, built once into `out`."""
    from fuseloc.core.features import FeatureConfig
    from fuseloc.jobs.localize_set import (
        PipelineConfig,
        build_codebook_stage,
        extract_global,
        extract_local,
        map_model,
        vlad_for,
    )
    from fuseloc.pipeline.fusion import FusionConfig
    from fuseloc.serving.codec import encode_features
    from fuseloc.storage.codebook_file import read_global_descriptors
    from fuseloc.storage.feature_store import FeatureStore
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.queries import read_query_list
    from fuseloc.storage.strecha import import_strecha

    if scene.startswith("strecha"):
        manifest = out / "data" / "dataset.json"
        if not manifest.is_file():
            manifest = import_strecha(source, out / "data")
    else:
        manifest = source
    m = load_manifest(manifest).check().resolve()
    feature = FeatureConfig("sift", max_keypoints=1024, resize_max=640)
    config = PipelineConfig(feature=feature, global_descriptor=vlad_for(feature, 16), fusion=FusionConfig(lambda_=0.5))
    features = out / "features"
    model = map_model(m, config, out)
    extract_local(m, feature, features, "db")
    db_global = extract_global(m, config.global_descriptor, out, "db", features)
    codebook = build_codebook_stage(model, feature, features, db_global, config.fusion, out)
    store = FeatureStore(extract_local(m, feature, features, "queries"))
    qglobal = read_global_descriptors(extract_global(m, config.global_descriptor, out, "queries", features)).as_dict()
    bodies = [encode_features(store.get(q.name), qglobal[q.name], q.camera, q.name) for q in read_query_list(m.queries)]
    return codebook, bodies


BENCH_CODEBOOK = "codebook-sift-k1024-r1024+vlad64-sift-k1024-r1024+fuse-l0.5-random-0.npz"
BENCH_FEATURES = "features/sift-k1024-r1024"
BENCH_GLOBALS = "global-vlad64-sift-k1024-r1024-queries.npz"


def bench_cache(scene: str) -> dict | None:
    """The benchmark's caches of `scene` under outputs/bench/<scene> (bench/fuseloc_benchmark.py:
    the light l0.5 codebook, query features and query globals, its query list and ground
    truth), or None when they are not all there. Saves rebuilding the map (> 8 min for city-small)."""
    root = ROOT / "outputs" / "bench" / scene
    paths = {"codebook": root / BENCH_CODEBOOK, "query_features": root / BENCH_FEATURES,
             "query_globals": root / BENCH_GLOBALS, "queries": root / "data" / "queries.txt",
             "ground_truth": root / "data" / "queries_gt.txt"}
    return paths if all(p.exists() for p in paths.values()) else None


def cached_inputs(query_features: Path, query_globals: Path, queries: Path):
    """Encoded query bodies from precomputed features: a FeatureStore folder, a global
    descriptor .npz and an hloc query list (name, camera)."""
    from fuseloc.core.errors import FuseLocError
    from fuseloc.serving.codec import encode_features
    from fuseloc.storage.codebook_file import read_global_descriptors
    from fuseloc.storage.feature_store import FeatureStore
    from fuseloc.storage.queries import read_query_list

    store = FeatureStore(query_features)
    qglobal = read_global_descriptors(query_globals).as_dict()
    bodies, names = [], []
    for q in read_query_list(queries):
        if q.name not in qglobal:
            raise FuseLocError(f"{query_globals}: no global descriptor for query {q.name}")
        bodies.append(encode_features(store.get(q.name), qglobal[q.name], q.camera, q.name))
        names.append(q.name)
    return bodies, names


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_cell(url: str, bodies: list[bytes], clients: int, seconds: float, max_requests: int) -> dict:
    """`clients` threads send bodies round-robin until the time or request budget is spent.
    Returns rates, latency percentiles, median per-stage timings and the first response per query."""
    import httpx

    from fuseloc.serving.codec import FEATURES_CONTENT_TYPE

    latencies, batch_sizes, errors, stages, poses = [], [], [], [], {}
    lock, issued = threading.Lock(), [0]
    deadline = time.monotonic() + seconds

    def worker(k: int):
        with httpx.Client(base_url=url, timeout=30) as http:
            while time.monotonic() < deadline:
                with lock:  # one shared round-robin: the first len(bodies) requests send each body once
                    if issued[0] >= max_requests:
                        return
                    i = issued[0]
                    issued[0] += 1
                t = time.perf_counter()
                r = http.post("/localize", content=bodies[i % len(bodies)],
                              headers={"content-type": FEATURES_CONTENT_TYPE})
                dt = time.perf_counter() - t
                with lock:
                    if r.status_code == 200:
                        d = r.json()
                        latencies.append(dt)
                        batch_sizes.append(d["info"].get("batch_size", 1))
                        stages.append({**d["timings"], "client": dt})
                        poses.setdefault(d["name"], d)
                    else:
                        errors.append(f"{r.status_code} {r.text[:200]}")

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = np.array(latencies) * 1000 if latencies else np.array([np.nan])
    # Median ms per stage: queue/search/pose inside the replica, "http" = what the client waited
    # beyond the replica's own total (proxy, routing, HTTP and JSON on both ends).
    stage = {k: float(np.median([t.get(k, 0.0) for t in stages])) * 1000 if stages else float("nan")
             for k in ("queue", "search", "pose", "total", "client")}
    stage["http"] = stage["client"] - stage["total"]
    p99_pose = float(np.percentile([t.get("pose", 0.0) for t in stages], 99)) * 1000 if stages else float("nan")
    if errors:
        logger.warning("%d failed request(s), first: %s", len(errors), errors[0])
    return {"stage": stage, "p99_pose": p99_pose, "error_details": errors, "poses": poses, "load": os.getloadavg()[0],
            "requests": len(latencies), "errors": len(errors), "rate": len(latencies) / wall,
            "p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95)),
            "p99": float(np.percentile(lat, 99)), "batch": float(np.mean(batch_sizes)) if batch_sizes else 0.0}


def score_pass(url: str, bodies: list[bytes], ground_truth: str | Path) -> str:
    """Every query once through the service (2 clients), scored against the ground truth: the
    recall the chosen settings give, to set beside the batch benchmark's."""
    from fuseloc.pipeline.evaluation import evaluate
    from fuseloc.serving.codec import result_from_dict
    from fuseloc.storage.poses import read_poses

    cell = run_cell(url, bodies, 2, 600.0, len(bodies))
    results = [result_from_dict(d) for d in cell["poses"].values()]
    gt = read_poses(ground_truth)
    ev = evaluate({r.name: r.cam_from_world for r in results}, {n: gt[n] for n in gt if n in cell["poses"]})
    recall = " ".join(f"{t:g}m/{r:g}deg {100 * np.mean((ev.translation_errors_m < t) & (ev.rotation_errors_deg < r)):.1f}%"
                      for t, r in ev.thresholds)
    failed = f" ({len(cell['error_details'])} failed: {cell['error_details'][:2]})" if cell["error_details"] else ""
    return f"scored {len(results)} of {len(bodies)} queries{failed}: localized {int(ev.localized.sum())}, recall {recall}"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--replicas", type=int, nargs="+", default=[1, 2])
    p.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--seconds", type=float, default=8.0, help="time budget per cell")
    p.add_argument("--requests", type=int, default=400, help="request budget per cell")
    p.add_argument("--scene", default=None, choices=SCENES, help="map to test against (default: the first present)")
    p.add_argument("--codebook", default=None, help="a .npz codebook (else the benchmark's or one built for the scene)")
    p.add_argument("--query-features", default=None, help="FeatureStore folder with the queries' local features")
    p.add_argument("--query-globals", default=None, help=".npz of the queries' global descriptors")
    p.add_argument("--queries", default=None, help="hloc query list (name, camera) of the queries to send")
    p.add_argument("--ground-truth", default=None, help="query poses: score one pass over all queries first")
    p.add_argument("--no-score", action="store_true", help="skip the scored pass over all queries")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--batch-wait", type=float, default=0.005, help="batch_wait_timeout_s")
    p.add_argument("--localizer", default="light-city",
                   help="localizer preset (pipeline.localize.LOCALIZER_PRESETS; default: light-city, the city serve preset's)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    import ray
    from ray import serve

    from fuseloc.pipeline.localize import localizer_preset
    from fuseloc.serving.app import deploy
    from fuseloc.serving.config import ServeConfig

    localizer = localizer_preset(args.localizer)

    given = [args.codebook, args.query_features, args.query_globals, args.queries]
    cache = bench_cache(args.scene or "city-small") if not any(given) else None
    if cache is None and any(given[1:]) and not all(given):
        raise SystemExit("--codebook, --query-features, --query-globals and --queries go together")
    if cache is not None or all(given):
        # Precomputed inputs (the benchmark's caches by default): no map build.
        # the map's name: the scene's, or that of the store given
        scene = args.scene or ("city-small" if not all(given) else Path(args.codebook).resolve().parent.name)
        cache = cache or {"ground_truth": args.ground_truth}
        codebook = Path(args.codebook or cache["codebook"])
        bodies, _ = cached_inputs(Path(args.query_features or cache["query_features"]),
                                  Path(args.query_globals or cache["query_globals"]),
                                  Path(args.queries or cache["queries"]))
        ground_truth = args.ground_truth or cache["ground_truth"]
    else:
        scene, source = pick_scene(args.scene)
        codebook, bodies = build_inputs(scene, source, ROOT / "outputs" / "serve-bench" / scene)
        codebook = Path(args.codebook) if args.codebook else codebook
        ground_truth = args.ground_truth
    tmp = tempfile.mkdtemp(prefix="ray-load-")
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=tmp, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    port = free_port()
    rows = []
    try:
        for replicas in args.replicas:
            config = ServeConfig(map=str(codebook), port=port, num_replicas=replicas, extract=False,
                                 replica_cpus=2.0 / max(args.replicas), max_batch_size=args.batch_size,
                                 max_ongoing_requests=max(32, args.batch_size), localizer=localizer,
                                 batch_wait_timeout_s=args.batch_wait)
            url = deploy(config)
            run_cell(url, bodies, 1, 1.0, 10)  # warm-up
            if ground_truth and not args.no_score and replicas == args.replicas[0]:
                print("  " + score_pass(url, bodies, ground_truth), flush=True)
            for clients in args.clients:
                row = {"replicas": replicas, "clients": clients,
                       **run_cell(url, bodies, clients, args.seconds, args.requests)}
                rows.append(row)
                print(f"  replicas {replicas} clients {clients}: {row['rate']:.1f}/s p99 {row['p99']:.0f} ms", flush=True)
            serve.delete(config.app_name)
    finally:
        serve.shutdown()
        ray.shutdown()

    print(f"\nscene {scene}: {len(bodies)} queries, codebook {codebook.name}, localizer {args.localizer}, "
          f"batch {args.batch_size} wait {args.batch_wait * 1000:g} ms")
    print("stage columns: median ms in the replica (queue, search, pose), http = client latency - replica total; "
          "load = 1-min load average at the end of the cell")
    print(f"{'replicas':>8} {'clients':>7} {'requests':>8} {'errors':>6} {'loc/s':>7} {'p50 ms':>7} "
          f"{'p95 ms':>7} {'p99 ms':>7} {'batch':>5} {'queue':>6} {'search':>6} {'pose':>6} {'pose99':>6} "
          f"{'http':>6} {'load':>5}")
    for r in rows:
        st = r["stage"]
        print(f"{r['replicas']:>8} {r['clients']:>7} {r['requests']:>8} {r['errors']:>6} {r['rate']:>7.1f} "
              f"{r['p50']:>7.1f} {r['p95']:>7.1f} {r['p99']:>7.1f} {r['batch']:>5.2f} {st['queue']:>6.1f} "
              f"{st['search']:>6.1f} {st['pose']:>6.1f} {r['p99_pose']:>6.0f} {st['http']:>6.1f} {r['load']:>5.1f}")
    bar = [r for r in rows if r["clients"] == BAR_CLIENTS]
    ok = any(r["rate"] >= BAR_RATE and r["p99"] < BAR_P99_MS and r["errors"] == 0 for r in bar)
    print(f"bar (>= {BAR_RATE:g}/s, p99 < {BAR_P99_MS:g} ms at {BAR_CLIENTS} clients): "
          f"{'met' if ok else 'NOT met' if bar else 'not measured'}")
    return 0 if ok or not bar else 1


if __name__ == "__main__":
    sys.exit(main())

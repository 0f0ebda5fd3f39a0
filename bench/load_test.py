"""Load test of the localization service: throughput and p50/p95/p99 latency against the number
of replicas and of concurrent clients, from precomputed query descriptors, over loopback HTTP.

    .venv/bin/python bench/load_test.py                       # scene picked as below
    .venv/bin/python bench/load_test.py --replicas 1 2 --clients 1 2 4 8 --seconds 8 --requests 400

The map: the rendered `small` city under outputs/city-small when it is complete, else the
`tiny` city under outputs/city-tiny, else Strecha fountain-P11; its codebook and query features
are built once with the project's job stages (SIFT, VLAD-16, lambda 0.5) into
outputs/serve-bench/<scene>/ and reused. Or pass `--codebook X.npz --query-dir D` yourself.

Bounded: every (replicas, clients) cell stops after `--seconds` or `--requests`, whichever
comes first, and the whole run after the grid; Serve binds 127.0.0.1 only. The issue's bar:
>= 15 localizations/s with p99 < 300 ms at 4 concurrent clients on this machine (2 cores).

Measured 2026-12-14 on the shared 2-core machine while ~7 people worked on it (load average
11-19, so every stage ran ~5-7x slower than idle), Strecha fountain-P11 map (594 points, 4
queries, 1024 SIFT keypoints each, pose preset default), 6 s or 300 requests per cell:

    .venv/bin/python bench/load_test.py --scene strecha-fountain --replicas 1 2 --clients 1 4 8 --seconds 6

    replicas clients requests errors   loc/s  p50 ms  p95 ms  p99 ms batch
           1       1       75      0    12.5    71.2   123.1   167.2  1.00
           1       4       82      0    13.2   287.6   392.7   642.9  2.71
           1       8       90      0    14.2   426.3  1233.3  1244.6  5.20
           2       1       66      0    10.8    89.6   129.5   150.5  1.00
           2       4       90      0    14.4   238.2   447.7   603.1  1.40
           2       8       88      0    13.6   371.0  1091.8  1602.4  2.39

The bar was not met under that load: the CPU was the limit (server-side FAISS search of 1024 x
594 took 17-50 ms and PoseLib 12-34 ms per query, against ~2 ms and ~5 ms idle). Rerun it on
a quiet machine before quoting it against the bar. city-tiny (SIFT at 320 x 240) is harder:
its queries keep 5-25% inliers, so RANSAC runs 10^4-10^5 iterations (`--pose fast` caps them).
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

logger = logging.getLogger("load_test")
ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FUSELOC_SHARED", ROOT.parent / "shared"))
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
    from fuseloc.jobs.localize_set import (PipelineConfig, build_codebook_stage, extract_global, extract_local,
                                           map_model, vlad_for)
    from fuseloc.pipeline.features.base import FeatureConfig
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


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def run_cell(url: str, bodies: list[bytes], clients: int, seconds: float, max_requests: int) -> dict:
    """`clients` threads send bodies round-robin until the time or request budget is spent."""
    import httpx

    from fuseloc.serving.codec import FEATURES_CONTENT_TYPE

    latencies, batch_sizes, errors = [], [], []
    lock, issued = threading.Lock(), [0]
    deadline = time.monotonic() + seconds

    def worker(k: int):
        with httpx.Client(base_url=url, timeout=30) as http:
            i = k
            while time.monotonic() < deadline:
                with lock:
                    if issued[0] >= max_requests:
                        return
                    issued[0] += 1
                t = time.perf_counter()
                r = http.post("/localize", content=bodies[i % len(bodies)],
                              headers={"content-type": FEATURES_CONTENT_TYPE})
                dt = time.perf_counter() - t
                with lock:
                    if r.status_code == 200:
                        latencies.append(dt)
                        batch_sizes.append(r.json()["info"].get("batch_size", 1))
                    else:
                        errors.append(r.status_code)
                i += clients

    t0 = time.perf_counter()
    threads = [threading.Thread(target=worker, args=(k,)) for k in range(clients)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - t0
    lat = np.array(latencies) * 1000 if latencies else np.array([np.nan])
    return {"requests": len(latencies), "errors": len(errors), "rate": len(latencies) / wall,
            "p50": float(np.percentile(lat, 50)), "p95": float(np.percentile(lat, 95)),
            "p99": float(np.percentile(lat, 99)), "batch": float(np.mean(batch_sizes)) if batch_sizes else 0.0}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--replicas", type=int, nargs="+", default=[1, 2])
    p.add_argument("--clients", type=int, nargs="+", default=[1, 2, 4, 8])
    p.add_argument("--seconds", type=float, default=8.0, help="time budget per cell")
    p.add_argument("--requests", type=int, default=400, help="request budget per cell")
    p.add_argument("--scene", default=None, choices=SCENES, help="map to test against (default: the first present)")
    p.add_argument("--codebook", default=None, help="a .npz codebook (else built for the picked scene)")
    p.add_argument("--batch-size", type=int, default=8)
    p.add_argument("--pose", default="default", help="pose preset (default, fast, strict, hloc)")
    args = p.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    import ray
    from ray import serve

    from fuseloc.serving.app import deploy
    from fuseloc.serving.config import ServeConfig

    scene, source = pick_scene(args.scene)
    out = ROOT / "outputs" / "serve-bench" / scene
    codebook, bodies = build_inputs(scene, source, out)
    if args.codebook:
        codebook = Path(args.codebook)
    tmp = tempfile.mkdtemp(prefix="ray-load-")
    ray.init(num_cpus=2, include_dashboard=False, _temp_dir=tmp, log_to_driver=False,
             runtime_env={"env_vars": {"OMP_NUM_THREADS": "1"}})
    port = free_port()
    rows = []
    try:
        for replicas in args.replicas:
            config = ServeConfig(map=str(codebook), port=port, num_replicas=replicas, extract=False,
                                 replica_cpus=2.0 / max(args.replicas), max_batch_size=args.batch_size,
                                 max_ongoing_requests=max(32, args.batch_size), pose=args.pose)
            url = deploy(config)
            run_cell(url, bodies, 1, 1.0, 10)  # warm-up
            for clients in args.clients:
                row = {"replicas": replicas, "clients": clients,
                       **run_cell(url, bodies, clients, args.seconds, args.requests)}
                rows.append(row)
                print(f"  replicas {replicas} clients {clients}: {row['rate']:.1f}/s p99 {row['p99']:.0f} ms", flush=True)
            serve.delete(config.app_name)
    finally:
        serve.shutdown()
        ray.shutdown()

    print(f"\nscene {scene}: {len(bodies)} queries, codebook {codebook.name}, batch {args.batch_size}, pose {args.pose}")
    print(f"{'replicas':>8} {'clients':>7} {'requests':>8} {'errors':>6} {'loc/s':>7} {'p50 ms':>7} "
          f"{'p95 ms':>7} {'p99 ms':>7} {'batch':>5}")
    for r in rows:
        print(f"{r['replicas']:>8} {r['clients']:>7} {r['requests']:>8} {r['errors']:>6} {r['rate']:>7.1f} "
              f"{r['p50']:>7.1f} {r['p95']:>7.1f} {r['p99']:>7.1f} {r['batch']:>5.2f}")
    bar = [r for r in rows if r["clients"] == BAR_CLIENTS]
    ok = any(r["rate"] >= BAR_RATE and r["p99"] < BAR_P99_MS and r["errors"] == 0 for r in bar)
    print(f"bar (>= {BAR_RATE:g}/s, p99 < {BAR_P99_MS:g} ms at {BAR_CLIENTS} clients): "
          f"{'met' if ok else 'NOT met' if bar else 'not measured'}")
    return 0 if ok or not bar else 1


if __name__ == "__main__":
    sys.exit(main())

"""Peak memory and throughput of the distributed build at two map sizes (issue 5's bar).

    .venv/bin/python -m bench.build_memory --observations 2000000 20000000 --work /tmp/build-bench

For each size, in a fresh process with a fresh local Ray cluster (so both sizes start from the
same idle state): the idle cluster's summed RSS (driver + every process it started: GCS,
raylet, workers) is sampled for a few seconds; then `build_from_observations` runs on
`SyntheticObservations` (128-D by default, 10 observations per point) while a thread samples
the summed RSS every 0.1 s with psutil. Reported: peak minus idle, wall time, observations/s.
The bar: the peaks of the two sizes differ by < 25% and stay < 2 GB at 20M observations (an
in-memory build would hold 20M x 128 float32 = 10 GB of fused descriptors).

RSS counts shared pages (Ray's object store in /dev/shm, shared libraries) in every process
that maps them, so the figure is an upper bound of the real footprint; the summed PSS
(`bench.common.TreeSampler`), reported beside it, counts them once.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

from bench.common import ROOT, TreeSampler


def run_one(n: int, args) -> dict:
    """One size, in this process: idle baseline, then the build under the sampler."""
    import logging

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from fuseloc.jobs.build import BuildConfig, SyntheticObservations
    from fuseloc.jobs.build_map import build_from_observations
    from fuseloc.jobs.ray_runtime import init_ray

    work = Path(args.work) / f"n{n}"
    shutil.rmtree(work, ignore_errors=True)
    work.mkdir(parents=True)
    init_ray(num_cpus=args.num_cpus, temp_dir=Path(args.work) / "ray", object_store_memory=args.object_store_mb << 20)
    time.sleep(args.idle_s)  # let the cluster's start-up settle
    probe = TreeSampler()
    idle_rss, idle_pss = (sorted(x)[5] for x in zip(*[probe.sample() for _ in range(10) if not time.sleep(0.2)]))
    source = SyntheticObservations(num_points=-(-n // args.obs_per_point), observations_per_point=args.obs_per_point,
                                   dim=args.dim, shard_observations=args.shard_observations)
    sampler = TreeSampler(period_s=0.1)
    sampler.start()
    t0 = time.perf_counter()
    version = build_from_observations(source, work / "store", BuildConfig(chunk_points=args.chunk_points),
                                      work / "spill", progress=False)
    seconds = time.perf_counter() - t0
    usage = sampler.stop()
    shutil.rmtree(work, ignore_errors=True)
    return {"observations": n, "points": source.num_points, "dim": args.dim, "version": version,
            "idle_rss_mb": round(idle_rss / 2**20), "peak_rss_mb": round(usage.peak_rss / 2**20),
            "peak_minus_idle_mb": round((usage.peak_rss - idle_rss) / 2**20),
            "idle_pss_mb": round(idle_pss / 2**20), "peak_pss_mb": round(usage.peak_pss / 2**20),
            "pss_minus_idle_mb": round((usage.peak_pss - idle_pss) / 2**20), "seconds": round(seconds, 1),
            "observations_per_s": round(n / seconds)}


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--observations", type=int, nargs="+", default=[2_000_000, 20_000_000])
    p.add_argument("--obs-per-point", type=int, default=10)
    p.add_argument("--dim", type=int, default=128)
    p.add_argument("--shard-observations", type=int, default=65536)
    p.add_argument("--chunk-points", type=int, default=65536)
    p.add_argument("--num-cpus", type=int, default=2)
    p.add_argument("--object-store-mb", type=int, default=512)
    p.add_argument("--idle-s", type=float, default=5.0)
    p.add_argument("--work", default="/tmp/fuseloc-build-bench", help="stores, spill folders, Ray temp files")
    p.add_argument("--single", type=int, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.single is not None:
        print("RESULT " + json.dumps(run_one(args.single, args)), flush=True)
        return
    results = []
    for n in args.observations:
        cmd = [sys.executable, "-m", "bench.build_memory", "--single", str(n)] + [a for a in (argv or sys.argv[1:])
                                                               if a not in map(str, args.observations)
                                                               and a != "--observations"]
        out = subprocess.run(cmd, capture_output=True, text=True, env=os.environ, cwd=ROOT)
        lines = [line for line in out.stdout.splitlines() if line.startswith("RESULT ")]
        if out.returncode or not lines:
            sys.stderr.write(out.stderr[-4000:])
            raise SystemExit(f"size {n} failed (exit {out.returncode})")
        results.append(json.loads(lines[-1][len("RESULT "):]))
        print(json.dumps(results[-1]), flush=True)
    if len(results) >= 2:
        small, large = results[0]["peak_minus_idle_mb"], results[-1]["peak_minus_idle_mb"]
        growth = (large - small) / max(small, 1)
        print(json.dumps({"peak_growth": round(growth, 3), "bar_growth_lt_25pct": growth < 0.25,
                          "bar_large_lt_2GB": large < 2048}))


if __name__ == "__main__":
    main()

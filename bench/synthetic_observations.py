"""Build a codebook version from synthetic observations (no images): the reduce path at any size.

    .venv/bin/python -m bench.synthetic_observations --observations 2000000 --obs-per-point 10 \\
        --dim 128 --store /tmp/synthetic-store --spill-dir /tmp/synthetic-spill

The generator is `fuseloc.jobs.build.synthetic.SyntheticObservations` (importable by the Ray
workers, which generate their shards themselves); this script runs `build_from_observations`
on it and prints the version and throughput as JSON.
"""
from __future__ import annotations

import argparse
import json
import logging
import shutil
import time
from pathlib import Path


def parse_args(argv=None):
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--observations", type=int, default=2_000_000, help="total observations (default: 2M)")
    p.add_argument("--obs-per-point", type=int, default=10, help="observations per point (default: 10)")
    p.add_argument("--dim", type=int, default=128, help="descriptor dimension (default: 128)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--shard-observations", type=int, default=65536, help="observations per shard")
    p.add_argument("--chunk-points", type=int, default=65536, help="points per chunk / reduce range")
    p.add_argument("--store", required=True, help="codebook store folder (a fresh one is best)")
    p.add_argument("--spill-dir", default=None, help="spill folder (default: <store>.spill)")
    p.add_argument("--num-cpus", type=int, default=None, help="CPUs of the local Ray cluster")
    p.add_argument("--ray-temp-dir", default=None)
    p.add_argument("--clean", action="store_true", help="delete store and spill folder first")
    return p.parse_args(argv)


def main(argv=None) -> dict:
    args = parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    from fuseloc.jobs.build import BuildConfig, SyntheticObservations
    from fuseloc.jobs.build_map import build_from_observations, default_spill_dir
    from fuseloc.jobs.ray_runtime import init_ray

    spill = Path(args.spill_dir) if args.spill_dir else default_spill_dir(args.store)
    if args.clean:
        shutil.rmtree(args.store, ignore_errors=True)
        shutil.rmtree(spill, ignore_errors=True)
    init_ray(num_cpus=args.num_cpus, temp_dir=args.ray_temp_dir)
    source = SyntheticObservations(num_points=-(-args.observations // args.obs_per_point),
                                   observations_per_point=args.obs_per_point, dim=args.dim, seed=args.seed,
                                   shard_observations=args.shard_observations)
    config = BuildConfig(chunk_points=args.chunk_points)
    t0 = time.perf_counter()
    version = build_from_observations(source, args.store, config, spill)
    seconds = time.perf_counter() - t0
    result = {"version": version, "observations": source.num_observations, "points": source.num_points,
              "dim": source.dim, "seconds": round(seconds, 2),
              "observations_per_s": round(source.num_observations / seconds)}
    print(json.dumps(result))
    return result


if __name__ == "__main__":
    main()

"""Throughput of the distributed build (issue 5's bars), two measurements:

    .venv/bin/python -m bench.build_throughput reduce --observations 2000000 --work /tmp/tp-reduce
    .venv/bin/python -m bench.build_throughput images --work /tmp/tp-images [--profile]

`reduce`: a synthetic build (`SyntheticObservations`, 128-D, 5 observations per point: a
point's observations lie in 5 shards, so the shards' pre-aggregation merges nothing and the
reduce reads every observation) on a local Ray cluster; reported is the reduce stage's
observations/s (the build record's figure: all reduce tasks, wall clock, Ray overhead
included). Bar: >= 300k observations/s on the 2-core machine. `--point-stride 7919` scatters
a shard's points over the ranges (the image path's layout: the reduce's gather/scatter path). `--profile` also runs
`reduce_range` on one range in this process under cProfile and prints the top entries.

`images`: fountain-P11's database images (triangulated with SIFT into a map first, unless
--model/--images name one), local features extracted by the workers (no FeatureStore), VLAD
over them, fused and spilled. Measured in the same run: (1) the Ray map stage with ONE actor
of one CPU (images/s, wall clock of the stage, actor start-up included), (2) a bare loop in
this process over the same images doing the same work (`ImageEncoder.encode` + fuse), one
torch/OpenMP thread, no Ray. Reported: the ratio (1)/(2), per core. Bar: >= 85%.

The machine is shared: print `uptime`'s load average with the figures, keep runs short.
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import time
from pathlib import Path

from bench.common import load_average

os.environ.setdefault("OMP_NUM_THREADS", "1")  # the bare loop and the Ray workers get one thread each


def bench_reduce(args) -> dict:
    from fuseloc.jobs.build import BuildConfig, SyntheticObservations
    from fuseloc.jobs.build.spill import SpillDir
    from fuseloc.jobs.build_map import build_from_observations
    from fuseloc.jobs.ray_runtime import init_ray

    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    init_ray(num_cpus=args.num_cpus, temp_dir=work / "ray")
    per_point = 5
    source = SyntheticObservations(num_points=args.observations // per_point, observations_per_point=per_point,
                                   dim=args.dim, shard_observations=65536, point_stride=args.point_stride)
    config = BuildConfig(chunk_points=args.chunk_points, keep_spill=True)
    spill = SpillDir(work / "spill")
    t0 = time.perf_counter()
    build_from_observations(source, work / "store", config, spill.root, progress=False)
    wall = time.perf_counter() - t0
    record = spill.read_record()
    red, mp = record["reduce"], record["map"]
    out = {"observations": source.num_observations, "dim": args.dim, "chunk_points": args.chunk_points,
           "point_stride": args.point_stride,
           "map_seconds": round(mp["seconds"], 2), "reduce_seconds": round(red["seconds"], 2),
           "reduce_observations_per_s": round(red["observations"] / red["seconds"]),
           "build_seconds": round(wall, 2), "cpus": args.num_cpus, "load": load_average()}
    if args.profile:
        import cProfile
        import pstats

        from fuseloc.jobs.build.reduce import reduce_range
        from fuseloc.storage.codebook_store import CodebookStore

        writer = CodebookStore(work / "profile-store").begin(source.num_points, args.dim, meta={},
                                                               chunk_points=args.chunk_points)
        stop = min(args.chunk_points, source.num_points)
        profiler = cProfile.Profile()
        t = time.perf_counter()
        profiler.enable()
        stats = reduce_range(writer, spill, 0, 0, stop)
        profiler.disable()
        out["one_range_in_process_observations_per_s"] = round(stats["observations"] / (time.perf_counter() - t))
        pstats.Stats(profiler).sort_stats("cumulative").print_stats(14)
    return out


def _fountain_map(work: Path, feature) -> tuple[Path, Path]:
    from fuseloc.pipeline.matchers import MatcherConfig
    from fuseloc.pipeline.triangulation import TriangulationConfig, triangulate_map
    from fuseloc.storage.manifest import load_manifest
    from fuseloc.storage.strecha import import_strecha

    strecha = Path(os.environ.get("FUSELOC_SHARED", Path(__file__).resolve().parents[2] / "shared")) / "data/strecha"
    manifest = load_manifest(import_strecha(strecha / "fountain-P11", work / "dataset")).resolve()
    model = triangulate_map(manifest.images, manifest.model, feature, MatcherConfig("mnn"), work / "maps",
                            config=TriangulationConfig())
    return Path(model), Path(manifest.images)


def bench_images(args) -> dict:
    import numpy as np
    import torch

    from fuseloc.jobs.build import BuildConfig
    from fuseloc.jobs.build.encode import ImageEncoder
    from fuseloc.jobs.build.spill import SpillDir, spill_partials
    from fuseloc.jobs.build_map import plan_image_build, run_image_shards
    from fuseloc.jobs.ray_runtime import init_ray
    from fuseloc.pipeline.features.registry import default_config
    from fuseloc.pipeline.fusion import Fuser, FusionConfig, Truncation
    from fuseloc.pipeline.global_features.base import GlobalConfig

    torch.set_num_threads(1)
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    feature = default_config("sift", max_keypoints=args.max_keypoints, resize_max=args.resize_max)
    global_ = GlobalConfig(name="vlad", num_clusters=16, local="sift", local_max_keypoints=args.max_keypoints,
                           resize_max=args.resize_max)
    model, images = (Path(args.model), Path(args.images)) if args.model else _fountain_map(work, feature)
    config = BuildConfig(feature=feature, global_=global_, fusion=FusionConfig(lambda_=0.5), chunk_points=1024,
                         shard_images=1, actors_min=1, actors_max=1, cpus_per_actor=1.0, fit_sample_images=4,
                         keypoint_tolerance_px=None, keep_spill=True)
    init_ray(num_cpus=args.num_cpus, temp_dir=work / "ray")
    shutil.rmtree(work / "spill", ignore_errors=True)
    plan = plan_image_build(model, images, work / "store", config, None, work / "spill")

    # (1) the Ray map stage: one actor, one CPU
    stats = run_image_shards(plan, config, progress=False)
    ray_images_per_s = stats["images"] / stats["seconds"]

    # (2) the bare loop: same images, same work, this process, no Ray
    encoder = ImageEncoder(feature, global_, images, None, plan.global_state)
    fuser = Fuser(config.fusion, Truncation.from_state(plan.truncation_state))
    bare = SpillDir(work / "bare-spill")
    shutil.rmtree(bare.root, ignore_errors=True)
    n = 0
    t0 = time.perf_counter()
    for shard in range(plan.num_shards):
        data = plan.spill.load_shard_input(shard)
        for j, name in enumerate(data["names"]):
            local, g = encoder.encode(str(name))
            s, e = data["offsets"][j], data["offsets"][j + 1]
            fused = fuser(local.descriptors[data["point2D_idxs"][s:e]], g)
            spill_partials(bare, shard, data["dense_idx"][s:e], fused, config.chunk_points, plan.num_points)
            n += 1
    bare_seconds = time.perf_counter() - t0
    bare_images_per_s = n / bare_seconds
    return {"images": stats["images"], "ray_one_actor_images_per_s": round(ray_images_per_s, 3),
            "ray_stage_seconds": round(stats["seconds"], 2),
            "ray_worker_seconds": {k: round(v, 2) for k, v in stats.items() if k.startswith("seconds_")},
            "bare_loop_images_per_s": round(bare_images_per_s, 3), "bare_seconds": round(bare_seconds, 2),
            "bare_seconds_by_stage": {k: round(v, 2) for k, v in encoder.seconds.items()},
            "ray_vs_bare_per_core": round(ray_images_per_s / bare_images_per_s, 3),
            "torch_threads": torch.get_num_threads(), "load": load_average(), "np": np.__version__}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="what", required=True)
    r = sub.add_parser("reduce")
    r.add_argument("--observations", type=int, default=2_000_000)
    r.add_argument("--dim", type=int, default=128)
    r.add_argument("--chunk-points", type=int, default=65536)
    r.add_argument("--profile", action="store_true")
    r.add_argument("--point-stride", type=int, default=1,
                   help="1: a shard's points are consecutive; a prime (e.g. 7919): scattered, as with real images")
    i = sub.add_parser("images")
    i.add_argument("--model", default=None)
    i.add_argument("--images", default=None)
    i.add_argument("--max-keypoints", type=int, default=1024)
    i.add_argument("--resize-max", type=int, default=800)
    for p in (r, i):
        p.add_argument("--work", required=True)
        p.add_argument("--num-cpus", type=int, default=2)
    args = parser.parse_args()
    print(json.dumps(bench_reduce(args) if args.what == "reduce" else bench_images(args), indent=1))


if __name__ == "__main__":
    main()

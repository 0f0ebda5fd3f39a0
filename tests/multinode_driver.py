"""Drivers of tests/test_multinode.py: the jobs as a user runs them, each in a process of its own.

    python tests/multinode_driver.py jobs JOBS.json      the build and/or the batch job, in order
    python tests/multinode_driver.py jobs - [RAY_TEMP]   the same, with JOBS.json's content read from
                                                         stdin once Ray is up (prints {"kind": "ray"})
    python tests/multinode_driver.py serve SERVE.json    deploy the service, then report its replicas

With RAY_ADDRESS set the jobs join that cluster (`jobs.ray_runtime.init_ray`, as `fuseloc map
build` / `fuseloc batch localize` do); with `"local_temp"` in JOBS.json they first start a
single-node Ray of 2 CPUs with its temp files there (the single-node reference run; `jobs -
RAY_TEMP` starts it before its jobs are known, so it starts while the test makes their input).
With `"wait_resources": [NAME, ...]` the driver waits until the cluster has every one of these
custom resources (a worker node that is being started) before its first job or its service: so
the driver starts beside the node, and the job still sees both workers from its start. Every job
prints one JSON line with what it produced. The configurations live here, so the reference and
the multi-node runs cannot drift apart.

`serve` deploys the localization service (ServeConfig, `serving.app.build_app`'s deployment
with `deployment_options`) with the HTTP proxy on the head node only, and with each replica
asking for one `worker_slot`, a custom resource every worker node has once: two replicas land
on two different workers, and a replica that lost its node waits for a node with a free slot.
It then prints one JSON line per 0.2 s with the replicas' states (`serve.status()`), until its
stdin closes.
"""
from __future__ import annotations

import json
import sys
import time
from dataclasses import replace
from pathlib import Path

from fuseloc.jobs.batch_localize import BATCH_PRESETS
from fuseloc.jobs.build import BuildConfig
from fuseloc.pipeline.features.registry import default_config
from fuseloc.pipeline.fusion import FusionConfig
from fuseloc.pipeline.global_features.base import GlobalConfig

FEATURE = default_config("sift", max_keypoints=768, resize_max=640)
# VLAD over the map's own SIFT features (the offline global descriptor; no network weights)
GLOBAL = GlobalConfig(name="vlad", num_clusters=8, local="sift", local_max_keypoints=768, resize_max=640)
# One image per shard and no feature store: each actor extracts SIFT itself, so the map stage
# lasts long enough to lose a node in it. Two 1-CPU actors: one per worker node (Ray Data
# spreads its actors), and after a node loss both fit on the 2-CPU survivor.
BUILD = BuildConfig(feature=FEATURE, global_=GLOBAL, fusion=FusionConfig(lambda_=0.5), chunk_points=128,
                    shard_images=1, actors_min=2, actors_max=2, cpus_per_actor=1.0, fit_sample_images=2,
                    keep_spill=True)
# One query per batch (and records part); two actors per stage at half a CPU (4 x 0.5 = the
# 2 CPUs of the single-node run; one of each stage per worker, all four on a survivor).
BATCH = replace(BATCH_PRESETS["heavy"], batch_size=1, extract_actors=2, match_actors=2, extract_cpus=0.5,
                match_cpus=0.5)
#: The custom resource a worker node has once (tests/multinode_cluster.py) and a replica asks for.
REPLICA_SLOT = "worker_slot"


def _emit(**fields) -> None:
    sys.stdout.write(json.dumps(fields, default=str) + "\n")
    sys.stdout.flush()


def _init_local(temp_dir: str) -> None:
    from fuseloc.jobs.ray_runtime import init_ray

    init_ray(num_cpus=2, temp_dir=temp_dir, object_store_memory=300 << 20)


def wait_resources(names, timeout_s: float = 240.0) -> None:
    """Until the cluster has each custom resource in `names` (its node has registered)."""
    import ray

    from fuseloc.jobs.ray_runtime import init_ray

    init_ray()  # joins $RAY_ADDRESS, as the jobs do themselves (idempotent)
    deadline = time.monotonic() + timeout_s
    while not all(ray.cluster_resources().get(name, 0) >= 1 for name in names):
        if time.monotonic() > deadline:
            raise TimeoutError(f"no {names} in the cluster after {timeout_s:.0f} s: {ray.cluster_resources()}")
        time.sleep(0.1)


def run_jobs(spec: dict) -> None:
    from fuseloc.jobs.batch_localize import localize_batch
    from fuseloc.jobs.build_map import build_map

    if spec.get("local_temp"):
        _init_local(spec["local_temp"])
    if spec.get("wait_resources"):
        wait_resources(spec["wait_resources"])
    for job in spec["jobs"]:
        t0 = time.perf_counter()
        if job["kind"] == "build":
            version = build_map(job["model"], job["images"], job["store"], BUILD, feature_dir=None,
                                spill_dir=job["spill"], progress=False)
            _emit(kind="build", version=version, seconds=time.perf_counter() - t0)
        elif job["kind"] == "batch":
            out = localize_batch(job["manifest"], job["codebook"], BATCH, job["out"])
            _emit(kind="batch", out=str(out), seconds=time.perf_counter() - t0)
        else:
            raise ValueError(f"unknown job kind {job['kind']!r}")


def replica_options(config) -> dict:
    """`deployment_options(config)` plus one worker slot per replica (placement on two nodes)."""
    from fuseloc.serving.config import deployment_options

    options = deployment_options(config)
    actor = dict(options["ray_actor_options"])
    actor["resources"] = {**actor.get("resources", {}), REPLICA_SLOT: 1}
    return {**options, "ray_actor_options": actor}


def run_serve(spec: dict) -> None:
    import threading

    import ray
    from ray import serve

    from fuseloc.jobs.ray_runtime import init_ray
    from fuseloc.serving.app import DEPLOYMENT_NAME, LocalizationService, wait_running
    from fuseloc.serving.config import ServeConfig, http_options

    init_ray()
    if spec.get("wait_resources"):
        wait_resources(spec["wait_resources"])
    config = ServeConfig.from_dict(spec["config"])
    t0 = time.perf_counter()
    serve.start(proxy_location="HeadOnly", http_options=http_options(config))
    app = LocalizationService.options(**replica_options(config)).bind(config.to_dict())
    serve.run(app, name=config.app_name, route_prefix=config.route_prefix, blocking=False)
    wait_running(config.app_name, timeout_s=240)
    _emit(kind="serve", ready=True, url=config.url, seconds=time.perf_counter() - t0)

    stop = threading.Event()
    threading.Thread(target=lambda: (sys.stdin.read(), stop.set()), daemon=True).start()
    nodes = {}
    while not stop.is_set():
        try:
            status = serve.status().applications[config.app_name]
            deployment = status.deployments[DEPLOYMENT_NAME]
            states = {str(k).rsplit(".", 1)[-1]: v for k, v in deployment.replica_states.items()}
            replicas = [a for a in ray._private.state.state.actor_table(None, actor_state_name="ALIVE").values()
                        if a["ActorClassName"].startswith("ServeReplica") and a["State"] == "ALIVE"]
            for a in replicas:
                nodes[a["ActorID"]] = a["Address"]["NodeID"]
            _emit(kind="status", t=time.time(), app=str(status.status).rsplit(".", 1)[-1],
                  deployment=str(deployment.status).rsplit(".", 1)[-1], replicas=states,
                  replica_nodes=sorted(a["Address"]["NodeID"] for a in replicas))
        except Exception as e:  # noqa: BLE001 (reported, the test decides)
            _emit(kind="status", t=time.time(), error=f"{type(e).__name__}: {e}")
        stop.wait(0.2)


def run_jobs_from_stdin(temp_dir: str | None) -> None:
    """`jobs -`: Ray first (a local one in `temp_dir`, else the cluster's), then the spec."""
    from fuseloc.jobs.ray_runtime import init_ray

    t0 = time.perf_counter()
    if temp_dir:
        _init_local(temp_dir)
    else:
        init_ray()
    _emit(kind="ray", seconds=time.perf_counter() - t0)
    line = sys.stdin.readline()
    if not line.strip():
        raise SystemExit("no jobs on stdin")
    run_jobs(json.loads(line))


if __name__ == "__main__":
    what, path = sys.argv[1], sys.argv[2]
    if what == "jobs" and path == "-":
        run_jobs_from_stdin(sys.argv[3] if len(sys.argv) > 3 else None)
    else:
        spec = json.loads(Path(path).read_text())
        {"jobs": run_jobs, "serve": run_serve}[what](spec)

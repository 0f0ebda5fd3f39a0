"""Starting or joining Ray for the FuseLoc jobs, the same way from Python, the CLI and tests.

    init_ray()                          # a local cluster on this machine
    init_ray(address="ray://head:10001")  # or RAY_ADDRESS=... in the environment: an existing cluster

Nothing else changes between a laptop and a KubeRay cluster: the jobs only ever call this.
Local clusters keep their temp files (sockets, logs, spilled objects) under `temp_dir`
(default: Ray's own, or `$RAY_TMPDIR`) and start without the dashboard; worker logs are not
echoed to the driver, so job output stays readable (they are in `<temp_dir>/session_latest/logs`).
"""
from __future__ import annotations

import logging
import os
from pathlib import Path

logger = logging.getLogger(__name__)

ADDRESS_ENV = "RAY_ADDRESS"


def init_ray(address: str | None = None, num_cpus: int | None = None, temp_dir: str | Path | None = None,
             object_store_memory: int | None = None, num_gpus: int | None = None) -> dict:
    """Make sure this process is connected to Ray; returns `ray.cluster_resources()`.

    address: an existing cluster (`auto`, `host:port`, `ray://host:10001`); None uses
        `$RAY_ADDRESS` if set, else starts a local cluster with `num_cpus` / `num_gpus` /
        `object_store_memory` (None: Ray's defaults) and temp files under `temp_dir`.
    Idempotent: if Ray is already initialised (e.g. by a test session or a notebook), that
    session is used as is and the arguments are ignored.
    """
    import ray

    if ray.is_initialized():
        return ray.cluster_resources()
    address = address or os.environ.get(ADDRESS_ENV) or None
    # A few dependencies would otherwise oversubscribe the cores each worker was given.
    runtime_env = {"env_vars": {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}}
    if address:
        logger.info("joining the Ray cluster at %s", address)
        ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)
    else:
        kwargs = {}
        if temp_dir is not None:
            temp_dir = Path(temp_dir).absolute()
            temp_dir.mkdir(parents=True, exist_ok=True)
            kwargs["_temp_dir"] = str(temp_dir)
            os.environ.setdefault("RAY_TMPDIR", str(temp_dir))
        ray.init(num_cpus=num_cpus, num_gpus=num_gpus, object_store_memory=object_store_memory,
                 include_dashboard=False, log_to_driver=False, runtime_env=runtime_env, **kwargs)
    resources = ray.cluster_resources()
    logger.info("Ray: %s", {k: v for k, v in resources.items() if k in ("CPU", "GPU", "memory", "object_store_memory")})
    return resources

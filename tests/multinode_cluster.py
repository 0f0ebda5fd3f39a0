"""A real multi-node Ray cluster on this machine, run in its own process for tests/test_multinode.py.

    python tests/multinode_cluster.py ROOT

starts a head node and two worker nodes with `ray.cluster_utils.Cluster`: three raylets, each
with its own object store, on 127.0.0.1, all temp files under ROOT/ray. The head has no CPU (the
drivers, the Serve controller and the HTTP proxy live there, and it is never killed); each worker
has `WORKER_CPUS` CPUs and the custom resources `{NAME: 1, "worker_slot": 1}` (NAME is
`worker-a` / `worker-b`), so a task or actor can be pinned to one worker or given one slot per
worker. It then answers JSON commands, one per line on stdin, one JSON line each on stdout:

    {"cmd": "kill", "node": "worker-a"}   SIGKILL the node's raylet (its workers die with it),
                                          then its agents; -> {"ok": true, "raylet_pid": .., "killed_at": ..}
    {"cmd": "add", "node": "worker-a"}    start a new node with that name's resources (the node
                                          coming back) -> {"ok": true, "node_id": "..."}
    {"cmd": "nodes"}                      -> {"ok": true, "nodes": {node_id: {"alive", "name"}}}
    {"cmd": "actors", "prefix": "MapWorker"}  the actors whose class name starts so, with their
                                          state, node name and restart count
    {"cmd": "shutdown"}                   stop every node and exit

Why a process of its own: the Cluster object keeps Ray state in the process that starts it (the
address file, RAY_AUTH_MODE, a GCS accessor), which must not meet the single-node session that
other test modules keep in the pytest process. End of stdin (the test process died) or SIGTERM
also shuts the cluster down, so nothing outlives the test.
"""
from __future__ import annotations

import json
import os
import signal
import sys
import time
from pathlib import Path

WORKERS = ("worker-a", "worker-b")
WORKER_CPUS = 2
OBJECT_STORE_BYTES = 200 << 20
#: How fast the GCS declares a node dead once its raylet stops answering health checks
#: (Ray's defaults: every 3 s, 5 misses, ~15 s). Here ~1.5 s, so the tests stay short.
#: prestart_worker_first_driver off: by default each raylet starts one idle Python worker per
#: CPU when it first sees a driver. The jobs' workers never reuse them (a job's tasks and
#: actors run in its runtime env, they have none): every node boot (five in the module) would
#: start two workers that only import Ray and exit idle. `PRESTART_ENV` does the same for the
#: single-node reference run, whose Ray `init_ray` starts.
SYSTEM_CONFIG = {"health_check_initial_delay_ms": 1000, "health_check_period_ms": 500,
                 "health_check_timeout_ms": 1000, "health_check_failure_threshold": 3,
                 "prestart_worker_first_driver": False}
PRESTART_ENV = {"RAY_prestart_worker_first_driver": "0"}


def _reply(**fields) -> None:
    sys.stdout.write(json.dumps(fields) + "\n")
    sys.stdout.flush()


def environment(root: str | Path, address: str | None = None) -> dict[str, str]:
    """The environment of the cluster's processes and of the drivers that join it.

    Ray's temp files (and the address file a new cluster writes, which a bare `ray.init()`
    elsewhere would join) stay under ROOT. Everything binds to 127.0.0.1: Ray's single-machine
    mode (RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER=0) keeps loopback addresses loopback instead of
    replacing them with the machine's interface, for the nodes and for a driver's
    `ray.init(address="127.0.0.1:port")` alike. No token authentication: loopback only, and
    no token file is written outside ROOT.
    """
    root = str(Path(root).absolute())
    env = {**os.environ, "RAY_TMPDIR": root, "TMPDIR": root, "RAY_AUTH_MODE": "disabled",
           "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}
    if address is not None:
        env["RAY_ADDRESS"] = address
    return env


def main(root: str) -> int:
    os.environ.update(environment(root))
    started = time.monotonic()
    from ray._private import ray_constants
    from ray.cluster_utils import Cluster

    temp_dir = Path(root) / "ray"
    temp_dir.mkdir(parents=True, exist_ok=True)
    common = {"node_ip_address": "127.0.0.1", "object_store_memory": OBJECT_STORE_BYTES,
              "include_dashboard": False}
    cluster = Cluster(initialize_head=True, connect=False, enable_token_auth=False, head_node_args={
        **common, "num_cpus": 0, "resources": {"head": 1}, "temp_dir": str(temp_dir),
        "_system_config": SYSTEM_CONFIG})
    nodes: dict[str, object] = {}  # name -> its current node
    node_names: dict[str, str] = {cluster.head_node.node_id: "head"}  # every node id ever -> name
    stopping = {"done": False}

    def shutdown(*_):
        if stopping["done"]:
            return
        stopping["done"] = True
        for node in list(cluster.worker_nodes):
            try:
                cluster.remove_node(node, allow_graceful=False)
            except Exception:  # noqa: BLE001 (a killed node's processes are gone already)
                cluster.worker_nodes.discard(node)
        try:
            # the head as the workers: killed, not stopped process by process with a second's
            # grace each (Cluster.shutdown's default); the test sweeps for leftovers anyway
            if cluster.head_node is not None:
                cluster.remove_node(cluster.head_node, allow_graceful=False)
            cluster.shutdown()
        except Exception as e:  # noqa: BLE001 (the test sweeps what is left of the cluster anyway)
            print(f"cluster shutdown: {type(e).__name__}: {e}", file=sys.stderr)

    def on_term(*_):
        shutdown()
        sys.exit(0)

    signal.signal(signal.SIGTERM, on_term)

    def add(name: str, attempts: int = 2):
        """Start worker node `name`. Ray gives a raylet 30 s to register with the GCS (a constant
        in ray._private.node); on an overloaded machine that can pass, so the processes of a
        start that timed out are killed (no late node may join) and it is tried once more."""
        import psutil

        me = psutil.Process()
        for attempt in range(attempts):
            before = {p.pid for p in me.children(recursive=True)}
            try:
                node = cluster.add_node(**common, num_cpus=WORKER_CPUS, resources={name: 1, "worker_slot": 1})
                break
            except Exception:
                started = [p for p in me.children(recursive=True) if p.pid not in before]
                for p in started:
                    p.kill()
                psutil.wait_procs(started, timeout=10)
                if attempt == attempts - 1:
                    raise
        nodes[name] = node
        node_names[node.node_id] = name
        return node

    try:
        for name in WORKERS:
            add(name)
        cluster.wait_for_nodes()
        _reply(ok=True, ready=True, address=cluster.address, temp_dir=str(temp_dir),
               node_ids={name: node.node_id for name, node in nodes.items()},
               head_node_id=cluster.head_node.node_id, seconds=time.monotonic() - started)
        for line in sys.stdin:
            if not line.strip():
                continue
            try:
                command = json.loads(line)
                what = command["cmd"]
                if what == "kill":
                    node = nodes[command["node"]]
                    raylet = node.all_processes[ray_constants.PROCESS_TYPE_RAYLET][0].process
                    os.kill(raylet.pid, signal.SIGKILL)
                    killed_at = time.time()
                    raylet.wait()
                    # the rest of the node goes down with it (agents; the log monitor is the head's)
                    node.kill_all_processes(check_alive=False, allow_graceful=False, wait=True)
                    cluster.worker_nodes.discard(node)
                    _reply(ok=True, raylet_pid=raylet.pid, killed_at=killed_at, node_id=node.node_id)
                elif what == "add":
                    node = add(command["node"])
                    _reply(ok=True, node_id=node.node_id, added_at=time.time())
                elif what == "nodes":
                    table = cluster.global_state.node_table()
                    _reply(ok=True, nodes={n["NodeID"]: {"alive": bool(n["Alive"]), "name": node_names.get(n["NodeID"])}
                                           for n in table})
                elif what == "actors":
                    prefix = command.get("prefix", "")
                    _reply(ok=True, actors=[
                        {"id": a["ActorID"], "class": a["ActorClassName"], "state": a["State"],
                         "node": node_names.get(a["Address"]["NodeID"], a["Address"]["NodeID"]),
                         "restarts": a["NumRestarts"]}
                        for a in cluster.global_state.actor_table(None).values()
                        if a["ActorClassName"].startswith(prefix)])
                elif what == "shutdown":
                    break
                else:
                    _reply(ok=False, error=f"unknown command {what!r}")
            except Exception as e:  # noqa: BLE001 (reported to the test, which fails on it)
                _reply(ok=False, error=f"{type(e).__name__}: {e}")
    finally:
        shutdown()
    _reply(ok=True, stopped=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))

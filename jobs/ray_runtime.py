"""Starting or joining Ray for the FuseLoc jobs, the same way from Python, the CLI and tests.

    init_ray()                          # a local cluster on this machine
    init_ray(address="ray://head:10001")  # or RAY_ADDRESS=... in the environment: an existing cluster

Nothing else changes between a laptop and a KubeRay cluster: the jobs only ever call this.
Local clusters keep their temp files (sockets, logs, spilled objects) under `temp_dir`
(default: Ray's own, or `$RAY_TMPDIR`) and start without the dashboard; worker logs are not
echoed to the driver, so job output stays readable (they are in `<temp_dir>/session_latest/logs`).

A local cluster is closed to the network and to other users of the machine
(docs/deployment.md, "The local Ray cluster"):

- every Ray component binds to 127.0.0.1: the node IP is loopback (Ray's own single-machine
  mode, the one it uses on macOS and Windows), so the GCS, the raylet, the object manager, the
  dashboard and runtime-env agents, the workers and the driver listen on loopback only;
  `FUSELOC_RAY_NODE_IP=<address>` binds them to that interface instead (to let other nodes
  join; a real cluster is better started with `ray start` and joined with `--address`);
- Ray's token authentication is on where the installed Ray has it (`RAY_AUTH_MODE=token`; the
  token is in `~/.ray/auth_token`, mode 0600); an operator's explicit `RAY_AUTH_MODE=disabled`
  is kept, with a warning;
- SIGTERM and SIGINT stop every process the cluster started (Ray alone leaves its dashboard and
  runtime-env agents running when its driver is killed): the signal becomes SystemExit(143) /
  KeyboardInterrupt in the main thread, so the command's own `finally` blocks run (e.g. Serve's
  shutdown), then at exit `stop_local_ray` shuts Ray down and terminates, then kills, whatever
  of the cluster is left. A signal while exiting, or 30 s after a SIGTERM without an exit,
  kills them at once.
  Processes are recognised by a per-cluster token in their environment: every process of the
  cluster inherits it (the driver's environment at `ray.init`, then the raylet's), and keeps it
  however Ray renames the process (`ray::DashboardAgent`) or whoever it is reparented to.

Ray gives a new node's raylet a fixed 30 s to register with its GCS; on a loaded machine that
can pass. A local start that fails that way is stopped (every process carrying its token) and
started again once, with a warning (`STARTUP_ATTEMPTS`).
"""
from __future__ import annotations

import atexit
import logging
import os
import secrets
import signal
import sys
import threading
import time
from contextlib import contextmanager
from pathlib import Path

logger = logging.getLogger(__name__)

ADDRESS_ENV = "RAY_ADDRESS"
NODE_IP_ENV = "FUSELOC_RAY_NODE_IP"
#: set in the environment of every process of a local cluster this module starts
CLUSTER_TOKEN_ENV = "FUSELOC_LOCAL_RAY_CLUSTER"
LOOPBACK = "127.0.0.1"
#: seconds a signalled command gets to shut down cleanly before its cluster is killed
SHUTDOWN_GRACE_S = 30.0
#: Ray waits a fixed 30 s for a new node's raylet to register with its GCS and then gives up
#: with this message; on a loaded machine that can pass, and a second start usually succeeds
STARTUP_TIMEOUT_MESSAGE = "timed out during startup"
STARTUP_ATTEMPTS = 2

#: {"token", "driver_pid", "session_dir"} of each local cluster this process started
_clusters: list[dict] = []
_lock = threading.Lock()


def init_ray(address: str | None = None, num_cpus: int | None = None, temp_dir: str | Path | None = None,
             object_store_memory: int | None = None, num_gpus: int | None = None) -> dict:
    """Make sure this process is connected to Ray; returns `ray.cluster_resources()`.

    address: an existing cluster (`auto`, `host:port`, `ray://host:10001`); None uses
        `$RAY_ADDRESS` if set, else starts a local cluster with `num_cpus` / `num_gpus` /
        `object_store_memory` (None: Ray's defaults) and temp files under `temp_dir`, bound to
        loopback, with token authentication, stopped whole on SIGTERM / SIGINT / exit.
    Idempotent: if Ray is already initialised (e.g. by a test session or a notebook), that
    session is used as is and the arguments are ignored.
    """
    address = address or os.environ.get(ADDRESS_ENV) or None
    if not address:
        _prefer_token_auth()  # before Ray is imported, where it is not yet
    import ray

    if ray.is_initialized():
        return ray.cluster_resources()
    # A few dependencies would otherwise oversubscribe the cores each worker was given.
    runtime_env = {"env_vars": {"OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}}
    if address:
        logger.info("joining the Ray cluster at %s", address)
        if _is_loopback(address):  # a local cluster of ours: its node is registered as 127.0.0.1
            _join_loopback(ray, dict(address=address, log_to_driver=False, runtime_env=runtime_env))
        else:
            ray.init(address=address, log_to_driver=False, runtime_env=runtime_env)
    else:
        kwargs = {}
        if temp_dir is not None:
            temp_dir = Path(temp_dir).absolute()
            temp_dir.mkdir(parents=True, exist_ok=True)
            kwargs["_temp_dir"] = str(temp_dir)
            os.environ.setdefault("RAY_TMPDIR", str(temp_dir))
        _start_local(ray, dict(num_cpus=num_cpus, num_gpus=num_gpus, object_store_memory=object_store_memory,
                               include_dashboard=False, dashboard_host=LOOPBACK, log_to_driver=False,
                               runtime_env=runtime_env, **kwargs))
    resources = ray.cluster_resources()
    logger.info("Ray: %s", {k: v for k, v in resources.items() if k in ("CPU", "GPU", "memory", "object_store_memory")})
    return resources


# ----------------------------------------------------------------------------- the local cluster


def _prefer_token_auth() -> None:
    """RAY_AUTH_MODE=token unless the operator chose otherwise. Ray reads it when it is imported
    (and its processes when they start), so this only takes where Ray is not imported yet."""
    if "ray" not in sys.modules:
        os.environ.setdefault("RAY_AUTH_MODE", "token")


def token_auth_enabled() -> bool | None:
    """Whether this process's Ray has token authentication on; None where this Ray has none."""
    try:
        from ray._raylet import AuthenticationMode, get_authentication_mode  # noqa: PLC0415
    except ImportError:
        return None
    return get_authentication_mode() == AuthenticationMode.TOKEN


def _is_loopback(address: str) -> bool:
    host = address.split("://")[-1].rsplit(":", 1)[0].strip("[]")
    return host in (LOOPBACK, "localhost", "::1")


@contextmanager
def _single_machine_mode(on: bool = True):
    """Ray's single-machine mode (`ray_constants.ENABLE_RAY_CLUSTER` False, as on macOS /
    Windows) for one `ray.init`: only in it does Ray keep a loopback node IP instead of
    replacing it with the machine's address."""
    from ray._private import ray_constants  # noqa: PLC0415

    switch = on and ray_constants.ENABLE_RAY_CLUSTER
    if switch:
        ray_constants.ENABLE_RAY_CLUSTER = False
    try:
        yield
    finally:
        if switch:
            ray_constants.ENABLE_RAY_CLUSTER = True


def _join_loopback(ray, kwargs: dict) -> None:
    """Join a cluster bound to loopback (another `fuseloc` command's local cluster, a test
    session's): the driver must look for its raylet at 127.0.0.1 too."""
    with _single_machine_mode():
        ray.init(_node_ip_address=LOOPBACK, **kwargs)


def _start_local(ray, kwargs: dict) -> None:
    node_ip = os.environ.get(NODE_IP_ENV) or LOOPBACK
    for attempt in range(1, STARTUP_ATTEMPTS + 1):
        token = secrets.token_hex(8)
        os.environ[CLUSTER_TOKEN_ENV] = token  # every process the cluster starts inherits it
        try:
            with _single_machine_mode(node_ip == LOOPBACK):
                ray.init(_node_ip_address=node_ip, **kwargs)
            break
        except Exception as e:
            if STARTUP_TIMEOUT_MESSAGE not in str(e) or attempt == STARTUP_ATTEMPTS:
                raise
            logger.warning("the local Ray node did not register within Ray's fixed startup wait (a loaded "
                           "machine?): stopping what it started and starting again (attempt %d of %d)",
                           attempt + 1, STARTUP_ATTEMPTS)
            try:
                ray.shutdown()  # whatever of the failed start Ray itself keeps
            except Exception:  # noqa: BLE001 (its processes are stopped below anyway)
                logger.debug("ray.shutdown after a failed start failed", exc_info=True)
            _stop_processes(_token_processes({token}), grace_s=0.0)
        finally:
            os.environ.pop(CLUSTER_TOKEN_ENV, None)  # the driver's own later children are not the cluster's
    from ray._private import worker as ray_worker  # noqa: PLC0415

    node = ray_worker._global_node
    bound = getattr(node, "node_ip_address", None)
    if bound != node_ip:
        logger.warning("the local Ray cluster's node IP is %s, not %s: it may listen beyond %s", bound, node_ip,
                       node_ip)
    auth = token_auth_enabled()
    if auth is False:
        logger.warning("Ray token authentication is off (RAY_AUTH_MODE=%s): any local user can reach the cluster",
                       os.environ.get("RAY_AUTH_MODE"))
    cluster = {"token": token, "driver_pid": os.getpid(),
               "session_dir": node.get_session_dir_path() if node is not None else None}
    with _lock:
        first = not _clusters
        _clusters.append(cluster)
    if first:
        atexit.register(_stop_at_exit)  # runs before Ray's own atexit shutdown (registered earlier)
    if threading.current_thread() is threading.main_thread():
        # after ray.init: its core worker installs a handler that aborts the driver on SIGTERM
        signal.signal(signal.SIGTERM, _on_signal)
        signal.signal(signal.SIGINT, _on_signal)
    logger.info("local Ray cluster on %s (token auth %s), session %s", bound,
                {True: "on", False: "off", None: "not available"}[auth], cluster["session_dir"])


def local_cluster_processes() -> list:
    """psutil.Process of every live process of the local clusters this process started (those
    carrying one of their tokens), or [] when it started none."""
    with _lock:
        tokens = {c["token"] for c in _clusters if c["driver_pid"] == os.getpid()}
    return _token_processes(tokens)


def _token_processes(tokens: set[str]) -> list:
    """psutil.Process of every live process (but this one) whose environment carries one of
    `tokens` as CLUSTER_TOKEN_ENV."""
    import psutil  # noqa: PLC0415

    if not tokens:
        return []
    found = []
    for proc in psutil.process_iter():
        if proc.pid == os.getpid():
            continue
        try:
            if proc.environ().get(CLUSTER_TOKEN_ENV) in tokens:
                found.append(proc)
        except (psutil.Error, OSError):  # gone, or another user's
            continue
    return found


def stop_local_ray(grace_s: float = 5.0) -> list[int]:
    """Shut down the local cluster this process started and make sure none of its processes is
    left: `ray.shutdown()`, then SIGTERM to what still runs after `grace_s`, then SIGKILL.
    Returns the pids that outlived `ray.shutdown()` and had to be stopped. A no-op where this
    process started no local cluster (a joined cluster is never touched). Safe to call again."""
    before = local_cluster_processes()
    if not before and not _clusters:
        return []
    try:
        import ray  # noqa: PLC0415
        from ray._private import worker as ray_worker  # noqa: PLC0415

        node = ray_worker._global_node
        ours = {c["session_dir"] for c in _clusters}
        if ray.is_initialized() and node is not None and node.get_session_dir_path() in ours:
            ray.shutdown()
    except Exception:  # noqa: BLE001 (a half-dead cluster: its processes are stopped below anyway)
        logger.debug("ray.shutdown failed", exc_info=True)
    procs = {p.pid: p for p in before + local_cluster_processes()}
    return _stop_processes(list(procs.values()), grace_s)


def _stop_processes(procs: list, grace_s: float = 5.0) -> list[int]:
    """Wait `grace_s` for `procs` to end, then SIGTERM, then SIGKILL what is left; returns the
    pids that had to be stopped."""
    import psutil  # noqa: PLC0415

    _, alive = psutil.wait_procs(procs, timeout=grace_s)
    forced = [p.pid for p in alive]
    for action in ("terminate", "kill"):
        if not alive:
            break
        logger.info("stopping %d Ray process(es) left after shutdown: %s", len(alive),
                    ", ".join(f"{p.pid} {_name(p)}" for p in alive))
        for p in alive:
            try:
                getattr(p, action)()
            except psutil.Error:
                pass
        _, alive = psutil.wait_procs(alive, timeout=3.0)
    return forced


def _name(proc) -> str:
    try:
        return proc.name()
    except Exception:  # noqa: BLE001
        return "?"


def _kill_now() -> None:
    import psutil  # noqa: PLC0415

    for p in local_cluster_processes():
        try:
            p.kill()
        except psutil.Error:
            pass


#: set once this process is on its way out (SIGTERM, or the exit hook running): a signal then
#: kills the cluster at once instead of unwinding again
_exiting = threading.Event()


def _stop_at_exit() -> None:
    _exiting.set()
    stop_local_ray()


def _on_signal(signum, frame):
    """SIGTERM: unwind the main thread with SystemExit(128 + signum), so the command cleans up
    and exits, with a watchdog that kills the cluster and exits if that takes more than
    SHUTDOWN_GRACE_S. SIGINT: KeyboardInterrupt, as Python's own handler (a command that catches
    it, like `fuseloc serve`, then exits; an interactive session goes on). Any signal once the
    process is exiting: kill the cluster now and exit."""
    code = 128 + signum
    if _exiting.is_set():
        _kill_now()
        os._exit(code)
    if signum == signal.SIGINT:
        raise KeyboardInterrupt
    _exiting.set()

    def watchdog():
        time.sleep(SHUTDOWN_GRACE_S)
        logger.warning("shutdown took more than %.0f s: killing the local Ray cluster", SHUTDOWN_GRACE_S)
        _kill_now()
        os._exit(code)

    threading.Thread(target=watchdog, name="fuseloc-shutdown-watchdog", daemon=True).start()
    logger.info("%s: stopping", signal.Signals(signum).name)
    raise SystemExit(code)

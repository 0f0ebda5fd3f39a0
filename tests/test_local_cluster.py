"""The local Ray cluster a `fuseloc` command starts (`jobs.ray_runtime.init_ray`): every process
of it listens on loopback only (except what Ray hard-codes, allow-listed below with the reason),
and SIGTERM or SIGINT of the command leaves none of its processes running.

Real commands in subprocesses, each in its own session (`start_new_session`) and with its own
Ray temp folder, so "the processes it started" is known without asking the product: every
process in the command's session, or whose command line names its Ray temp folder. Their
sockets are read with psutil (the kernel's /proc/net/tcp{,6} and udp{,6}).
"""
from __future__ import annotations

import ipaddress
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request

import psutil
import pytest
from test_codebook_store import CHUNK, make_codebook

from fuseloc.storage.codebook_store import CodebookStore

#: (process name prefix, why it may listen beyond loopback). Nothing else may.
ALLOWED_NON_LOOPBACK = {
    "ray::ServeReplica": "Ray Serve's inter-deployment gRPC server: ray/serve/_private/replica.py binds it to "
                         "[::]:0 unconditionally (Ray 2.61 has no option for it); it carries Ray's token "
                         "authentication interceptor (docs/deployment.md, 'The local Ray cluster')",
}

CLI = "import sys; from fuseloc.jobs.cli import main; sys.exit(main())"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def is_loopback(ip: str) -> bool:
    addr = ipaddress.ip_address(ip.split("%")[0])
    if isinstance(addr, ipaddress.IPv6Address) and addr.ipv4_mapped is not None:
        addr = addr.ipv4_mapped
    return addr.is_loopback


class Command:
    """A command in its own session with its own Ray temp folder; output collected by a thread."""

    def __init__(self, args: list[str], ray_tmp: str, cwd: str):
        env = {k: v for k, v in os.environ.items() if k not in ("RAY_ADDRESS", "FUSELOC_RAY_NODE_IP", "RAY_AUTH_MODE")}
        env.update(RAY_TMPDIR=ray_tmp, OMP_NUM_THREADS="1")
        self.ray_tmp = ray_tmp
        self.lines: list[str] = []
        self.proc = subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env,
                                     cwd=cwd, start_new_session=True)
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self):
        for line in self.proc.stdout:
            self.lines.append(line)

    def wait_for(self, text: str, timeout: float) -> None:
        deadline = time.time() + timeout
        while not any(text in line for line in self.lines):
            if self.proc.poll() is not None or time.time() > deadline:
                raise AssertionError(f"no {text!r} (exit {self.proc.poll()}):\n{''.join(self.lines[-40:])}")
            time.sleep(0.05)

    def started(self) -> list[psutil.Process]:
        """Live processes of the command: its session, or naming its Ray temp folder."""
        out = []
        for p in psutil.process_iter(["cmdline"]):
            if p.pid == os.getpid():
                continue
            try:
                if p.status() == psutil.STATUS_ZOMBIE:
                    continue
                if os.getsid(p.pid) == self.proc.pid or self.ray_tmp in " ".join(p.info["cmdline"] or []):
                    out.append(p)
            except (psutil.Error, ProcessLookupError):
                continue
        return out

    def kill_all(self):
        for p in self.started():
            try:
                p.kill()
            except psutil.Error:
                pass


def listening(proc: psutil.Process) -> list[tuple[str, int]]:
    """(ip, port) of the TCP sockets `proc` listens on and the UDP sockets it has bound."""
    try:
        conns = proc.net_connections(kind="inet")
    except psutil.Error:
        return []
    return [(c.laddr.ip, c.laddr.port) for c in conns
            if c.laddr and (c.status == psutil.CONN_LISTEN or (c.type == socket.SOCK_DGRAM and not c.raddr))]


def assert_none_left(cmd: Command, timeout: float = 20.0) -> None:
    deadline = time.time() + timeout
    while True:
        left = cmd.started()
        if not left or time.time() > deadline:
            break
        time.sleep(0.1)
    names = []
    for p in left:
        try:
            names.append(f"{p.pid} {p.name()}")
        except psutil.Error:
            continue
    assert not names, f"processes left after the command exited: {names}"


@pytest.fixture
def ray_tmp():
    path = tempfile.mkdtemp(prefix="fl-ray-")  # short: Ray's socket paths must fit 107 bytes
    yield path
    shutil.rmtree(path, ignore_errors=True)


def test_fuseloc_serve_listens_on_loopback_only_and_sigterm_stops_everything(tmp_path, ray_tmp):
    store = tmp_path / "store"
    CodebookStore(store).write_codebook(make_codebook(), chunk_points=CHUNK)
    port = free_port()
    cmd = Command([sys.executable, "-c", CLI, "serve", str(store), "--preset", "features-only", "--replicas", "1",
                   "--port", str(port)], ray_tmp, str(tmp_path))
    try:
        cmd.wait_for(f"at http://127.0.0.1:{port}", timeout=150)
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/healthz", timeout=30) as r:
            assert r.status == 200
        procs = cmd.started()
        names = {p.pid: p.name() for p in procs}
        assert any(n.startswith("gcs_server") for n in names.values()) and "raylet" in names.values()
        assert any(n.startswith("ray::ServeReplica") for n in names.values()), names
        seen, exposed = 0, []
        for p in procs:
            for ip, p_port in listening(p):
                seen += 1
                if is_loopback(ip):
                    continue
                if not any(names[p.pid].startswith(prefix) for prefix in ALLOWED_NON_LOOPBACK):
                    exposed.append(f"{names[p.pid]} (pid {p.pid}) on {ip}:{p_port}")
        assert seen >= 8  # GCS, raylet, agents, workers, driver, Serve controller, proxy, replica
        assert not exposed, f"listening beyond loopback: {exposed}"

        cmd.proc.send_signal(signal.SIGTERM)
        assert cmd.proc.wait(90) == 128 + signal.SIGTERM  # unwound (Serve shut down), not aborted
        assert_none_left(cmd)
    finally:
        cmd.kill_all()


DRIVER = """
import sys, time
from fuseloc.jobs.ray_runtime import init_ray, token_auth_enabled
init_ray(num_cpus=1)
import ray
print("TOKEN AUTH", token_auth_enabled(), flush=True)

@ray.remote
class Holder:
    def ping(self):
        return 1

holder = Holder.options(runtime_env={"env_vars": {"X": "1"}}).remote()  # a runtime env, as Serve uses
ray.get(holder.ping.remote())
print("READY", flush=True)
time.sleep(600)
"""


FLAKY_START = """
import ray
from fuseloc.jobs import ray_runtime
real, calls = ray.init, []

def init(*args, **kwargs):  # the first start fails as Ray's does when the raylet registers too late
    calls.append(1)
    if len(calls) == 1:
        raise Exception("The current node timed out during startup. This could happen because some of "
                        "the raylet failed to startup or the GCS has become overloaded.")
    return real(*args, **kwargs)

ray.init = init
resources = ray_runtime.init_ray(num_cpus=1)
print("STARTED", len(calls), resources.get("CPU"), flush=True)
print("ANSWER", ray.get(ray.remote(lambda: 42).remote()), flush=True)
"""


def test_a_local_start_that_times_out_is_retried_once(tmp_path, ray_tmp):
    """Ray gives a new node's raylet a fixed 30 s to register (on a loaded machine that can
    pass): the local cluster is started again, once, with a warning, and the command runs and
    leaves nothing behind. Ray's own failure is simulated (it cannot be provoked on purpose);
    the second start is a real one."""
    cmd = Command([sys.executable, "-c", FLAKY_START], ray_tmp, str(tmp_path))
    try:
        cmd.wait_for("ANSWER", timeout=120)
        assert cmd.proc.wait(60) == 0, "".join(cmd.lines[-40:])
        out = "".join(cmd.lines)
        assert "STARTED 2 1.0" in out and "ANSWER 42" in out, out[-2000:]
        assert "did not register within Ray's fixed startup wait" in out and "attempt 2 of 2" in out
        assert_none_left(cmd)
    finally:
        cmd.kill_all()


def test_sigint_of_a_command_with_a_local_cluster_stops_everything(tmp_path, ray_tmp):
    """The smallest command that starts the local cluster the way every job does (init_ray),
    with an actor in a runtime env; Ctrl-C (SIGINT) ends it with its whole cluster."""
    cmd = Command([sys.executable, "-c", DRIVER], ray_tmp, str(tmp_path))
    try:
        cmd.wait_for("READY", timeout=120)
        assert "TOKEN AUTH True\n" in cmd.lines  # Ray's token authentication is on
        assert len(cmd.started()) >= 5
        cmd.proc.send_signal(signal.SIGINT)
        rc = cmd.proc.wait(60)
        assert "KeyboardInterrupt" in "".join(cmd.lines), rc  # unwound like Ctrl-C, then stopped
        assert_none_left(cmd)
    finally:
        cmd.kill_all()

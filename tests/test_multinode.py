"""Losing a worker node: the map build, the batch job and the service on a real multi-node Ray cluster.

Real parts throughout: a head and two worker nodes, each its own raylet and object store on this
machine (`ray.cluster_utils.Cluster` in a process of its own, tests/multinode_cluster.py), the
jobs run as a user runs them, by drivers that join the cluster (tests/multinode_driver.py), real
fountain-P11 images (SIFT extracted by the map actors and the query actors themselves), the real
codebook store, and the service answering over HTTP on 127.0.0.1. A worker node is lost the hard
way: its raylet is SIGKILLed (its workers die with it) in the middle of the job.

- build and batch: the job finishes by itself on the surviving worker, and its output (every
  codebook array; every record and pose) equals the single-node run's, a driver of its own with a
  single-node Ray of 2 CPUs (the jobs' reference run, made once for the module).
- service: two replicas on the two workers; a client keeps sending requests through the node's
  death and its return (a new node with the same resources, as a cluster's autoscaler brings
  one); at most 1 % of the requests during the loss fail, and the service is back to two replicas
  on two nodes with no action on it. The times are printed (`-s`) and recorded as properties.

Why separate processes: Ray hosts one session per process, and the other test modules keep the
single-node `ray_session` in the pytest process for the whole run. This module never connects the
pytest process to Ray; the cluster, the drivers and the reference run are processes it starts and
stops (even when a test fails), with every Ray temp file under the module's temp folder.

What runs side by side, to keep the module short: the cluster and the reference run's own Ray
start while the fountain map is triangulated; a worker node that a test before has killed is
started again while the next test's driver starts (the driver waits until both workers are in
the cluster before its job or service starts, so the placement on two workers is the same).
"""
from __future__ import annotations

import json
import os
import queue
import shutil
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest
from multinode_cluster import PRESTART_ENV, WORKERS, environment
from multinode_driver import BUILD, FEATURE

from fuseloc.pipeline.matchers import MatcherConfig
from fuseloc.pipeline.triangulation import TriangulationConfig, triangulate_map
from fuseloc.storage.codebook_store import CodebookStore
from fuseloc.storage.colmap import read_model
from fuseloc.storage.manifest import load_manifest, save_manifest
from fuseloc.storage.poses import read_poses, write_poses
from fuseloc.storage.queries import read_query_list, write_query_list
from fuseloc.storage.records import read_records
from fuseloc.storage.strecha import import_strecha

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
OTHER_SCENE = "entry-P10/images/0001.jpg"  # a query of another scene: a failure record
JOB_TIMEOUT_S = 420
#: map actors and batch actors, by the class names Ray Data gives them
MAP_ACTORS = "MapWorker(MapBatches(ShardEncoder))"
BATCH_ACTORS = ("MapWorker(MapBatches(QueryFeatureActor))", "MapWorker(MapBatches(QueryLocalizerActor))")
MAX_FAILED_FRACTION = 0.01
pytestmark = pytest.mark.slow  # a few minutes: three Ray clusters, four jobs, a node lost three times
#: requests the service must see during a node loss, so that the 1 % bound means something (a
#: request in flight on the dying replica fails: about one per client, and there are two)
MIN_REQUESTS_DURING_LOSS = 300
#: requests that must have been answered after the recovery (all of them successfully)
MIN_REQUESTS_AFTER_RECOVERY = 30


# ----------------------------------------------------------------------------- processes


class Lines:
    """JSON lines of a child's stdout, read by a thread (so every wait has a timeout)."""

    def __init__(self, proc: subprocess.Popen, what: str):
        self.proc, self.what = proc, what
        self.queue: queue.Queue = queue.Queue()
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        for line in self.proc.stdout:
            line = line.strip()
            if line.startswith("{"):
                self.queue.put(json.loads(line))
        self.queue.put(None)  # end of output

    def next(self, timeout: float) -> dict:
        try:
            item = self.queue.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"{self.what}: no answer within {timeout:.0f} s") from None
        if item is None:
            raise AssertionError(f"{self.what} ended (exit code {self.proc.poll()})")
        return item


def _stop(proc: subprocess.Popen, timeout: float = 20) -> None:
    if proc.poll() is None:
        proc.terminate()
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=10)


def _leftovers(root: Path) -> list[psutil.Process]:
    """Processes whose command line names `root` or a path in it (Ray's processes carry their
    temp folder, the cluster process its root)."""
    found, mine, names = [], os.getpid(), (f"{root}{os.sep}", f"{root} ")
    for proc in psutil.process_iter(["cmdline"]):
        try:
            line = " ".join(proc.info["cmdline"] or ()) + " "
            if proc.pid != mine and any(n in line for n in names):
                found.append(proc)
        except psutil.Error:
            pass
    return found


def _kill_all(procs: list[psutil.Process]) -> None:
    for proc in procs:
        try:
            proc.kill()
        except psutil.Error:
            pass
    psutil.wait_procs(procs, timeout=10)


class MultiNodeCluster:
    """The cluster process (tests/multinode_cluster.py) and its commands.

    Ray gives a starting raylet 30 s to register with the GCS (a constant in ray._private.node);
    on a badly overloaded machine that can pass, so a cluster that does not come up is stopped
    and started once more in a fresh folder."""

    ATTEMPTS = 2

    def __init__(self):
        """Starts the cluster process and returns at once: the cluster comes up while the caller
        does other work; the first command (or `ready()`) waits for it."""
        self.roots: list[Path] = []
        self.address = None
        self.node_ids: dict[str, str] = {}
        self._pending: list[tuple[str, Callable[[dict], None] | None]] = []  # sent, answer not read yet
        self._start()

    def _start(self) -> None:
        # a short folder whatever pytest's base temp is: Ray's socket paths must stay under the
        # 107-byte limit of Unix sockets
        self.root = Path(tempfile.mkdtemp(prefix="fl-mn-"))
        self.roots.append(self.root)
        self.log = self.root / "cluster.log"
        self.started = time.monotonic()
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen([sys.executable, str(HERE / "multinode_cluster.py"), str(self.root)],
                                         cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=log, text=True)
        self.lines = Lines(self.proc, "the cluster process")

    def ready(self) -> None:
        while self.address is None:
            try:
                ready = self.lines.next(timeout=300)
            except AssertionError as e:
                self.close()
                if len(self.roots) >= self.ATTEMPTS:
                    raise AssertionError(f"{e}; its log: {self.log.read_text()[-3000:]}") from None
                self._start()
                continue
            self.address, self.node_ids = ready["address"], dict(ready["node_ids"])
            self.start_seconds = ready["seconds"]

    def send(self, on_answer: Callable[[dict], None] | None = None, **command) -> None:
        """Send a command without waiting for its answer (`on_answer` gets it, in `drain`: the
        cluster process answers in the order of the commands)."""
        self.ready()
        self.proc.stdin.write(json.dumps(command) + "\n")
        self.proc.stdin.flush()
        self._pending.append((str(command), on_answer))

    def drain(self, timeout: float = 120) -> None:
        """Wait for the answers of the commands sent and not answered yet."""
        while self._pending:
            what, on_answer = self._pending[0]
            answer = self.lines.next(timeout)
            self._pending.pop(0)
            assert answer.get("ok"), f"cluster command {what}: {answer.get('error')}"
            if on_answer is not None:
                on_answer(answer)

    def command(self, timeout: float = 120, **command) -> dict:
        self.drain()
        answers = []
        self.send(answers.append, **command)
        self.drain(timeout)
        return answers[0]

    def env(self) -> dict[str, str]:
        self.ready()
        return environment(self.root, self.address)

    def kill(self, name: str) -> dict:
        return self.command(cmd="kill", node=name)

    def add(self, name: str) -> dict:
        answer = self.command(cmd="add", node=name)
        self.node_ids[name] = answer["node_id"]
        return answer

    def alive(self) -> set[str]:
        return {n["name"] for n in self.command(cmd="nodes")["nodes"].values() if n["alive"] and n["name"]}

    def start_workers(self) -> Callable[[], None]:
        """Start again the workers that are not alive (a test before this one may have killed
        one) and return at once, with the function that waits until they are up (the next
        command waits for them as well)."""
        alive = self.alive()
        for name in WORKERS:
            if name not in alive:
                self.send(lambda answer, name=name: self.node_ids.__setitem__(name, answer["node_id"]),
                          cmd="add", node=name)
        return self.drain

    def actors(self, prefix: str = "") -> list[dict]:
        return self.command(cmd="actors", prefix=prefix)["actors"]

    def close(self) -> None:
        try:
            if self.proc.poll() is None:
                self.proc.stdin.write(json.dumps({"cmd": "shutdown"}) + "\n")
                self.proc.stdin.flush()
                self.proc.stdin.close()
                self.proc.wait(timeout=60)
        except (OSError, subprocess.TimeoutExpired, ValueError):
            pass
        _stop(self.proc)
        _kill_all(_leftovers(self.root))  # whatever of the cluster outlived its shutdown

    def leftovers(self) -> list[psutil.Process]:
        return [p for root in self.roots for p in _leftovers(root)]


class Driver:
    """A driver process: `multinode_driver.py WHAT SPEC` with its JSON lines and its log.

    With spec None, the driver starts (imports, Ray) at once and waits for its spec on stdin
    (`send_spec`): `multinode_driver.py jobs - RAY_TEMP`."""

    def __init__(self, what: str, spec: dict | None, env: dict, workdir: Path, local_temp: str | None = None):
        workdir.mkdir(parents=True, exist_ok=True)
        if spec is None:
            args = [what, "-", *([local_temp] if local_temp else [])]
        else:
            spec_path = workdir / f"{what}.json"
            spec_path.write_text(json.dumps(spec, default=str))
            args = [what, str(spec_path)]
        self.log = workdir / f"{what}.log"
        with open(self.log, "w") as log:
            self.proc = subprocess.Popen([sys.executable, str(HERE / "multinode_driver.py"), *args],
                                         cwd=ROOT, env=env, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                                         stderr=log, text=True)
        self.lines = Lines(self.proc, f"the {what} driver")

    def send_spec(self, spec: dict) -> None:
        self.proc.stdin.write(json.dumps(spec, default=str) + "\n")
        self.proc.stdin.flush()

    def tail(self) -> str:
        return self.log.read_text(errors="replace")[-4000:]

    def next(self, timeout: float) -> dict:
        try:
            return self.lines.next(timeout)
        except AssertionError as e:
            raise AssertionError(f"{e}; its log:\n{self.tail()}") from None

    def finish(self, timeout: float = JOB_TIMEOUT_S) -> list[dict]:
        """Wait for the driver to exit by itself; its JSON lines (fails with its log otherwise)."""
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.close()
            raise AssertionError(f"the driver did not finish within {timeout} s; its log:\n{self.tail()}") from None
        self.lines.thread.join(timeout=10)
        assert self.proc.returncode == 0, f"the driver failed (exit code {self.proc.returncode}):\n{self.tail()}"
        out = []
        while not self.lines.queue.empty():
            item = self.lines.queue.get()
            if item is not None:
                out.append(item)
        return out

    def close(self) -> None:
        try:
            self.proc.stdin.close()
        except OSError:
            pass
        _stop(self.proc)


def _wait_for(predicate, timeout: float, what: str, period: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(period)
    raise AssertionError(f"timed out after {timeout:.0f} s waiting for {what}")


def _kill_mid_job(cluster: MultiNodeCluster, driver: Driver, progress, total: int, actor_classes) -> dict:
    """Once the job has finished some of its `total` units (`progress()`) and its actors run on
    both workers, SIGKILL worker-a's raylet. Returns what was seen at that moment."""
    def ready():
        if driver.proc.poll() is not None:
            raise AssertionError(f"the driver ended before a node was killed:\n{driver.tail()}")
        done = progress()
        if done >= total:
            raise AssertionError(f"the job finished ({done} of {total}) before both workers ran its actors")
        if done < 1:
            return None
        alive = [a for a in cluster.actors("MapWorker") if a["state"] == "ALIVE"]
        nodes = {cls: {a["node"] for a in alive if a["class"] == cls} for cls in actor_classes}
        if all(set(WORKERS) <= n for n in nodes.values()):
            return {"done": done, "actor_nodes": {k: sorted(v) for k, v in nodes.items()}}
        return None

    seen = _wait_for(ready, JOB_TIMEOUT_S, "the job to run on both workers", period=0.1)
    killed = cluster.kill("worker-a")
    seen.update(killed)
    seen["done_after_kill"] = progress()
    return seen


# ----------------------------------------------------------------------------- fixtures


@pytest.fixture(scope="module")
def fountain(tmp_path_factory, strecha_root):
    """fountain-P11's database split triangulated with SIFT (the map the build encodes), and a
    query set for the batch job: all 11 fountain images plus one image of another scene."""
    out = tmp_path_factory.mktemp("multinode_data")
    manifest_path = import_strecha(strecha_root / "fountain-P11", out / "dataset")
    manifest = load_manifest(manifest_path).resolve()
    model = triangulate_map(manifest.images, manifest.model, FEATURE, MatcherConfig("mnn"), out / "maps",
                            config=TriangulationConfig())
    entries, truth = [], {}
    for remainder in range(3):  # each image is a query of one of the three splits
        m = load_manifest(import_strecha(strecha_root / "fountain-P11", out / f"split{remainder}",
                                         query_remainder=remainder)).resolve()
        entries += read_query_list(m.queries)
        truth.update(read_poses(m.ground_truth))
    entry = load_manifest(import_strecha(strecha_root / "entry-P10", out / "entry")).resolve()
    entries += [q for q in read_query_list(entry.queries) if q.name == OTHER_SCENE]
    truth[OTHER_SCENE] = read_poses(entry.ground_truth)[OTHER_SCENE]
    entries.sort(key=lambda q: q.name)
    assert len(entries) == 12
    batch_dir = out / "batch-queries"
    batch_dir.mkdir()
    batch_manifest = save_manifest(replace(manifest, queries=write_query_list(entries, batch_dir / "queries.txt"),
                                           ground_truth=write_poses(truth, batch_dir / "ground_truth.txt"),
                                           source=None), batch_dir)
    return {"out": out, "manifest": manifest, "model": model, "images": manifest.images,
            "num_images": read_model(model).num_images(),
            "batch_manifest": batch_manifest, "queries": entries}


class ReferenceRun:
    """The reference run's driver, started before the data it runs on is made: it starts its
    single-node Ray (2 CPUs) meanwhile, then waits for its jobs (`jobs -`). Its Ray starts beside
    the cluster and the triangulation; on a badly overloaded machine its raylet may miss Ray's
    30 s to register (as the cluster's may), so a driver whose Ray did not come up is replaced
    once by a fresh one."""

    ATTEMPTS = 2

    def __init__(self, out: Path):
        self.out, self.ray_dirs, self.driver = out, [], None
        self._start()

    def _start(self) -> None:
        # Ray's socket paths must stay under the 107-byte limit of Unix sockets, whatever
        # pytest's base temp folder is: the local cluster's files go to a short folder of their own
        ray_dir = Path(tempfile.mkdtemp(prefix="fl-ray-"))
        self.ray_dirs.append(ray_dir)
        env = {k: v for k, v in os.environ.items() if k != "RAY_ADDRESS"}
        env.update(RAY_TMPDIR=str(ray_dir), TMPDIR=str(ray_dir), **PRESTART_ENV)
        self.driver = Driver("jobs", None, env, self.out / f"driver{len(self.ray_dirs)}", local_temp=str(ray_dir / "ray"))

    def ready(self) -> Driver:
        """The driver, once its Ray is up."""
        while True:
            try:
                started = self.driver.next(timeout=300)
                assert started.get("kind") == "ray", started
                return self.driver
            except AssertionError:
                self.close()
                if len(self.ray_dirs) >= self.ATTEMPTS:
                    raise
                self._start()

    def close(self) -> None:
        self.driver.close()
        # the driver stops its Ray at exit; nothing may stay anyway
        _kill_all(_leftovers(self.out) + [p for d in self.ray_dirs for p in _leftovers(d)])


@pytest.fixture(scope="module")
def reference_driver(tmp_path_factory):
    """The reference run's driver (`ReferenceRun`), started first thing: its Ray comes up while
    the fountain map is triangulated."""
    run = ReferenceRun(tmp_path_factory.mktemp("multinode_single"))
    try:
        yield run
    finally:
        run.close()
        for d in run.ray_dirs:
            shutil.rmtree(d, ignore_errors=True)


@pytest.fixture(scope="module")
def single_node(reference_driver, fountain):
    """The reference: the build, then the batch job on its codebook, on a single-node Ray (2 CPUs)
    started by a driver of its own (the same configurations as the multi-node runs)."""
    driver, out = reference_driver.ready(), reference_driver.out
    store = out / "store"
    driver.send_spec({"jobs": [
        {"kind": "build", "model": fountain["model"], "images": fountain["images"], "store": store,
         "spill": out / "spill"},
        {"kind": "batch", "manifest": fountain["batch_manifest"], "codebook": store, "out": out / "batch"}]})
    build, batch = driver.finish()
    return {"store": store, "version": build["version"], "spill": out / "spill", "batch": out / "batch",
            "seconds": {"build": build["seconds"], "batch": batch["seconds"]}}


@pytest.fixture(scope="module")
def cluster():
    """Head + worker-a + worker-b, stopped at the end of the module whatever happened. Requested
    first by the tests: it comes up while the other fixtures make the data and the reference."""
    c = MultiNodeCluster()
    try:
        yield c
    finally:
        c.close()
    left = c.leftovers()
    for root in c.roots:
        shutil.rmtree(root, ignore_errors=True)
    assert not left, "processes of the cluster outlived it"


# ----------------------------------------------------------------------------- the jobs


def _markers(spill: Path) -> int:
    return len(list((spill / "shards").glob("*.done"))) if (spill / "shards").is_dir() else 0


def _assert_same_codebook(got_store: Path, got_version: str, want_store: Path, want_version: str) -> None:
    got = CodebookStore(got_store).open(got_version).verify().to_codebook()
    want = CodebookStore(want_store).open(want_version).verify().to_codebook()
    for name in ("point_ids", "xyz", "counts", "sums", "descriptors", "db_image_names", "db_global"):
        np.testing.assert_array_equal(getattr(got, name), getattr(want, name), err_msg=name)
    for state in ("global_state", "truncation_state"):
        a, b = getattr(got, state), getattr(want, state)
        assert sorted(a) == sorted(b), state
        for key in a:
            np.testing.assert_array_equal(a[key], b[key], err_msg=f"{state}[{key}]")
    for key in ("fusion", "num_observations", "local_features", "global_descriptor"):
        assert got.meta.get(key) == want.meta.get(key), key


def test_build_finishes_after_losing_a_worker_node_and_equals_the_single_node_build(
        cluster, reference_driver, fountain, single_node, tmp_path, record_property):
    workers_up = cluster.start_workers()
    spill, store = tmp_path / "spill", tmp_path / "store"
    num_shards = -(-fountain["num_images"] // BUILD.shard_images)
    assert num_shards == 7  # several shards per worker
    spec = {"wait_resources": list(WORKERS), "jobs": [
        {"kind": "build", "model": fountain["model"], "images": fountain["images"], "store": store, "spill": spill}]}
    driver = Driver("jobs", spec, cluster.env(), tmp_path / "driver")
    try:
        workers_up()
        seen = _kill_mid_job(cluster, driver, lambda: _markers(spill), num_shards, [MAP_ACTORS])
        (result,) = driver.finish()
    finally:
        driver.close()
    assert seen["done_after_kill"] < num_shards  # the node died in the middle of the map stage
    # the map actor of the lost node was restarted, on the survivor; every shard has its marker
    restarted = [a for a in cluster.actors(MAP_ACTORS) if a["restarts"] >= 1]
    assert restarted and all(a["node"] == "worker-b" for a in restarted), cluster.actors(MAP_ACTORS)
    assert _markers(spill) == num_shards
    attempts = sorted(p.name for p in (spill / "attempts").iterdir()) if (spill / "attempts").is_dir() else []
    _assert_same_codebook(store, result["version"], single_node["store"], single_node["version"])
    figures = {"cluster_start_seconds": round(cluster.start_seconds, 1),
               "build_seconds_multinode": round(result["seconds"], 1),
               "build_seconds_single_node": round(single_node["seconds"]["build"], 1),
               "shards_done_at_kill": seen["done"], "shard_attempts": attempts}
    for key, value in figures.items():
        record_property(key, value)
    print(f"\nmulti-node build with a node loss: {figures}")


def test_batch_finishes_after_losing_a_worker_node_and_equals_the_single_node_batch(
        cluster, reference_driver, fountain, single_node, tmp_path, record_property):
    workers_up = cluster.start_workers()
    out = tmp_path / "batch"
    parts = out / "parts"
    total = len(fountain["queries"])
    spec = {"wait_resources": list(WORKERS), "jobs": [
        {"kind": "batch", "manifest": fountain["batch_manifest"], "codebook": single_node["store"], "out": out}]}
    driver = Driver("jobs", spec, cluster.env(), tmp_path / "driver")
    try:
        workers_up()
        seen = _kill_mid_job(cluster, driver, lambda: len(list(parts.glob("part-*.parquet"))), total, BATCH_ACTORS)
        (result,) = driver.finish()
    finally:
        driver.close()
    assert seen["done_after_kill"] < total
    restarted = [a for a in cluster.actors("MapWorker(MapBatches(Query") if a["restarts"] >= 1]
    assert restarted and all(a["node"] == "worker-b" for a in restarted), cluster.actors("MapWorker")

    got = read_records(out / "records-heavy.parquet")
    want = read_records(single_node["batch"] / "records-heavy.parquet")
    assert [r.name for r in got] == [r.name for r in want] == [q.name for q in fountain["queries"]]
    for g, w in zip(got, want):
        assert (g.localized, g.num_matches, g.num_inliers, g.reason, g.variant) == (
            w.localized, w.num_matches, w.num_inliers, w.reason, w.variant), g.name
        assert g.info.get("retrieved") == w.info.get("retrieved"), g.name
        assert getattr(g, "score", None) == getattr(w, "score", None), g.name  # the pose verification's
        if w.localized:
            np.testing.assert_array_equal(g.cam_from_world.matrix(), w.cam_from_world.matrix(), err_msg=g.name)
    assert sum(r.localized for r in got) >= 10 and not got[[r.name for r in got].index(OTHER_SCENE)].localized
    assert (out / "results-heavy.txt").read_text() == (single_node["batch"] / "results-heavy.txt").read_text()
    def scores(path):  # the evaluation, without the paths of the files it read and the timings
        summary = {k: v for k, v in json.loads(path.read_text()).items() if k not in ("results", "records", "plots")}
        summary["record_stats"] = {k: v for k, v in summary["record_stats"].items() if not k.startswith("time")}
        return summary
    assert scores(out / "summary.json") == scores(single_node["batch"] / "summary.json")
    figures = {"batch_seconds_multinode": round(result["seconds"], 1),
               "batch_seconds_single_node": round(single_node["seconds"]["batch"], 1),
               "parts_done_at_kill": seen["done"]}
    for key, value in figures.items():
        record_property(key, value)
    print(f"\nmulti-node batch with a node loss: {figures}")


# ----------------------------------------------------------------------------- the service


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _query_bodies(store: Path, fountain) -> list[bytes]:
    """Precomputed-feature requests (safetensors bodies) of the fountain queries, extracted with
    the map's own QueryEncoder."""
    from fuseloc.pipeline.query_encoder import QueryEncoder
    from fuseloc.serving.codec import encode_safetensors
    from fuseloc.storage.codebooks import open_codebook
    from fuseloc.storage.images import read_image

    _, codebook = open_codebook(store)
    encoder = QueryEncoder.from_codebook(codebook)
    bodies = []
    for q in read_query_list(fountain["manifest"].queries):
        image = read_image(fountain["images"] / q.name)
        local = encoder.local(image)
        bodies.append(encode_safetensors(local, encoder.global_(image, local), q.camera, q.name))
    return bodies


class Status:
    """The serve driver's replica reports, kept as they arrive."""

    def __init__(self, driver: Driver):
        self.driver, self.history, self.latest = driver, [], None
        self.thread = threading.Thread(target=self._read, daemon=True)
        self.thread.start()

    def _read(self):
        while True:
            item = self.driver.lines.queue.get()
            if item is None:
                return
            if item.get("kind") == "status":
                self.latest = item
                self.history.append(item)

    def running(self) -> int:
        item = self.latest or {}
        return int((item.get("replicas") or {}).get("RUNNING", 0))

    def nodes(self) -> list[str]:
        return (self.latest or {}).get("replica_nodes", [])


def _client(url: str, bodies: list[bytes], stop: threading.Event, log: list) -> None:
    """Sends requests back to back until `stop`; logs (start, end, ok, status, the replica's
    own time) of each."""
    from fuseloc.serving.codec import features_content_type

    with httpx.Client(base_url=url, timeout=30.0) as http:
        i = 0
        while not stop.is_set():
            body = bodies[i % len(bodies)]
            i += 1
            t0 = time.time()
            try:
                r = http.post("/localize", content=body, headers={"content-type": features_content_type(body)})
                answer = r.json() if r.status_code == 200 else {}
                ok = answer.get("localized") is True
                status = r.status_code if ok else f"{r.status_code} {answer.get('reason') or r.text[:200]}"
                served = (answer.get("timings") or {}).get("total", float("nan"))
            except httpx.HTTPError as e:  # the connection failed: a failed request as well
                ok, status, served = False, type(e).__name__, float("nan")
            log.append((t0, time.time(), ok, status, served))


def test_service_keeps_answering_while_a_worker_node_dies_and_comes_back(
        cluster, reference_driver, fountain, single_node, tmp_path, record_property):
    from fuseloc.serving.config import ServeConfig

    workers_up = cluster.start_workers()
    port = _free_port()
    # pnp_budget_s: RANSAC's time budget, generous here: on a shared 2-core machine one replica
    # answering both clients may be starved of CPU, and a timed-out PnP would count as a failure
    config = ServeConfig(map=str(single_node["store"]), port=port, num_replicas=2, replica_cpus=0.5, extract=False,
                         health_check_period_s=1.0, health_check_timeout_s=10.0, poll_interval_s=2.0,
                         pnp_budget_s=30.0)
    driver = Driver("serve", {"config": config.to_dict(), "wait_resources": list(WORKERS)}, cluster.env(),
                    tmp_path / "serve")
    stop, log, clients = threading.Event(), [], []
    try:
        bodies = _query_bodies(single_node["store"], fountain)  # while the driver and a returning worker start
        workers_up()
        ready = driver.next(timeout=300)
        assert ready.get("ready"), ready
        status = Status(driver)
        _wait_for(lambda: status.running() == 2 and len(set(status.nodes())) == 2, 60,
                  "two RUNNING replicas on two nodes")
        assert set(status.nodes()) == {cluster.node_ids[n] for n in WORKERS}  # one replica per worker
        clients = [threading.Thread(target=_client, args=(ready["url"], bodies, stop, log), daemon=True)
                   for _ in range(2)]
        for t in clients:
            t.start()
        _wait_for(lambda: sum(1 for e in log if e[2]) >= 20, 120, "the service to answer before the node loss")
        before = len(log)

        killed = cluster.kill("worker-a")
        t_kill = killed["killed_at"]
        _wait_for(lambda: status.running() < 2, 60, "Serve to notice the lost replica")
        t_detected = status.latest["t"]
        # the service runs on one replica for a while: long enough for the loss to see at least
        # MIN_REQUESTS_DURING_LOSS requests, so that the 1 % bound means something
        _wait_for(lambda: sum(1 for e in log if e[0] >= t_kill) >= MIN_REQUESTS_DURING_LOSS, 300,
                  f"{MIN_REQUESTS_DURING_LOSS} requests on the surviving replica")
        added = cluster.add("worker-a")  # the node comes back: a new raylet with the same resources
        _wait_for(lambda: status.running() == 2 and cluster.node_ids["worker-a"] in status.nodes(), 180,
                  "the replica to come back on the returned node")
        t_recovered = status.latest["t"]
        # and keeps answering on both
        _wait_for(lambda: sum(1 for e in log if e[0] > t_recovered) >= MIN_REQUESTS_AFTER_RECOVERY, 120,
                  f"{MIN_REQUESTS_AFTER_RECOVERY} requests after the recovery")
    finally:
        stop.set()
        for t in clients:
            t.join(timeout=60)
        driver.close()

    # during the loss: every request in flight at some moment between the kill and the recovery
    during = [e for e in log if e[1] >= t_kill and e[0] <= t_recovered]
    failed = [e for e in during if not e[2]]
    after = [e for e in log if e[0] > t_recovered]
    successes = sorted(e[1] for e in log if e[2] and e[1] >= t_kill)
    gaps = np.diff([t_kill, *successes]) if successes else [float("inf")]
    figures = {
        "requests_before_loss": before,
        "requests_during_loss": len(during),
        "failed_during_loss": len(failed),
        "failed_fraction_during_loss": round(len(failed) / max(len(during), 1), 4),
        "failed_statuses": sorted({str(e[3]) for e in failed}),
        "seconds_kill_to_detected": round(t_detected - t_kill, 2),
        "seconds_node_back_to_two_replicas": round(t_recovered - added["added_at"], 2),
        "seconds_kill_to_two_replicas": round(t_recovered - t_kill, 2),
        "longest_gap_between_answers_s": round(float(np.max(gaps)), 2),
        "requests_per_s_during_loss": round(len(during) / max(t_recovered - t_kill, 1e-9), 1),
        "requests_after_recovery": len(after),
        "median_latency_s": round(float(np.median([e[1] - e[0] for e in log])), 3),
        "median_replica_seconds": round(float(np.nanmedian([e[4] for e in log])), 3),
    }
    for key, value in figures.items():
        record_property(key, value)
    print(f"\nservice through a node loss: {json.dumps(figures)}")
    assert len(during) >= MIN_REQUESTS_DURING_LOSS, figures
    assert len(failed) <= MAX_FAILED_FRACTION * len(during), figures
    # recovered: every request after it answered
    assert len(after) >= MIN_REQUESTS_AFTER_RECOVERY and all(e[2] for e in after), figures

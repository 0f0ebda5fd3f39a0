"""Faults and bad inputs of the distributed map build (issue 5's "Done when" faults items).

Real parts throughout: the session's real local Ray cluster (`ray_session`), real processes
killed with SIGKILL (a Ray Data map actor found among this cluster's processes, a driver
subprocess joined to the cluster), real fountain-P11 images and the real codebook store. The
ground truth is the in-memory reference builder and, on the synthetic path, numpy.
"""
from __future__ import annotations

import json
import logging
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import psutil
import pytest
import test_build_map
from test_build_map import _assert_equal_codebooks, _config, _numpy_sums, _reference

from fuseloc.core.errors import FuseLocError
from fuseloc.jobs.build import BuildConfig, SyntheticObservations
from fuseloc.jobs.build.spill import SpillDir
from fuseloc.jobs.build_map import (
    StoreMismatchError,
    build_from_observations,
    build_map,
)
from fuseloc.storage.codebook_store import CodebookStore
from fuseloc.storage.feature_store import FeatureStore

# the triangulated fountain map of the build tests (a module fixture, registered here too)
fountain = test_build_map.fountain

ROOT = Path(__file__).resolve().parents[1]


def _markers(spill_dir: Path) -> int:
    return len(list((spill_dir / "shards").glob("*.done"))) if (spill_dir / "shards").is_dir() else 0


def _map_workers() -> list[psutil.Process]:
    """This cluster's Ray Data map actors (workers are descendants of the test process, which
    started the cluster; Ray titles an actor's process `ray::MapWorker(...)`)."""
    found = []
    for proc in psutil.Process().children(recursive=True):
        try:
            if "MapWorker" in " ".join(proc.cmdline()):
                found.append(proc)
        except psutil.Error:
            pass
    return found


def _feature_dir_without(fountain, tmp_path: Path, left_out: list[str]) -> Path:
    """A copy of the map's FeatureStore lacking `left_out`: the actors extract those themselves."""
    source, target = FeatureStore(fountain["features"]), FeatureStore(tmp_path / "features")
    for name in sorted(im.name for im in fountain["rec"].images.values()):
        if name not in left_out:
            Path(target.path(name)).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy(source.path(name), target.path(name))
    return target.root


def test_killed_map_actor_is_restarted_and_the_codebook_is_unchanged(ray_session, fountain, tmp_path):
    # No stored features: the actor extracts SIFT itself, so a shard takes long enough to be
    # killed mid-build (one image per shard, one actor).
    config = _config(0.5, shard_images=1, fit_sample_images=2)
    spill_dir = tmp_path / "spill"
    killed: dict = {}

    def killer():
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and not killed:
            workers = _map_workers()
            if workers and _markers(spill_dir) >= 1:  # the actor is mid-build: one shard spilled
                killed["markers"] = _markers(spill_dir)
                killed["pid"] = workers[0].pid
                os.kill(workers[0].pid, signal.SIGKILL)
                return
            time.sleep(0.02)

    thread = threading.Thread(target=killer, daemon=True)
    thread.start()
    version = build_map(fountain["model"], fountain["images"], tmp_path / "store", config, feature_dir=None,
                        spill_dir=spill_dir, progress=False)
    thread.join(timeout=5)
    assert killed, "no map actor was found to kill"
    assert killed["markers"] < 7  # killed before the map stage finished
    assert not psutil.pid_exists(killed["pid"]) or psutil.Process(killed["pid"]).status() == psutil.STATUS_ZOMBIE
    record = json.loads((spill_dir / "build.json").read_text())
    assert record["version"] == version and all(SpillDir(spill_dir).shard_done(s) for s in range(7))
    reader = CodebookStore(tmp_path / "store").open(version).verify()
    _assert_equal_codebooks(reader.to_codebook(), _reference(fountain, reader))


_DRIVER = """
import sys
from fuseloc.jobs.build import BuildConfig, SyntheticObservations
from fuseloc.jobs.build_map import build_from_observations
source = SyntheticObservations(num_points=20000, observations_per_point=5, dim=8, seed=2, shard_observations=1000,
                               integer_values=True)
build_from_observations(source, sys.argv[1], BuildConfig(chunk_points=2048), sys.argv[2], progress=False)
"""


def test_killed_driver_leaves_the_published_version_and_a_rerun_resumes(ray_session, tmp_path):
    store_url, spill_dir = str(tmp_path / "store"), tmp_path / "spill"
    first = SyntheticObservations(num_points=500, observations_per_point=2, dim=8, seed=1, shard_observations=400,
                                  integer_values=True)
    v1 = build_from_observations(first, store_url, BuildConfig(chunk_points=256), tmp_path / "spill1", progress=False)

    # the driver joins this session's cluster; it is SIGKILLed once its first shards are spilled
    env = {**os.environ, "RAY_ADDRESS": ray_session.get_runtime_context().gcs_address}
    driver = subprocess.Popen([sys.executable, "-c", _DRIVER, store_url, str(spill_dir)], cwd=ROOT, env=env,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while _markers(spill_dir) < 1 and driver.poll() is None and time.monotonic() < deadline:
        time.sleep(0.01)
    assert driver.poll() is None, f"driver ended before it was killed: {driver.stderr.read().decode()[-2000:]}"
    driver.send_signal(signal.SIGKILL)
    driver.wait(timeout=30)
    time.sleep(1.0)  # tasks the dead driver had started are let finish or be cancelled
    assert _markers(spill_dir) < 100  # it died mid-map

    # the published version is intact and still the one readers get
    store = CodebookStore(store_url)
    assert store.versions() == [v1]
    reader = store.open().verify()
    assert reader.version == v1
    sums, counts = _numpy_sums(first)
    np.testing.assert_array_equal(reader.counts[...], counts)
    np.testing.assert_array_equal(reader.sums[...], sums.astype(np.float32))

    # the re-run resumes the killed build (finished shards are not redone) and publishes
    source = SyntheticObservations(num_points=20000, observations_per_point=5, dim=8, seed=2, shard_observations=1000,
                                   integer_values=True)
    config = BuildConfig(chunk_points=2048, keep_spill=True)  # keep_spill is not in the fingerprint
    v2 = build_from_observations(source, store_url, config, spill_dir, progress=False)
    record = SpillDir(spill_dir).read_record()
    assert record["map"]["skipped_shards"] >= 1 and record["map"]["shards"] + record["map"]["skipped_shards"] == 100
    assert store.versions() == [v1, v2] and store.open().version == v2
    sums, counts = _numpy_sums(source)
    reader = store.open(v2).verify()
    np.testing.assert_array_equal(reader.counts[...], counts)
    np.testing.assert_array_equal(reader.sums[...], sums.astype(np.float32))


def _images_with_a_bad_one(fountain, tmp_path: Path) -> tuple[Path, str]:
    """The database images (links) with one of them, not in the 2-image fit sample, corrupted."""
    names = sorted(im.name for im in fountain["rec"].images.values())
    bad = names[3]
    root = tmp_path / "images"
    for name in names:
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        if name == bad:
            (root / name).write_bytes(b"\xff\xd8 this is not a JPEG")
        else:
            os.symlink(Path(fountain["images"]) / name, root / name)
    return root, bad


def test_unreadable_image_fails_naming_it_or_is_skipped_when_asked(ray_session, fountain, tmp_path, caplog):
    images, bad = _images_with_a_bad_one(fountain, tmp_path)
    feature_dir = _feature_dir_without(fountain, tmp_path, [bad])  # so the actor reads its pixels
    store_url = tmp_path / "store"
    with pytest.raises(FuseLocError, match=f"cannot read image .*{Path(bad).name}"):
        build_map(fountain["model"], images, store_url, _config(0.5, fit_sample_images=2), feature_dir,
                  tmp_path / "spill-a", progress=False)
    assert CodebookStore(store_url).versions() == []

    config = _config(0.5, fit_sample_images=2, skip_bad_images=True)
    with caplog.at_level(logging.WARNING, logger="fuseloc.jobs.build_map"):
        version = build_map(fountain["model"], images, store_url, config, feature_dir, tmp_path / "spill-b",
                            progress=False)
    assert bad in caplog.text and "skip" in caplog.text
    reader = CodebookStore(store_url).open(version).verify()
    assert reader.meta["build"]["skipped_images"] == [bad]
    got = reader.to_codebook()
    rec = fountain["rec"]
    bad_image = next(im for im in rec.images.values() if im.name == bad)
    assert bad not in list(got.db_image_names) and len(got.db_image_names) == rec.num_images() - 1
    assert got.num_points == rec.num_points3D()
    total = sum(p.track.length() for p in rec.points3D.values())
    assert int(got.counts.sum()) == total - bad_image.num_points3D  # its observations left out, the rest kept


def test_store_of_another_dimension_or_feature_type_is_refused(ray_session, fountain, tmp_path):
    store_url = tmp_path / "store"
    small = {"num_points": 300, "observations_per_point": 2, "shard_observations": 300, "integer_values": True}
    v1 = build_from_observations(SyntheticObservations(dim=8, **small), store_url, BuildConfig(chunk_points=128),
                                 tmp_path / "s1", progress=False, meta={"local_features": {"name": "sift"}})
    with pytest.raises(StoreMismatchError, match="dimension 8 .*dimension 4"):
        build_from_observations(SyntheticObservations(dim=4, **small), store_url, BuildConfig(chunk_points=128),
                                tmp_path / "s2", progress=False)
    with pytest.raises(StoreMismatchError, match="holds sift features .*has aliked-n16 features"):
        build_from_observations(SyntheticObservations(dim=8, seed=5, **small), store_url,
                                BuildConfig(chunk_points=128), tmp_path / "s3", progress=False,
                                meta={"local_features": {"name": "aliked-n16"}})
    # the image path checks before the map stage: SIFT (128-D) into a store of 8-D descriptors
    with pytest.raises(StoreMismatchError, match="dimension 8.* sift features of dimension 128"):
        build_map(fountain["model"], fountain["images"], store_url, _config(0.5), fountain["features"],
                  tmp_path / "s4", progress=False)
    assert not (tmp_path / "s4" / "shards").exists() or _markers(tmp_path / "s4") == 0
    assert CodebookStore(store_url).versions() == [v1]

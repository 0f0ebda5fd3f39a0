"""Bad inputs and the retry bound of the distributed map build and update (issue 5's faults items).

Real parts throughout: real pycolmap reconstructions, a real fountain-P11 photograph for the
camera-size check, the session's real local Ray cluster (`ray_session`) whose task worker really
dies (os._exit) on one shard, the real spill folder and codebook store.

Unposed images are built in memory: pycolmap 4.2 cannot carry them in a model folder (writing
drops images of deregistered frames and refuses a registered frame without a pose; reading an
image without a frame fails as a corrupt model), so the checks `build_map` and `update_map` run
on the model they read (`check_build_model`, `check_new_images`) get the reconstruction directly.
"""
from __future__ import annotations

import os
import sys
import warnings
from dataclasses import dataclass

import numpy as np
import pycolmap
import pytest

from fuseloc.core.codebook import CodebookError
from fuseloc.core.errors import FuseLocError
from fuseloc.jobs.build import BuildConfig, SyntheticObservations
from fuseloc.jobs.build.spill import SpillDir, WorkerRetriesExceeded
from fuseloc.jobs.build_map import build_from_observations, check_build_model
from fuseloc.pipeline.map_update import MapUpdateError, check_new_images
from fuseloc.storage.codebook_store import CodebookStore
from fuseloc.storage.colmap import add_posed_image

# fountain-P11's photographs are 3072 x 2048
CAMERA = pycolmap.Camera(model="SIMPLE_PINHOLE", width=3072, height=2048, params=[2759.0, 1536.0, 1024.0])


def _posed(names: list[str]) -> pycolmap.Reconstruction:
    """Images on a line looking at one 3D point that every image observes (keypoint 0)."""
    rec = pycolmap.Reconstruction()
    ids = [add_posed_image(rec, name, CAMERA, pycolmap.Rigid3d(pycolmap.Rotation3d(), [0.2 * i, 0.0, 0.0]),
                           keypoints=np.array([[1536.0 - 110.4 * i, 1024.0]]))
           for i, name in enumerate(names)]
    track = pycolmap.Track()
    for image_id in ids:
        track.add_element(image_id, 0)
    rec.add_point3D(np.array([0.0, 0.0, 5.0]), track)
    return rec


def _unpose(rec: pycolmap.Reconstruction, name: str, how: str) -> None:
    image = rec.find_image_with_name(name)
    if how == "deregistered":  # its frame not registered (pycolmap also drops its observations)
        rec.deregister_frame(image.frame_id)
    else:  # registered, but its frame's pose reset
        rec.frame(image.frame_id).reset_pose()
    assert not rec.find_image_with_name(name).has_pose


def test_build_refuses_a_model_with_images_without_pose_naming_them():
    rec = _posed(["a.jpg", "b.jpg", "c.jpg", "d.jpg"])
    check_build_model(rec, "maps/model")  # a posed model passes
    _unpose(rec, "b.jpg", "deregistered")
    _unpose(rec, "d.jpg", "reset")
    with pytest.raises(CodebookError) as info:
        check_build_model(rec, "maps/model")
    message = str(info.value)
    assert isinstance(info.value, FuseLocError)
    assert "2 image(s) of maps/model have no pose: b.jpg, d.jpg" in message
    assert "a.jpg" not in message and "c.jpg" not in message

    empty = pycolmap.Reconstruction()
    add_posed_image(empty, "a.jpg", CAMERA, pycolmap.Rigid3d())
    with pytest.raises(CodebookError, match="maps/empty has no 3D points"):
        check_build_model(empty, "maps/empty")


def test_update_refuses_new_images_without_pose_naming_them(strecha_root):
    images_root = strecha_root / "fountain-P11" / "images"
    map_rec = _posed(["0000.jpg", "0003.jpg"])
    new = _posed(["0001.jpg", "0002.jpg", "0004.jpg"])
    assert check_new_images(map_rec, new, images_root) == ["0001.jpg", "0002.jpg", "0004.jpg"]  # posed: they join
    _unpose(new, "0002.jpg", "deregistered")
    _unpose(new, "0004.jpg", "reset")
    with pytest.raises(MapUpdateError) as info:
        check_new_images(map_rec, new, images_root)
    message = str(info.value)
    assert isinstance(info.value, FuseLocError)
    assert "2 image(s) cannot join the map" in message
    assert "'0002.jpg' has no pose" in message and "'0004.jpg' has no pose" in message
    assert "0001.jpg" not in message  # the posed image of the batch is not blamed


def test_shard_attempts_are_counted_per_run_and_bounded(tmp_path):
    spill = SpillDir(tmp_path / "spill")
    assert [spill.start_attempt(7, worker_retries=2) for _ in range(3)] == [1, 2, 3]
    assert spill.start_attempt(8, worker_retries=2) == 1  # per shard
    with pytest.raises(WorkerRetriesExceeded, match=r"shard 7 \(images x.jpg\): its worker died on each of its 3 attempt\(s\) "
                                                     r"\(worker_retries=2\)"):
        spill.start_attempt(7, worker_retries=2, what="images x.jpg")
    spill.reset_attempts()  # a re-run of the build starts with the whole budget
    assert spill.start_attempt(7, worker_retries=2) == 1


@dataclass(frozen=True)
class _CrashingObservations(SyntheticObservations):
    """Synthetic observations whose shard `crash_shard` kills the worker generating it (as an
    out-of-memory kill would), every time. Pickled by value into the Ray workers."""

    crash_shard: int = 0

    def shard(self, index):
        if index == self.crash_shard:
            os._exit(1)
        return super().shard(index)


def test_a_shard_whose_worker_always_dies_fails_after_worker_retries(ray_session, tmp_path):
    from ray import cloudpickle

    source = _CrashingObservations(num_points=200, observations_per_point=1, dim=4, seed=5, shard_observations=100,
                                   integer_values=True, crash_shard=1)
    spill = SpillDir(tmp_path / "spill")
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # the workers cannot import this test module
    try:
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            # worker_retries=0: Ray Data would re-run the task without end; the second start is refused
            with pytest.raises(WorkerRetriesExceeded,
                               match=r"shard 1: its worker died on each of its 1 attempt\(s\) \(worker_retries=0\)"):
                build_from_observations(source, tmp_path / "store", BuildConfig(chunk_points=128, worker_retries=0),
                                        spill.root, progress=False)
    finally:
        cloudpickle.unregister_pickle_by_value(sys.modules[__name__])
    # the retry bound is not passed as Ray Data's deprecated per-transform remote args
    assert not [w for w in caught if "ray_remote_args" in str(w.message)]
    attempts = sorted(p.name for p in (spill.root / "attempts").glob("shard-000001.*"))
    assert attempts == ["shard-000001.1", "shard-000001.2"]  # a death, then the refused restart
    assert spill.shard_done(1) is None and CodebookStore(tmp_path / "store").versions() == []

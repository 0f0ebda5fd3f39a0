"""Shared fixtures. Real data lives in ../shared (present in CI); missing data fails, never skips."""
from __future__ import annotations

import logging
import os
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED = Path(os.environ.get("FUSELOC_SHARED", ROOT.parent / "shared"))
STRECHA = SHARED / "data" / "strecha"
STRECHA_SCENES = ["fountain-P11", "entry-P10", "Herz-Jesus-P25"]

# Tests share two cores with Ray; keep torch from oversubscribing them.
os.environ.setdefault("OMP_NUM_THREADS", "2")


@pytest.fixture(scope="session")
def strecha_root() -> Path:
    if not (STRECHA / "README.md").is_file():
        pytest.fail(f"test data missing: {STRECHA} (set FUSELOC_SHARED to the shared folder)")
    return STRECHA


@pytest.fixture(scope="session")
def strecha_image(strecha_root) -> Path:
    """One real photograph (3072 x 2048)."""
    return strecha_root / "fountain-P11" / "images" / "0000.jpg"


@pytest.fixture(scope="module")
def one_torch_thread():
    """One intra-op torch thread for a module: on the shared 2-core CI machine two threads spin
    against the other jobs (measured: XFeat 0.11 s CPU per image with one thread, 0.99 s with two)."""
    import torch

    before = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(before)


@pytest.fixture(scope="session")
def ray_session(tmp_path_factory):
    """One real local Ray cluster for the whole test run (start-up costs ~4 s and ~2 GB), started
    the way the jobs start one (`init_ray`), with its temp files in the test's temp dir."""
    import ray

    from fuseloc.jobs.ray_runtime import init_ray

    init_ray(num_cpus=2, temp_dir=tmp_path_factory.mktemp("ray"), object_store_memory=1 << 30)
    yield ray
    ray.shutdown()


BUCKET = "fuseloc-test"
S3_ENV = ("AWS_ACCESS_KEY_ID", "AWS_SECRET_ACCESS_KEY", "AWS_DEFAULT_REGION", "AWS_ENDPOINT_URL")


@pytest.fixture(scope="session")
def s3_server():
    """A real S3 API (moto server, in-memory) on a free loopback port, with the environment
    pointing s3fs at it; restored afterwards. One per session: moto's backend is per process,
    so a second server in the same run would already hold the bucket."""
    from moto.server import ThreadedMotoServer

    logging.getLogger("werkzeug").setLevel(logging.WARNING)  # one log line per request otherwise
    server = ThreadedMotoServer(ip_address="127.0.0.1", port=0, verbose=False)
    server.start()
    host, port = server.get_host_and_port()
    endpoint = f"http://{host}:{port}"
    saved = {k: os.environ.get(k) for k in S3_ENV}
    os.environ.update(AWS_ACCESS_KEY_ID="fuseloc-test", AWS_SECRET_ACCESS_KEY="fuseloc-test",
                      AWS_DEFAULT_REGION="us-east-1", AWS_ENDPOINT_URL=endpoint)
    import s3fs

    fs = s3fs.S3FileSystem(skip_instance_cache=True)
    fs.mkdir(BUCKET)
    yield endpoint
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v
    server.stop()


#: `fuseloc run` flags of the small Strecha fountain run: SIFT at ~640 px (512 keypoints), VLAD-16
#: over the same SIFT descriptors (no published place-recognition weights can be had here)
FOUNTAIN_SIFT = ["--feature", "sift", "--max-keypoints", "512", "--resize-max", "640", "--vlad-clusters", "16"]


@pytest.fixture(scope="session")
def fountain_sift_run(strecha_root, tmp_path_factory):
    """Strecha fountain-P11 imported as a dataset (7 database images with ground-truth poses and
    no points, 4 held-out queries), then `fuseloc run --preset fuseloc-heavy` with FOUNTAIN_SIFT,
    once per session: {"manifest", "out", "code"}. Its folder holds the caches the run made (the
    features, the triangulated map, the VLAD vocabulary and database descriptors, the fused
    codebook), shared by tests/test_end_to_end.py (which checks the run and adds runs and stage
    commands to the folder) and tests/test_batch_eval.py (which localizes with the codebook and
    adds its queries' features to the feature store)."""
    from fuseloc.jobs.cli import main
    from fuseloc.storage.strecha import import_strecha

    manifest = import_strecha(strecha_root / "fountain-P11", tmp_path_factory.mktemp("fountain"))
    out = tmp_path_factory.mktemp("fountain_run")
    code = main(["run", str(manifest), "--preset", "fuseloc-heavy", "--out", str(out), *FOUNTAIN_SIFT, "--no-plots"])
    return {"manifest": manifest, "out": out, "code": code}


def manifest_with_queries(manifest, entries, out_dir, truth=None):
    """A copy of a dataset manifest in `out_dir` with the query list `entries` and their ground
    truth (`truth`: {name: cam_from_world}; None: the manifest's own, for those entries)."""
    from dataclasses import replace

    from fuseloc.storage.manifest import load_manifest, save_manifest
    from fuseloc.storage.poses import read_poses, write_poses
    from fuseloc.storage.queries import write_query_list

    m = load_manifest(manifest).resolve()
    if truth is None:
        own = read_poses(m.ground_truth)
        truth = {q.name: own[q.name] for q in entries}
    out_dir.mkdir(parents=True, exist_ok=True)
    m = replace(m, queries=write_query_list(entries, out_dir / "queries.txt"),
                ground_truth=write_poses(truth, out_dir / "ground_truth.txt"), source=None)
    return save_manifest(m, out_dir)

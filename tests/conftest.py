"""Shared fixtures. Real data lives in ../shared (present in CI); missing data fails, never skips."""
from __future__ import annotations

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

"""FAISS descriptor index: exactness of flat search, recall of the approximate kinds on real SIFT
descriptors (Strecha fountain-P11), and the kind/device selection. FAISS here is faiss-cpu, which
has no GPU: the GPU path is tested through its selection logic and the CPU fallback only."""
from __future__ import annotations

import faiss
import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from fuseloc.core.errors import (
    ConfigError,
    MissingDependencyError,
    ShapeError,
    UnknownNameError,
)
from fuseloc.core.features import FeatureConfig
from fuseloc.pipeline.features.registry import get_extractor
from fuseloc.pipeline.index import (
    INDEX_PRESETS,
    CoarseQuantizer,
    IndexConfig,
    build_index,
    resolve_device,
    resolve_kind,
    resolve_nlist,
)
from fuseloc.storage.images import read_image


@pytest.fixture(scope="module")
def sift(strecha_root):
    """(database `[P x 128]` float16, queries `[Q x 128]` float32): database images 0 and 2 and
    query image 1 of fountain-P11."""
    extractor = get_extractor(FeatureConfig(name="sift", max_keypoints=2048, resize_max=800))
    images = strecha_root / "fountain-P11" / "images"
    db = np.concatenate([extractor.extract(read_image(images / f"{i:04d}.jpg")).descriptors for i in (0, 2)])
    queries = extractor.extract(read_image(images / "0001.jpg")).descriptors
    return db.astype(np.float16), queries.astype(np.float32)


def brute_force(db: np.ndarray, queries: np.ndarray, k: int):
    x, q = db.astype(np.float64), queries.astype(np.float64)
    d2 = (q**2).sum(1)[:, None] - 2 * q @ x.T + (x**2).sum(1)[None]
    ids = np.argpartition(d2, k, axis=1)[:, :k]
    ids = np.take_along_axis(ids, np.argsort(np.take_along_axis(d2, ids, axis=1), axis=1), axis=1)
    return np.take_along_axis(d2, ids, axis=1), ids


def test_flat_equals_brute_force(sift):
    db, queries = sift
    index = build_index(db, IndexConfig(kind="flat"))
    assert index.kind == "flat" and index.device == "cpu" and len(index) == len(db)
    dist, ids = index.search(queries, 2)
    ref_dist, ref_ids = brute_force(db, queries, 2)
    assert dist.dtype == np.float32 and ids.dtype == np.int64 and ids.shape == (len(queries), 2)
    np.testing.assert_allclose(dist, ref_dist, atol=1e-4)
    # Ids agree except where two database descriptors are (nearly) equidistant.
    tie = np.isclose(ref_dist[:, 0], ref_dist[:, 1], atol=1e-5)
    assert np.array_equal(ids[~tie, 0], ref_ids[~tie, 0])
    assert tie.mean() < 0.05


# Settings that really approximate on this small sample (4k points, nlist 105: nprobe 32 would
# scan a third of it); measured recall 0.98, 0.98, 0.99, 0.80.
@pytest.mark.parametrize("kind,options,floor", [
    ("ivf-flat", {"nprobe": 8}, 0.95),
    ("ivf-fp16", {"nprobe": 8}, 0.95),
    ("hnsw", {"hnsw_m": 16, "ef_search": 16}, 0.95),
    ("ivf-pq", {"nprobe": 16, "pq_m": 16, "pq_nbits": 6}, 0.7),
])
def test_approximate_recall_against_flat(sift, kind, options, floor):
    db, queries = sift
    _, exact = build_index(db, IndexConfig(kind="flat")).search(queries, 1)
    index = build_index(db, IndexConfig(kind=kind, **options))
    assert index.kind == kind
    _, ids = index.search(queries, 1)
    recall = float((ids[:, 0] == exact[:, 0]).mean())
    assert recall > floor, (kind, recall)


@pytest.mark.parametrize("kind", ["ivf-flat", "ivf-fp16", "ivf-pq"])
@pytest.mark.parametrize("nprobe", [1, 3, 20])
def test_ivf_coarse_assignment_matches_faiss(sift, kind, nprobe, monkeypatch):
    """The BLAS coarse assignment gives FAISS's own IVF search result: same cells, so the same
    neighbours and distances (argmin passes up to 16 probes, a partition above; small blocks)."""
    db, queries = sift
    index = build_index(db, IndexConfig(kind=kind, nprobe=nprobe, pq_m=16))
    monkeypatch.setattr(CoarseQuantizer, "MAX_BLOCK", 105 * 100)  # ~100 queries per block
    calls = []
    assign = CoarseQuantizer.assign
    monkeypatch.setattr(CoarseQuantizer, "assign", lambda self, *a: calls.append(a[1]) or assign(self, *a))
    dist, ids = index.search(queries, 2)
    assert calls == [nprobe]  # the search went through the BLAS assignment
    ref_dist, ref_ids = index._index.search(queries, 2)  # FAISS's quantizer
    assert (ids == ref_ids).mean() > 0.999
    np.testing.assert_allclose(dist, ref_dist, rtol=1e-4, atol=1e-3)
    cells, cell_dist = index._coarse.assign(queries, nprobe)
    ref_cell_dist, ref_cells = index._index.quantizer.search(queries, nprobe)
    assert (cells == ref_cells).mean() > 0.999
    np.testing.assert_allclose(cell_dist, ref_cell_dist, rtol=1e-4, atol=1e-3)
    index.set_search_parameters(nprobe=10_000)  # more probes than cells: every cell, exact
    _, exact = build_index(db, IndexConfig(kind="flat")).search(queries, 1)
    if kind != "ivf-pq":  # PQ codes are lossy: every cell visited is still not exact
        assert (index.search(queries, 1)[1] == exact).mean() > 0.999
    with pytest.raises(ConfigError, match="nprobe must be >= 1"):
        index.set_search_parameters(nprobe=0)


def test_fp16_codes_hold_a_float16_codebook_exactly(sift):
    """The default approximate kind: on a float16 codebook ivf-fp16 finds ivf-flat's neighbours
    at ivf-flat's distances (its codes are the vectors, not residuals)."""
    db, queries = sift
    flat_dist, flat_ids = build_index(db, IndexConfig(kind="ivf-flat", nprobe=4)).search(queries, 2)
    dist, ids = build_index(db, IndexConfig(kind="ivf-fp16", nprobe=4)).search(queries, 2)
    assert (ids == flat_ids).mean() > 0.9995
    np.testing.assert_allclose(dist, flat_dist, rtol=1e-6, atol=1e-6)


def test_kind_selection():
    auto = IndexConfig(kind="auto", auto_flat_max=1000)
    assert resolve_kind(auto, 1000) == "flat"
    assert resolve_kind(auto, 1001) == "ivf-fp16"
    assert resolve_kind(IndexConfig(kind="auto", auto_flat_max=10, auto_approximate="hnsw"), 11) == "hnsw"
    assert resolve_kind(IndexConfig(kind="ivf-pq"), 5) == "ivf-pq"
    assert resolve_nlist(IndexConfig(), 1_000_000) == 4000
    assert resolve_nlist(IndexConfig(nlist=1000), 3900) == 100  # >= 39 training points per cell
    x = np.random.default_rng(0).standard_normal((3000, 16)).astype(np.float32)
    assert build_index(x, IndexConfig(kind="auto", auto_flat_max=2999)).kind == "ivf-fp16"
    assert build_index(x, IndexConfig(kind="auto", auto_flat_max=3000)).kind == "flat"
    assert build_index(x[:20], IndexConfig(kind="ivf-flat")).kind == "flat"  # too few to train
    assert set(INDEX_PRESETS) >= {"auto", "exact", "ivf", "hnsw"}


def test_device_selection_and_cpu_fallback():
    gpu_kinds = ("flat", "ivf-flat", "ivf-fp16", "ivf-pq")
    for kind in gpu_kinds:
        assert resolve_device(IndexConfig(device="auto"), kind, num_gpus=1) == "cuda"
        assert resolve_device(IndexConfig(device="cuda"), kind, num_gpus=2) == "cuda"
        assert resolve_device(IndexConfig(device="cpu"), kind, num_gpus=1) == "cpu"
        assert resolve_device(IndexConfig(device="auto"), kind, num_gpus=0) == "cpu"
    assert resolve_device(IndexConfig(device="auto"), "hnsw", num_gpus=1) == "cpu"  # no GPU HNSW
    with pytest.raises(MissingDependencyError, match="no GPU"):
        resolve_device(IndexConfig(device="cuda"), "flat", num_gpus=0)
    # On this machine (faiss-cpu): auto falls back, an explicit cuda request fails clearly.
    assert faiss.get_num_gpus() == 0
    x = np.random.default_rng(0).standard_normal((100, 8)).astype(np.float32)
    assert build_index(x, IndexConfig(device="auto")).device == "cpu"
    with pytest.raises(MissingDependencyError):
        build_index(x, IndexConfig(device="cuda"))


def test_threads_and_edge_cases():
    x = np.random.default_rng(0).standard_normal((50, 8)).astype(np.float16)
    before = faiss.omp_get_max_threads()
    try:
        with threadpool_limits(limits=2, user_api="blas"):  # restores numpy's BLAS threads on exit
            index = build_index(x, IndexConfig(kind="flat", num_threads=1))
            assert faiss.omp_get_max_threads() == 1
            assert {i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"} == {1}
    finally:
        faiss.omp_set_num_threads(before)
    dist, ids = index.search(x[:3].astype(np.float32), 60)  # more neighbours than points
    assert (ids[:, :50] >= 0).all() and (ids[:, 50:] == -1).all() and np.isinf(dist[:, 50:]).all()
    assert ids[0, 0] == 0 and dist[0, 0] == pytest.approx(0, abs=1e-5)
    assert index.search(np.zeros((0, 8), np.float32), 2)[1].shape == (0, 2)
    with pytest.raises(ShapeError, match=r"\[N x 8\]"):
        index.search(np.zeros((2, 9), np.float32), 1)
    with pytest.raises(ShapeError, match="NaN"):
        index.search(np.full((2, 8), np.nan, np.float32), 1)
    with pytest.raises(ShapeError, match="NaN"):
        build_index(np.full((5, 8), np.inf, np.float32))
    with pytest.raises(ShapeError, match="pq_m"):
        build_index(np.zeros((100, 10), np.float32), IndexConfig(kind="ivf-pq", pq_m=4))
    with pytest.raises(UnknownNameError):
        IndexConfig(kind="lsh")
    with pytest.raises(ConfigError):
        IndexConfig(nprobe=0)

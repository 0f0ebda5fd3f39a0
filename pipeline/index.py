"""Nearest-neighbour index over codebook descriptors (FAISS), exact or approximate, CPU or GPU.

The codebook stores one descriptor per map point (`[P x D]`, float16 on disk); localization
searches each query keypoint's fused descriptor in it (L2). Small maps get exact (flat) search;
large ones an inverted file. `auto` picks by size. Distances are squared L2, as FAISS returns.

Default approximate parameters come from `bench/index_recall.py` on real SIFT descriptors of the
Strecha scenes (127k database x 5k query descriptors, table in that script's docstring): IVF
with nprobe = 32 finds the exact nearest neighbour for 98.5% of the queries (both of the two
nearest, which the ratio test needs, for 96%) about 12x faster than flat; nprobe = 16 drops to
95.5% / 90%. HNSW (M = 32, efSearch = 32) reaches 98.8% at a similar speed but has no GPU
version; IVF-PQ (32 bytes a vector) stays near 82-84% and is only for maps that do not fit.
`bench/index_localization.py` confirms them where it counts: at 1M points (synthetic, real-SIFT
structure, fp16) IVF nprobe = 32 searches 17x (flat codes) / 13-28x (fp16 codes) faster than
flat (descriptor recall 0.95), and on the real city-small and Strecha codebooks it localizes
exactly as many queries as flat.
"""
from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import numpy as np
from threadpoolctl import threadpool_limits

from ..core.errors import (
    ConfigError,
    MissingDependencyError,
    ShapeError,
    UnknownNameError,
)
from ..core.shapes import check_finite

logger = logging.getLogger(__name__)

INDEX_KINDS = ("flat", "ivf-flat", "ivf-fp16", "hnsw", "ivf-pq", "auto")
DEVICES = ("cpu", "cuda", "auto")
# HNSW has no FAISS GPU implementation: it stays on the CPU even when a GPU is asked for.
_GPU_KINDS = ("flat", "ivf-flat", "ivf-fp16", "ivf-pq")


@dataclass(frozen=True)
class IndexConfig:
    """How to index the codebook descriptors.

    kind: "flat" (exact), "ivf-flat", "ivf-fp16" (IVF with float16 codes), "hnsw", "ivf-pq",
        or "auto": flat up to `auto_flat_max` points, `auto_approximate` above. The switch is at
        10^4 points: on the rendered city (25k points) IVF visiting 32 cells localizes exactly
        the queries flat search does, searching ~10x faster (bench/index_localization.py).
        The approximate default stores float16 codes: codebooks are float16 already, so the
        codes are the codebook exactly (neighbours and distances equal ivf-flat's),
        in half the memory, and FAISS's fp16 scan is faster (light query search 4.3 -> 3.3 ms,
        bench/query_speed.py).
    nlist: IVF cells; None = 4 * sqrt(P) (FAISS's rule of thumb), capped so every cell gets
        at least 39 training points. nprobe: cells visited per query.
    hnsw_m / ef_construction / ef_search: HNSW graph degree and beam widths.
    pq_m / pq_nbits: product-quantizer sub-vectors (must divide D) and bits per code.
    max_train: most points used to train IVF centroids (a seeded random sample).
    device: "cpu", "cuda" (error if FAISS has no GPU), "auto" (GPU when FAISS has one).
    gpu_fp16: on the GPU, store flat/IVF vectors as float16 (halves memory, as in the paper).
    num_threads: FAISS OpenMP threads and numpy's BLAS threads (the CPU IVF's coarse
        assignment), both process-wide, set when the index is built (None: leave them as they
        are, all cores by default).
    """

    kind: str = "auto"
    auto_flat_max: int = 10_000
    auto_approximate: str = "ivf-fp16"
    nlist: int | None = None
    nprobe: int = 32
    hnsw_m: int = 32
    ef_construction: int = 64
    ef_search: int = 32
    pq_m: int = 32
    pq_nbits: int = 8
    max_train: int = 200_000
    seed: int = 0
    device: str = "auto"
    gpu_id: int = 0
    gpu_fp16: bool = True
    num_threads: int | None = None

    def __post_init__(self):
        if self.kind not in INDEX_KINDS:
            raise UnknownNameError("index kind", self.kind, INDEX_KINDS)
        if self.auto_approximate not in INDEX_KINDS[:-1] or self.auto_approximate == "flat":
            raise UnknownNameError("approximate index kind", self.auto_approximate, INDEX_KINDS[1:-1])
        if self.device not in DEVICES:
            raise UnknownNameError("index device", self.device, DEVICES)
        for name in ("nprobe", "hnsw_m", "ef_construction", "ef_search", "pq_m", "pq_nbits", "max_train"):
            if getattr(self, name) < 1:
                raise ConfigError(f"IndexConfig.{name} must be >= 1, got {getattr(self, name)}")


#: Named configurations (CLI/service `--index PRESET`).
INDEX_PRESETS: dict[str, IndexConfig] = {
    "auto": IndexConfig(),
    "exact": IndexConfig(kind="flat"),
    "ivf": IndexConfig(kind="ivf-flat"),
    "ivf-fp16": IndexConfig(kind="ivf-fp16"),
    "hnsw": IndexConfig(kind="hnsw"),
    "ivf-pq": IndexConfig(kind="ivf-pq"),
}


def _faiss():
    try:
        import faiss
    except ImportError as e:  # pragma: no cover - faiss is a hard dependency
        raise MissingDependencyError("FAISS is required: pip install faiss-cpu (or faiss-gpu)") from e
    return faiss


def resolve_kind(config: IndexConfig, num_points: int) -> str:
    """The concrete index kind for a map of `num_points` descriptors."""
    if config.kind != "auto":
        return config.kind
    return "flat" if num_points <= config.auto_flat_max else config.auto_approximate


def resolve_device(config: IndexConfig, kind: str, num_gpus: int) -> str:
    """"cpu" or "cuda" given how many GPUs FAISS sees (`faiss.get_num_gpus()`)."""
    if config.device == "cpu":
        return "cpu"
    if config.device == "cuda" and num_gpus == 0:
        raise MissingDependencyError(
            "IndexConfig(device='cuda') but FAISS sees no GPU: install faiss-gpu on a CUDA "
            "machine, or use device='auto'/'cpu'"
        )
    if num_gpus == 0:
        return "cpu"  # auto: CPU fallback
    if kind not in _GPU_KINDS:
        logger.info("FAISS has no GPU %s index; it stays on the CPU", kind)
        return "cpu"
    return "cuda"


def resolve_nlist(config: IndexConfig, num_points: int) -> int:
    """IVF cell count: configured or 4 sqrt(P), never more than P / 39 (FAISS's minimum of
    training points per centroid) and at least 1."""
    nlist = config.nlist if config.nlist is not None else int(round(4 * math.sqrt(num_points)))
    return max(1, min(nlist, num_points // 39))


class DescriptorIndex:
    """A built index. `search(queries [N x D] float32, k) -> (distances [N x k] float32,
    ids [N x k] int64)`, nearest first; distances are squared L2; ids are rows of the
    indexed descriptors, -1 (distance inf) where fewer than k results exist."""

    def __init__(self, index, kind: str, device: str, dim: int, size: int, config: IndexConfig,
                 gpu_resources=None):
        self._index = index
        self._gpu_resources = gpu_resources
        self.kind, self.device, self.dim, self.size, self.config = kind, device, dim, size, config
        self._coarse = CoarseQuantizer.of(index) if device == "cpu" and kind.startswith("ivf") else None

    def __len__(self) -> int:
        return self.size

    def __repr__(self) -> str:
        return f"DescriptorIndex(kind={self.kind!r}, device={self.device!r}, size={self.size}, dim={self.dim})"

    def set_search_parameters(self, nprobe: int | None = None, ef_search: int | None = None) -> None:
        """Change the speed/recall trade-off without rebuilding: IVF cells visited (`nprobe`),
        HNSW beam width (`ef_search`); ignored by kinds that lack the parameter. Not thread-safe
        against a concurrent `search` (FAISS reads nprobe twice per call): set, then search."""
        for name, value in (("nprobe", nprobe), ("ef_search", ef_search)):
            if value is not None and value < 1:
                raise ConfigError(f"{name} must be >= 1, got {value}")
        faiss = _faiss()
        space = faiss.GpuParameterSpace() if self.device == "cuda" else faiss.ParameterSpace()
        if nprobe is not None and self.kind.startswith("ivf"):
            nlist = faiss.extract_index_ivf(self._index).nlist if self.device == "cpu" else self._index.nlist
            space.set_index_parameter(self._index, "nprobe", min(int(nprobe), nlist))
        if ef_search is not None and self.kind == "hnsw":
            space.set_index_parameter(self._index, "efSearch", int(ef_search))

    def search(self, queries: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        queries = np.asarray(queries)
        if queries.ndim != 2 or queries.shape[1] != self.dim:
            raise ShapeError(f"queries: expected [N x {self.dim}], got {list(queries.shape)}")
        check_finite("queries", queries)
        if k < 1:
            raise ConfigError(f"k must be >= 1, got {k}")
        n = len(queries)
        if n == 0 or self.size == 0:
            return np.full((n, k), np.inf, np.float32), np.full((n, k), -1, np.int64)
        if self.config.num_threads is not None:
            _faiss().omp_set_num_threads(self.config.num_threads)
        queries = np.ascontiguousarray(queries, dtype=np.float32)
        if self._coarse is not None:
            nprobe = self._index.nprobe
            dist, ids = self._index.search_preassigned(queries, k, *self._coarse.assign(queries, nprobe))
        else:
            dist, ids = self._index.search(queries, k)
        dist = np.where(ids < 0, np.inf, dist).astype(np.float32, copy=False)
        return dist, ids.astype(np.int64, copy=False)


class CoarseQuantizer:
    """The IVF cells of a query batch by one BLAS product, for FAISS's `search_preassigned`.

    FAISS's flat quantizer ranks the centroids of 1,024 query descriptors against 256 cells in
    ~2.5 ms on one core of the development machine; the same product through numpy's sgemm plus
    an argmin per probe takes ~0.7 ms, the largest part of a light query's search at small
    nprobe (bench/query_speed.py). Cells and distances are those FAISS would pick (ties aside).

    centroids_t: `[D x C]` float32; centroid_norms: `[C]` squared norms.
    """

    #: Most float32 entries of the query-to-centroid distance block held at once (64 MB).
    MAX_BLOCK = 1 << 24

    def __init__(self, centroids: np.ndarray):
        centroids = np.asarray(centroids, np.float32)
        self.centroids_t = np.ascontiguousarray(centroids.T)
        self.centroid_norms = (centroids.astype(np.float64) ** 2).sum(1).astype(np.float32)

    @classmethod
    def of(cls, index) -> "CoarseQuantizer":
        """The quantizer of a trained FAISS IVF index (its centroids copied out)."""
        return cls(index.quantizer.reconstruct_n(0, index.nlist))

    def assign(self, queries: np.ndarray, nprobe: int) -> tuple[np.ndarray, np.ndarray]:
        """queries `[N x D]` float32 -> (cells `[N x nprobe]` int64, squared L2 distances to
        them `[N x nprobe]` float32), nearest first."""
        n, num_cells = len(queries), len(self.centroid_norms)
        nprobe = min(nprobe, num_cells)
        cells, dist = np.empty((n, nprobe), np.int64), np.empty((n, nprobe), np.float32)
        step = max(1, self.MAX_BLOCK // num_cells)
        for lo in range(0, n, step):
            block = slice(lo, lo + step)
            q = queries[block]
            d = q @ self.centroids_t  # [n x C]: |c|^2 - 2 q.c (without |q|^2), in place
            d *= -2
            d += self.centroid_norms
            rows = np.arange(len(q))
            # numpy's row-wise argpartition is slow (~4-7 ms for 1,024 x 256-638): up to 16
            # probes, one argmin pass per probe is faster (0.4 ms for 2, 2-4 ms for 16)
            if nprobe <= 16:
                for j in range(nprobe):
                    c = d.argmin(1)
                    cells[block, j], dist[block, j] = c, d[rows, c]
                    d[rows, c] = np.inf
            else:
                part = np.argpartition(d, nprobe - 1, axis=1)[:, :nprobe]
                part_d = np.take_along_axis(d, part, 1)
                order = np.argsort(part_d, axis=1)
                cells[block] = np.take_along_axis(part, order, 1)
                dist[block] = np.take_along_axis(part_d, order, 1)
            dist[block] += (q * q).sum(1, keepdims=True)
        return cells, np.maximum(dist, 0)


def _build_cpu(faiss, kind: str, x: np.ndarray, config: IndexConfig):
    p, d = x.shape
    if kind == "flat":
        index = faiss.IndexFlatL2(d)
    elif kind == "hnsw":
        index = faiss.IndexHNSWFlat(d, config.hnsw_m)
        index.hnsw.efConstruction = config.ef_construction
        index.hnsw.efSearch = config.ef_search
    else:
        nlist = resolve_nlist(config, p)
        quantizer = faiss.IndexFlatL2(d)
        if kind == "ivf-flat":
            index = faiss.IndexIVFFlat(quantizer, d, nlist, faiss.METRIC_L2)
        elif kind == "ivf-fp16":
            # by_residual=False: the codes are the (float16) vectors themselves, not their
            # offsets from the centroid, so a float16 codebook is stored exactly.
            index = faiss.IndexIVFScalarQuantizer(
                quantizer, d, nlist, faiss.ScalarQuantizer.QT_fp16, faiss.METRIC_L2, False
            )
        else:  # ivf-pq
            if d % config.pq_m:
                raise ShapeError(f"ivf-pq: pq_m={config.pq_m} must divide the descriptor dimension {d}")
            index = faiss.IndexIVFPQ(quantizer, d, nlist, config.pq_m, config.pq_nbits)
        index.cp.seed = config.seed
        # PQ also trains 2^nbits centroids per sub-quantizer: at least 39 * 256 samples are wanted.
        n_train = min(p, max(config.max_train, 39 * nlist))
        rng = np.random.default_rng(config.seed)
        sample = x if n_train >= p else x[np.sort(rng.choice(p, n_train, replace=False))]
        index.train(sample)
        index.nprobe = min(config.nprobe, nlist)  # FAISS's wrapper keeps the quantizer alive
    index.add(x)
    return index


def _to_gpu(faiss, index, config: IndexConfig):
    res = faiss.StandardGpuResources()
    options = faiss.GpuClonerOptions()
    options.useFloat16 = config.gpu_fp16
    # The resources (the GPU memory pool) must live as long as the index: return both.
    return faiss.index_cpu_to_gpu(res, config.gpu_id, index, options), res


def build_index(descriptors: np.ndarray, config: IndexConfig = IndexConfig()) -> DescriptorIndex:
    """Index `descriptors` `[P x D]` (float16 or float32) for L2 nearest-neighbour search.

    Float16 codebooks are widened to float32 for the CPU indices (FAISS searches float32);
    on the GPU, `gpu_fp16` stores them as float16 again.
    """
    descriptors = np.asarray(descriptors)
    if descriptors.ndim != 2 or descriptors.shape[1] == 0:
        raise ShapeError(f"descriptors: expected [P x D], got {list(descriptors.shape)}")
    if descriptors.dtype not in (np.float16, np.float32, np.float64):
        raise ShapeError(f"descriptors: expected float16/float32, got {descriptors.dtype}")
    check_finite("descriptors", descriptors)
    faiss = _faiss()
    if config.num_threads is not None:
        faiss.omp_set_num_threads(config.num_threads)
        threadpool_limits(limits=config.num_threads, user_api="blas")
    p, d = descriptors.shape
    kind = resolve_kind(config, p)
    if kind != "flat" and p < 39:
        logger.info("only %d descriptors: exact search instead of %s", p, kind)
        kind = "flat"
    device = resolve_device(config, kind, faiss.get_num_gpus())
    x = np.ascontiguousarray(descriptors, dtype=np.float32)
    index, resources = _build_cpu(faiss, kind, x, config), None
    if device == "cuda":
        index, resources = _to_gpu(faiss, index, config)
    logger.info("built %s index on %s over %d x %d descriptors", kind, device, p, d)
    return DescriptorIndex(index, kind, device, d, p, config, resources)

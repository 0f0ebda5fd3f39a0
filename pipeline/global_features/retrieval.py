"""Image retrieval by global descriptors: the database images nearest to each query."""
from __future__ import annotations

import numpy as np

from ...core.errors import ShapeError
from ...core.shapes import check_finite, check_shape


class RetrievalIndex:
    """Exact inner-product search over database global descriptors `[M x G]`, built once.

    For L2-normalised descriptors the similarity is the cosine. The localizers keep one per map:
    rebuilding it per query would copy the whole `[M x G]` matrix every time.
    """

    def __init__(self, db_descs: np.ndarray):
        import faiss

        if db_descs.ndim != 2 or len(db_descs) == 0:
            raise ShapeError(f"database descriptors: expected a non-empty [M x G] array, got {list(db_descs.shape)}")
        self.dim = db_descs.shape[1]
        self.index = faiss.IndexFlatIP(self.dim)
        self.index.add(np.ascontiguousarray(check_finite("database descriptors", db_descs), dtype=np.float32))

    def __len__(self) -> int:
        return self.index.ntotal

    def search(self, query_descs: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
        """`[Q x G]` queries -> (indices `[Q x k]` int64, similarities `[Q x k]` float32), best
        first; `k` larger than M is capped at M."""
        check_shape("query descriptors", query_descs, (None, self.dim))
        if k < 1:
            raise ShapeError(f"k must be at least 1, got {k}")
        q = np.ascontiguousarray(check_finite("query descriptors", query_descs), dtype=np.float32)
        sims, idx = self.index.search(q, min(k, len(self)))
        return idx.astype(np.int64), sims.astype(np.float32)


def nearest_database_images(query_descs: np.ndarray, db_descs: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """`[Q x G]` queries, `[M x G]` database -> (indices `[Q x k]` int64, similarities `[Q x k]`
    float32): a one-off `RetrievalIndex(db_descs).search(query_descs, k)`."""
    return RetrievalIndex(db_descs).search(query_descs, k)


def pose_neighbours(centres: np.ndarray, axes: np.ndarray, groups: np.ndarray, queries, database,
                    n: int = 3, max_angle_deg: float = 45.0) -> list[set[int]]:
    """Ground truth for retrieval: for each query, the database images that count as correct.

    centres `[N x 3]` camera centres, axes `[N x 3]` unit viewing directions (camera z axis in
    the world), groups `[N]` scene/site ids. Correct: same group, viewing direction within
    `max_angle_deg` of the query's, and among the `n` closest such cameras by centre distance.
    """
    out = []
    for q in queries:
        cand = [j for j in database if groups[j] == groups[q]
                and np.degrees(np.arccos(np.clip(axes[j] @ axes[q], -1.0, 1.0))) < max_angle_deg]
        cand.sort(key=lambda j: float(np.linalg.norm(centres[j] - centres[q])))
        out.append(set(cand[:n]))
    return out


def recall_at_k(ranked: np.ndarray, correct: list[set[int]], ks=(1, 5)) -> dict[int, float]:
    """Share of queries with a correct image among their top k. ranked `[Q x >=k]` database ids."""
    return {k: float(np.mean([len(set(map(int, r[:k])) & c) > 0 for r, c in zip(ranked, correct)])) for k in ks}

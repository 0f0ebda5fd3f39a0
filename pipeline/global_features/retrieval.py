"""Image retrieval by global descriptors: the database images nearest to each query."""
from __future__ import annotations

import numpy as np

from ..errors import ShapeError
from ..shapes import check_finite, check_shape


def nearest_database_images(query_descs: np.ndarray, db_descs: np.ndarray, k: int = 1) -> tuple[np.ndarray, np.ndarray]:
    """`[Q x G]` queries, `[M x G]` database -> (indices `[Q x k]` int64, similarities `[Q x k]` float32).

    Exact inner-product search (FAISS IndexFlatIP): for L2-normalised descriptors the similarity
    is the cosine. Rows are sorted best first; `k` larger than M is capped at M.
    """
    import faiss

    if db_descs.ndim != 2 or len(db_descs) == 0:
        raise ShapeError(f"database descriptors: expected a non-empty [M x G] array, got {list(db_descs.shape)}")
    g = db_descs.shape[1]
    check_shape("query descriptors", query_descs, (None, g))
    if k < 1:
        raise ShapeError(f"k must be at least 1, got {k}")
    db = np.ascontiguousarray(check_finite("database descriptors", db_descs), dtype=np.float32)
    q = np.ascontiguousarray(check_finite("query descriptors", query_descs), dtype=np.float32)
    index = faiss.IndexFlatIP(g)
    index.add(db)
    sims, idx = index.search(q, min(k, len(db)))
    return idx.astype(np.int64), sims.astype(np.float32)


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

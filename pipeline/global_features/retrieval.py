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

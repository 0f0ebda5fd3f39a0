"""PCA-whitening fitted on database descriptors (Jegou & Chum 2012), stored as plain arrays."""
from __future__ import annotations

import numpy as np

from ...core.errors import ShapeError
from ...core.shapes import check_shape
from .base import l2_normalise


def fit_pca_whitening(x: np.ndarray, dim: int, shrinkage: float = 0.1) -> dict[str, np.ndarray]:
    """`[N x C]` database descriptors -> {"pca_mean": [C], "pca_proj": [C x dim]}.

    The projection divides each component by sqrt(eigenvalue + shrinkage * mean eigenvalue):
    plain whitening blows up the near-zero components a small database (tens of images) has.
    `dim` is capped at min(N - 1, C): centred data has no more components. Computed by SVD
    of the centred data, so an 8192-D VLAD over a few hundred images costs no C x C matrix.
    """
    check_shape("PCA training descriptors", x, (None, None))
    n, c = x.shape
    if n < 2:
        raise ShapeError(f"PCA-whitening needs at least 2 database descriptors, got {n}")
    dim = min(dim, c, n - 1)
    x = x.astype(np.float64)
    mean = x.mean(axis=0)
    _, sing, vt = np.linalg.svd(x - mean, full_matrices=False)  # sorted by decreasing variance
    eig, vec = sing[:dim] ** 2 / (n - 1), vt[:dim].T
    # eigenvector signs are arbitrary: fix them so that a refit gives the same projection
    vec *= np.sign(vec[np.abs(vec).argmax(axis=0), np.arange(dim)])
    proj = vec / np.sqrt(eig + shrinkage * eig.mean() + 1e-12)
    return {"pca_mean": mean.astype(np.float32), "pca_proj": proj.astype(np.float32)}


def apply_pca(x: np.ndarray, state: dict[str, np.ndarray]) -> np.ndarray:
    """`[N x C]` -> `[N x dim]` whitened, L2-normalised."""
    return l2_normalise((x - state["pca_mean"]) @ state["pca_proj"])

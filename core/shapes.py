"""Small shape-checking helpers (kornia style): fail early with a message naming the array."""
from __future__ import annotations

import numpy as np

from .errors import ShapeError


def check_shape(name: str, array: np.ndarray, shape: tuple) -> np.ndarray:
    """Check `array` against `shape`, where None matches any size. Returns the array.

    >>> check_shape("keypoints", np.zeros((5, 2)), (None, 2)).shape
    (5, 2)
    """
    if array.ndim != len(shape) or any(s is not None and s != a for s, a in zip(shape, array.shape)):
        want = " x ".join("N" if s is None else str(s) for s in shape)
        raise ShapeError(f"{name}: expected [{want}], got {list(array.shape)}")
    return array


def check_finite(name: str, array: np.ndarray) -> np.ndarray:
    if not np.all(np.isfinite(array)):
        raise ShapeError(f"{name}: contains NaN or infinite values")
    return array

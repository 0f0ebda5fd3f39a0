"""Resizing an image for a feature network, and mapping keypoints back to the original image."""
from __future__ import annotations

import numpy as np
from PIL import Image


def resize_max_side(image: np.ndarray, resize_max: int | None) -> tuple[np.ndarray, tuple[float, float]]:
    """Shrink `image` `[H x W x C]` or `[H x W]` so its longest side is `resize_max` (never enlarges).

    Returns the resized image and `(sx, sy)`: original pixels per resized pixel along x and y.
    The two differ in general (3072 x 2048 -> 1024 x 683 is anisotropic), so callers scale each
    axis separately. In the COLMAP convention (the image spans [0, W] x [0, H], the top-left
    pixel's centre is (0.5, 0.5)) mapping a resized keypoint back is a plain multiplication,
    `x * sx, y * sy`, with no half-pixel shift.
    """
    h, w = image.shape[:2]
    if not resize_max or max(h, w) <= resize_max:
        return image, (1.0, 1.0)
    scale = resize_max / max(h, w)
    new_w, new_h = max(1, round(w * scale)), max(1, round(h * scale))
    # PIL's bilinear resize filters over the whole footprint when shrinking (anti-aliased).
    resized = np.asarray(Image.fromarray(image).resize((new_w, new_h), Image.Resampling.BILINEAR))
    return resized, (w / new_w, h / new_h)


def to_original_pixels(keypoints: np.ndarray, scale_xy: tuple[float, float]) -> np.ndarray:
    """`[N x 2]` COLMAP-convention keypoints of the resized image -> original image, float32."""
    return (keypoints * np.asarray(scale_xy, dtype=np.float64)).astype(np.float32)

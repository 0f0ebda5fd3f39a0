"""Reading images: one place that turns a path or bytes into an RGB uint8 array."""
from __future__ import annotations

import io
from pathlib import Path

import numpy as np
from PIL import Image, UnidentifiedImageError

from ..core.errors import ImageReadError


def _decode(fp, source) -> np.ndarray:
    try:
        with Image.open(fp) as im:
            im.load()  # force a full decode so truncated files fail here, not later
            return np.asarray(im.convert("RGB"))
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError) as e:
        raise ImageReadError(source, str(e) or type(e).__name__) from None


def read_image(path: str | Path) -> np.ndarray:
    """Read an image file as `[H x W x 3]` uint8 RGB. Raises ImageReadError."""
    path = Path(path)
    if not path.is_file():
        raise ImageReadError(path, "no such file")
    return _decode(path, path)


def decode_image(data: bytes, source: str = "<bytes>") -> np.ndarray:
    """Decode JPEG/PNG bytes as `[H x W x 3]` uint8 RGB. Raises ImageReadError."""
    if not data:
        raise ImageReadError(source, "empty data")
    return _decode(io.BytesIO(data), source)


def image_size(path: str | Path) -> tuple[int, int]:
    """(width, height) without decoding the pixels."""
    try:
        with Image.open(path) as im:
            return im.size
    except (FileNotFoundError, UnidentifiedImageError, OSError) as e:
        raise ImageReadError(path, str(e)) from None

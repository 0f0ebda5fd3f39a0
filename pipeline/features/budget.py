"""A memory budget for local feature extraction: batch sizes, tiles or a resolution cap from
`FeatureConfig.memory_budget_mb` and each network's measured memory cost.

The cost model (docs/extraction.md, measured by `python -m bench.extraction`): an extraction
worker's peak resident memory is `fixed_mb + images * mb_per_megapixel * megapixels` of the
resized image. `fixed_mb` is the interpreter, torch and the weights; the per-pixel part is the
network's dense maps (ALIKED and DISK keep several full-resolution 128-channel maps per image,
about 2 GB per megapixel). From a budget follow, per image size:

- the batch: as many images of one size as fit, at most the extractor's own batch size;
- when one image does not fit: tiles for the networks whose detections are local (ALIKED,
  DISK): overlapping crops, each crop's keypoints kept only inside its core (the cores
  partition the image), merged by score and cut to `max_keypoints`. With margins wider than
  the networks' reach this gives the untiled features (docs/extraction.md has the agreement);
  for the others (SIFT, whose scale space is a library call, and XFeat, which normalises the
  whole image first) a resolution cap: the image is shrunk until it fits, with a warning.

    >>> cost = MemoryCost(fixed_mb=340, mb_per_megapixel=2100, over_budget="tiles")
    >>> batch_size(cost, 2048, 683, 1024, most=4)
    1
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from functools import lru_cache
from typing import Literal, NamedTuple

from ...core.errors import ConfigError

#: the smallest image side a capped network is still run at
MIN_SIDE = 64


class BudgetError(ConfigError):
    """A memory budget too small to run a network at all."""


@dataclass(frozen=True)
class MemoryCost:
    """Peak resident memory of one extraction worker: `fixed_mb + mb_per_megapixel * MP` per image.

    `over_budget`: what happens when one image does not fit (`"tiles"` or `"cap"`); `align`:
    tile corners on multiples of it (the network's total stride, so every tile sees the same
    pooling grid as the whole image); `margin`: pixels each tile reaches past its core.
    """

    fixed_mb: float
    mb_per_megapixel: float
    over_budget: Literal["tiles", "cap"]
    align: int = 32
    margin: int = 64

    def image_mb(self, height: int, width: int) -> float:
        return self.mb_per_megapixel * height * width / 1e6

    def max_pixels(self, budget_mb: float) -> int:
        """Pixels of the largest single image (or tile) the budget holds."""
        return int(max(0.0, budget_mb - self.fixed_mb) / self.mb_per_megapixel * 1e6)

    def min_pixels(self) -> int:
        """Pixels of the smallest input this network is run on (a one-core tile, or a capped image)."""
        side = self.align + 2 * self.margin if self.over_budget == "tiles" else MIN_SIDE
        return side * side


def check_budget(name: str, cost: MemoryCost, budget_mb: float | None) -> None:
    """BudgetError when `budget_mb` cannot run network `name` on any image."""
    if budget_mb is None:
        return
    need = cost.fixed_mb + cost.image_mb(1, cost.min_pixels())
    if budget_mb < need:
        side = int(math.isqrt(cost.min_pixels()))
        raise BudgetError(
            f"memory budget {budget_mb:g} MB is too small for {name}: it needs {cost.fixed_mb:.0f} MB for the "
            f"process and its weights plus {need - cost.fixed_mb:.0f} MB for its smallest input "
            f"({side} x {side} px); give at least {math.ceil(need)} MB (or none: unbounded)")


def batch_size(cost: MemoryCost, budget_mb: float | None, height: int, width: int, most: int) -> int:
    """Images of `height x width` that run together within the budget, at most `most`; 0 when
    not even one fits (tile or cap it)."""
    if budget_mb is None:
        return most
    return min(most, int(max(0.0, budget_mb - cost.fixed_mb) // cost.image_mb(height, width)))


class Tile(NamedTuple):
    """A crop `[y0:y1, x0:x1]` of the image and its core `[cy0:cy1, cx0:cx1]` (the cores of a
    grid partition the image; a keypoint belongs to the tile whose core holds its pixel)."""

    x0: int
    y0: int
    x1: int
    y1: int
    cx0: int
    cy0: int
    cx1: int
    cy1: int


def _cuts(length: int, parts: int, align: int) -> list[int]:
    inner = [align * round(i * length / parts / align) for i in range(1, parts)]
    return [0, *inner, length]


def _crop_sizes(length: int, align: int, margin: int) -> dict[int, int]:
    """{parts: the longest crop} over the ways of cutting `length` into aligned cores."""
    out = {}
    for parts in range(1, max(1, length // align) + 1):
        cuts = _cuts(length, parts, align)
        if min(b - a for a, b in zip(cuts, cuts[1:])) > 0:
            out[parts] = max(min(length, b + margin) - max(0, a - margin) for a, b in zip(cuts, cuts[1:]))
    return out


@lru_cache(maxsize=64)
def plan_tiles(cost: MemoryCost, budget_mb: float, height: int, width: int) -> list[Tile]:
    """The fewest tiles (then the smallest largest tile) of a `height x width` image whose crops
    each fit the budget; BudgetError when no grid fits. Cached: every image of a size has one plan."""
    max_px = cost.max_pixels(budget_mb)
    m, a = cost.margin, cost.align
    rows, cols = _crop_sizes(height, a, m), _crop_sizes(width, a, m)
    # the largest crop of a grid is its tallest row's by its widest column's
    fits = [(ny * nx, rows[ny] * cols[nx], ny, nx) for ny in rows for nx in cols if rows[ny] * cols[nx] <= max_px]
    if not fits:
        raise BudgetError(f"memory budget {budget_mb:g} MB holds no tile grid of a {width} x {height} image "
                          f"(tiles of at most {max_px} px, {m} px margins)")
    _, _, ny, nx = min(fits)
    ys, xs = _cuts(height, ny, a), _cuts(width, nx, a)
    return [Tile(max(0, l - m), max(0, t - m), min(width, r + m), min(height, b + m), l, t, r, b)
            for t, b in zip(ys, ys[1:]) for l, r in zip(xs, xs[1:])]


def capped_size(cost: MemoryCost, budget_mb: float, height: int, width: int) -> int:
    """Longest side to shrink a `height x width` image to so that it fits the budget."""
    scale = math.sqrt(cost.max_pixels(budget_mb) / (height * width))
    if scale >= 1.0:
        return max(height, width)
    side = int(max(height, width) * scale)
    if side < MIN_SIDE:
        raise BudgetError(f"memory budget {budget_mb:g} MB leaves under {MIN_SIDE} px of a {width} x {height} image")
    return side

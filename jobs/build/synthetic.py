"""Observation sources: what the reduce path needs when observations do not come from images.

`ObservationSource` is the interface `build_from_observations` consumes: points in dense-index
order (table per range), and deterministic observation shards generated where they are used
(inside Ray tasks), so no process ever holds all observations. `SyntheticObservations` is the
generator behind bench/synthetic_observations.py and bench/build_memory.py.
"""
from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass

import numpy as np

from ...core.errors import ConfigError, ShapeError


class ObservationSource(ABC):
    """Points (`num_points`, dense index = position in the increasing point ids) and
    `num_shards` shards of fused observations `[B]` point ids, `[B x dim]` float32."""

    num_points: int
    dim: int

    @property
    @abstractmethod
    def num_shards(self) -> int: ...

    @abstractmethod
    def points(self, start: int, stop: int) -> tuple[np.ndarray, np.ndarray]:
        """Dense rows [start, stop): point ids `[n]` int64 increasing, xyz `[n x 3]` float64."""

    def expected_counts(self, start: int, stop: int) -> np.ndarray | None:
        """Observations per point `[n]` where the source knows them (checked by the reduce)."""
        return None

    @abstractmethod
    def shard(self, index: int) -> tuple[np.ndarray, np.ndarray]:
        """Shard `index`: (point ids `[B]` int64, fused descriptors `[B x dim]` float32)."""

    @abstractmethod
    def dense_index(self, point_ids: np.ndarray) -> np.ndarray:
        """Point ids `[B]` -> dense rows `[B]` int64 (ShapeError for an unknown id)."""

    def fingerprint(self) -> str:
        return repr(self)


@dataclass(frozen=True)
class SyntheticObservations(ObservationSource):
    """`num_points` points seen `observations_per_point` times each, descriptors of `dim`.

    Observation k (of N = num_points * observations_per_point) belongs to dense point k % P, so
    a point's observations lie in `observations_per_point` different shards and a shard's
    pre-aggregation merges nothing (its worst case: everything observed is spilled).
    Point ids are sparse (3 * dense + 1) so the dense mapping is exercised. Descriptors are
    N(0, 0.1) float32 drawn per shard from (seed, shard), or small integers (`integer_values`),
    whose float32 sums are exact in any order (for tests against numpy). With `point_stride`
    s (coprime with num_points) observation k belongs to point (k * s) % P instead: a shard's
    points are scattered over the ranges as real images' are, not consecutive runs.
    """

    num_points: int
    observations_per_point: int
    dim: int = 128
    seed: int = 0
    shard_observations: int = 65536
    integer_values: bool = False
    point_stride: int = 1

    def __post_init__(self):
        if min(self.num_points, self.observations_per_point, self.dim, self.shard_observations) < 1:
            raise ConfigError(f"synthetic observations need positive sizes, got {self}")
        if self.point_stride < 1 or np.gcd(self.point_stride, self.num_points) != 1:
            raise ConfigError(f"point_stride {self.point_stride} must be >= 1 and coprime with {self.num_points}")

    @property
    def num_observations(self) -> int:
        return self.num_points * self.observations_per_point

    @property
    def num_shards(self) -> int:
        return -(-self.num_observations // self.shard_observations)

    def points(self, start, stop):
        dense = np.arange(start, stop, dtype=np.int64)
        xyz = np.stack([np.cos(dense * 1e-3), np.sin(dense * 1e-3), dense * 1e-4], axis=1)
        return 3 * dense + 1, xyz

    def expected_counts(self, start, stop):
        return np.full(stop - start, self.observations_per_point, np.int64)

    def shard(self, index):
        if not 0 <= index < self.num_shards:
            raise ShapeError(f"synthetic shard {index} outside [0, {self.num_shards})")
        k = np.arange(index * self.shard_observations,
                      min((index + 1) * self.shard_observations, self.num_observations), dtype=np.int64)
        rng = np.random.default_rng([self.seed, index])
        if self.integer_values:
            desc = rng.integers(-8, 9, size=(len(k), self.dim)).astype(np.float32)
        else:
            desc = rng.standard_normal((len(k), self.dim), dtype=np.float32)
            desc *= np.float32(0.1)  # in place: a shard is the largest array a worker holds
        return 3 * ((k * self.point_stride) % self.num_points) + 1, desc

    def dense_index(self, point_ids):
        ids = np.asarray(point_ids, dtype=np.int64)
        dense, rest = np.divmod(ids - 1, 3)
        bad = (rest != 0) | (dense < 0) | (dense >= self.num_points)
        if bad.any():
            raise ShapeError(f"point id {ids[np.argmax(bad)]} is not a point of this synthetic map")
        return dense

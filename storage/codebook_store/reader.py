"""Reading one published codebook version (read-only zarr arrays, a Codebook, chunk iteration)."""
from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass

import numpy as np
import zarr

from ...core.codebook import Codebook
from .layout import (
    CHECKSUM,
    FORMAT_VERSION,
    POINT_ARRAYS,
    TRANSFORM,
    VERSION_FORMAT,
    CorruptVersionError,
    chunk_checksum,
)

logger = logging.getLogger(__name__)


@dataclass
class PointRange:
    """Rows [start, stop) of the per-point arrays; arrays that were not asked for are None.

    point_ids `[n]` int64, xyz `[n x 3]` float64, sums `[n x D]` float32, counts `[n]` int32,
    descriptors `[n x D]` float16, n = stop - start."""

    start: int
    stop: int
    point_ids: np.ndarray | None = None
    xyz: np.ndarray | None = None
    sums: np.ndarray | None = None
    counts: np.ndarray | None = None
    descriptors: np.ndarray | None = None

    def __len__(self) -> int:
        return self.stop - self.start


def read_point_range(group: zarr.Group, start: int, stop: int, arrays: Sequence[str] = tuple(POINT_ARRAYS)) -> PointRange:
    unknown = set(arrays) - set(POINT_ARRAYS)
    if unknown:
        raise KeyError(f"unknown per-point arrays {sorted(unknown)}; known: {list(POINT_ARRAYS)}")
    return PointRange(start, stop, **{name: group[name][start:stop] for name in arrays})


def read_transform(group: zarr.Group) -> dict[str, dict[str, np.ndarray]]:
    """transform/<part>/<key> arrays, plus string-valued entries kept in <part>'s `strings` attr."""
    if TRANSFORM not in group:
        return {}
    out: dict[str, dict[str, np.ndarray]] = {}
    for part_name, part in group[TRANSFORM].groups():
        state = {name: np.asarray(arr[...]) for name, arr in part.arrays()}
        for key, value in dict(part.attrs.get("strings", {})).items():
            state[key] = np.array(value, dtype=str)
        out[part_name] = state
    return out


class CodebookReader:
    """One published, immutable codebook version.

    Attributes: `version`, `num_points` (P), `dim` (D), `chunk_points`, `parent`, `meta` (the
    Codebook meta dict), `attrs` (all group attributes); read-only zarr arrays `point_ids [P]`,
    `xyz [P x 3]`, `descriptors [P x D]` float16, `counts [P]`, `sums [P x D]`, `db_global [M x G]`;
    `db_names` `[M]` str (numpy)."""

    def __init__(self, version: str, group: zarr.Group, where: str):
        self.version = version
        self.group = group
        self.where = where
        attrs = dict(group.attrs)
        if attrs.get("format") != VERSION_FORMAT:
            raise CorruptVersionError(where, None, f"not a FuseLoc codebook version (format {attrs.get('format')!r})")
        if int(attrs.get("format_version", -1)) > FORMAT_VERSION:
            raise CorruptVersionError(where, None, f"format version {attrs.get('format_version')} is newer than "
                                                   f"this FuseLoc reads ({FORMAT_VERSION}): upgrade FuseLoc")
        if attrs.get("version") != version:
            raise CorruptVersionError(where, None, f"the manifest says version {version} but the data says "
                                                   f"{attrs.get('version')!r}")
        self.attrs = attrs
        self.num_points = int(attrs["num_points"])
        self.dim = int(attrs["dim"])
        self.chunk_points = int(attrs["chunk_points"])
        self.parent = attrs.get("parent")
        self.meta = dict(attrs["meta"])
        for name in (*POINT_ARRAYS, "db_global"):
            setattr(self, name, group[name])
        # zarr returns numpy's variable-width StringDType; the Codebook wants fixed-width str
        self.db_names = np.array(group["db_names"][...].tolist(), dtype=str)

    def __repr__(self) -> str:
        return f"CodebookReader({self.version!r}, num_points={self.num_points}, dim={self.dim}, where={self.where!r})"

    def chunk_ranges(self) -> list[tuple[int, int]]:
        c, p = self.chunk_points, self.num_points
        return [(s, min(s + c, p)) for s in range(0, p, c)]

    def read_range(self, start: int, stop: int, arrays: Sequence[str] = tuple(POINT_ARRAYS)) -> PointRange:
        """Rows [start, stop) of the named per-point arrays (any range; chunk-aligned is fastest)."""
        return read_point_range(self.group, start, stop, arrays)

    def iter_chunks(self, arrays: Sequence[str] = ("point_ids", "xyz", "descriptors")) -> Iterator[PointRange]:
        """The version chunk by chunk (memory bounded by one chunk), e.g. to fill a FAISS index."""
        for start, stop in self.chunk_ranges():
            yield self.read_range(start, stop, arrays)

    def transform_arrays(self) -> dict[str, dict[str, np.ndarray]]:
        """{"truncation": Truncation.state(), "global_state": {...}, ...} as stored."""
        return read_transform(self.group)

    def to_codebook(self) -> Codebook:
        """The whole version in memory as a `pipeline.codebook.Codebook`."""
        data = self.read_range(0, self.num_points)
        transform = self.transform_arrays()
        return Codebook(
            point_ids=data.point_ids, xyz=data.xyz, descriptors=data.descriptors, sums=data.sums,
            counts=data.counts, db_image_names=self.db_names,
            db_global=np.asarray(self.db_global[...], dtype=np.float32),
            truncation_state=transform.get("truncation", {}),
            global_state=transform.get("global_state", {}), meta=self.meta,
        )

    def verify(self) -> "CodebookReader":
        """Recompute every chunk's checksum and compare with the recorded ones (reads the whole
        version once). Raises CorruptVersionError naming the first bad chunk; returns self."""
        chunks = self.attrs.get("chunks", [])
        ranges = self.chunk_ranges()
        if self.attrs.get("checksum_algorithm") != CHECKSUM:
            raise CorruptVersionError(self.where, None, f"unknown checksum algorithm "
                                                        f"{self.attrs.get('checksum_algorithm')!r} (expected {CHECKSUM!r})")
        if len(chunks) != len(ranges):
            raise CorruptVersionError(self.where, None, f"{len(chunks)} chunk records for {len(ranges)} chunks")
        for k, part in enumerate(self.iter_chunks(tuple(POINT_ARRAYS))):
            got = chunk_checksum(part.point_ids, part.xyz, part.sums, part.counts, part.descriptors)
            if got != chunks[k]["checksum"]:
                raise CorruptVersionError(self.where, None, f"chunk {k} (points {part.start}-{part.stop}) does not "
                                                            "match its checksum")
        return self

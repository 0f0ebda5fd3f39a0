"""Reading one published codebook version (read-only zarr arrays, a Codebook, chunk iteration)."""
from __future__ import annotations

import logging
from collections.abc import Iterator, Mapping, Sequence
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
    CorruptChunkError,
    CorruptVersionError,
    array_crc,
    nd_chunk_key,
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


# What zarr and its codecs raise on a chunk whose bytes are not a valid encoding (blosc's bare
# RuntimeError on truncated or empty data, a wrong decoded size, bad UTF-8 in a string chunk).
DECODE_ERRORS = (RuntimeError, ValueError, TypeError, zarr.errors.BaseZarrError)


class VerifiedArray:
    """A read-only zarr array whose every read is checked, chunk by chunk, against the CRC-32s
    recorded for the version (docs/codebook-format.md, "Integrity"). Index it like the zarr array
    (`a[...]`, `a[start:stop]`, `a[i]`); a chunk that cannot be decoded or does not match its
    checksum raises CorruptChunkError naming the array and the chunk.

    The covering chunk-aligned block is read in one zarr call (zarr fetches its chunks
    concurrently), then each chunk's rows are checksummed where they lie (no copy): the check
    costs one CRC-32 pass over the bytes read, nothing more is read."""

    def __init__(self, name: str, array: zarr.Array, crcs: Sequence[str] | None, fail):
        self.name, self.array = name, array
        self.shape, self.dtype, self.chunks, self.ndim = array.shape, array.dtype, array.chunks, array.ndim
        self._crcs = None if crcs is None else list(crcs)
        self._fail = fail  # (array, chunk, rows, reason) -> raises CorruptChunkError

    def __len__(self) -> int:
        return self.shape[0]

    def __repr__(self) -> str:
        return f"VerifiedArray({self.name!r}, shape={self.shape}, dtype={self.dtype})"

    def __array__(self, dtype=None, copy=None):
        out = self[...]
        return out if dtype is None else out.astype(dtype)

    @property
    def chunk_rows(self) -> int:
        return max(1, int(self.chunks[0])) if self.ndim else 1

    def chunk_range(self, k: int) -> tuple[int, int]:
        if self.ndim == 0:
            return 0, 1
        c = self.chunk_rows
        return k * c, min((k + 1) * c, self.shape[0])

    def num_chunks(self) -> int:
        if self.ndim == 0:
            return 1
        return 0 if 0 in self.shape else -(-self.shape[0] // self.chunk_rows)

    def _decode(self, key, k0: int, k1: int):
        try:
            return self.array[key]
        except DECODE_ERRORS:
            # name the chunk that does not decode (the others of the block may be fine)
            for k in range(k0, k1):
                a, b = self.chunk_range(k)
                try:
                    self.array[a:b] if self.ndim else self.array[...]
                except DECODE_ERRORS as e:
                    self._fail(self.name, k, (a, b), f"cannot be decoded ({type(e).__name__}: {e})")
            raise  # no single chunk fails on its own: not a chunk's fault

    def _check(self, block: np.ndarray, k0: int, k1: int, offset: int) -> None:
        if self._crcs is None:
            return
        if len(self._crcs) != self.num_chunks():
            self._fail(self.name, 0, self.chunk_range(0),
                       f"{len(self._crcs)} checksums recorded for {self.num_chunks()} chunks")
        for k in range(k0, k1):
            a, b = self.chunk_range(k)
            got = array_crc(block if self.ndim == 0 else block[a - offset:b - offset])
            if got != self._crcs[k]:
                self._fail(self.name, k, (a, b), f"does not match its checksum (recorded {self._crcs[k]}, read {got})")

    def read_rows(self, start: int, stop: int) -> np.ndarray:
        """Rows [start, stop) (0 <= start <= stop <= len), verified."""
        if self.ndim == 0:
            block = np.asarray(self._decode(..., 0, 1))
            self._check(block, 0, 1, 0)
            return block
        if stop <= start or 0 in self.shape:
            return np.asarray(self.array[start:stop])
        c = self.chunk_rows
        k0, k1 = start // c, (stop - 1) // c + 1
        a, b = k0 * c, min(k1 * c, self.shape[0])
        block = np.asarray(self._decode(slice(a, b), k0, k1))
        self._check(block, k0, k1, a)
        return block[start - a:stop - a]

    def __getitem__(self, key):
        if self.ndim == 0:
            return self.read_rows(0, 1)[key]
        key = key if isinstance(key, tuple) else (key,)
        first, rest = (key[0], key[1:]) if key else (slice(None), ())
        n = self.shape[0]
        if first is Ellipsis:
            return self.read_rows(0, n)[key]
        if isinstance(first, slice) and first.step in (None, 1):
            s, e, _ = first.indices(n)
            return self.read_rows(s, max(s, e))[(slice(None), *rest)]
        if isinstance(first, (int, np.integer)) and not isinstance(first, bool):
            i = int(first) + n if int(first) < 0 else int(first)
            if not 0 <= i < n:
                raise IndexError(f"index {int(first)} is out of bounds for {self.name} of length {n}")
            return self.read_rows(i, i + 1)[(0, *rest)]
        return self.read_rows(0, n)[key]  # anything else: read (and check) all rows


def read_point_range(arrays: Mapping[str, VerifiedArray], start: int, stop: int,
                     names: Sequence[str] = tuple(POINT_ARRAYS)) -> PointRange:
    unknown = set(names) - set(POINT_ARRAYS)
    if unknown:
        raise KeyError(f"unknown per-point arrays {sorted(unknown)}; known: {list(POINT_ARRAYS)}")
    return PointRange(start, stop, **{name: arrays[name][start:stop] for name in names})


class CodebookReader:
    """One published, immutable codebook version.

    Attributes: `version`, `num_points` (P), `dim` (D), `chunk_points`, `parent`, `meta` (the
    Codebook meta dict), `attrs` (all group attributes); read-only arrays `point_ids [P]`,
    `xyz [P x 3]`, `descriptors [P x D]` float16, `counts [P]`, `sums [P x D]`, `db_global [M x G]`
    (`VerifiedArray`s: every read is checked against the version's checksums); `db_names` `[M]`
    str (numpy, checked when the reader is made).

    A chunk that is missing, empty, undecodable or does not match its CRC-32 raises
    `CorruptChunkError` (a `CorruptVersionError`) naming the array and the chunk: the version
    must not be used."""

    def __init__(self, version: str, group: zarr.Group, where: str, files: Mapping[str, int] | None = None):
        """files: {key relative to the data folder: size} of the version's chunk files (listed by
        `CodebookStore.open`); with it, a missing or empty chunk file is refused here, before any
        read. Without it only the reads check."""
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
        if attrs.get("checksum_algorithm") != CHECKSUM:
            raise CorruptVersionError(where, None, f"unknown checksum algorithm {attrs.get('checksum_algorithm')!r} "
                                                   f"(expected {CHECKSUM!r})")
        chunks = attrs.get("chunks") or []
        if len(chunks) != len(self.chunk_ranges()):
            raise CorruptVersionError(where, None, f"{len(chunks)} chunk records for {len(self.chunk_ranges())} chunks")
        try:
            per_point = [str(c["checksum"]).split("-") for c in chunks]
        except (KeyError, TypeError) as e:
            raise CorruptVersionError(where, None, f"malformed chunk records ({e})") from None
        if any(len(c) != len(POINT_ARRAYS) for c in per_point):
            raise CorruptVersionError(where, None, f"chunk checksums must have {len(POINT_ARRAYS)} parts")
        # db_global, db_names and transforms: per-chunk CRCs since they were recorded (absent in
        # versions written before; those arrays are then read unchecked)
        self._array_crcs = dict(attrs.get("array_checksums") or {})
        self.arrays: dict[str, VerifiedArray] = {}
        for i, name in enumerate(POINT_ARRAYS):
            self.arrays[name] = VerifiedArray(name, group[name], [c[i] for c in per_point], self._fail)
        for name in ("db_global", "db_names"):
            self.arrays[name] = VerifiedArray(name, group[name], self._array_crcs.get(name), self._fail)
        if files is not None:
            self.check_files(files)
        for name in (*POINT_ARRAYS, "db_global"):
            setattr(self, name, self.arrays[name])
        # zarr returns numpy's variable-width StringDType; the Codebook wants fixed-width str
        self.db_names = np.array(self.arrays["db_names"][...].tolist(), dtype=str)

    def __repr__(self) -> str:
        return f"CodebookReader({self.version!r}, num_points={self.num_points}, dim={self.dim}, where={self.where!r})"

    def _fail(self, array: str, chunk: int, rows: tuple[int, int], reason: str):
        ndim = self.arrays[array].ndim if array in self.arrays else len(rows)
        raise CorruptChunkError(self.where, version=self.version, array=array, chunk=chunk, rows=rows,
                                file=nd_chunk_key(chunk, ndim), reason=reason)

    def check_files(self, files: Mapping[str, int]) -> None:
        """Refuse a version whose chunk files are missing or empty (`files`: key -> size, keys
        relative to the data folder). Zarr reads a missing chunk as zeros and does not write a
        chunk that holds only zeros, so a missing file is fine only where the recorded checksum
        is that of an all-zero chunk."""
        for name, arr in self.arrays.items():
            for k in range(arr.num_chunks()):
                key = f"{name}/{nd_chunk_key(k, arr.ndim)}"
                size = files.get(key)
                if size == 0:
                    self._fail(name, k, arr.chunk_range(k), "the chunk file is empty")
                if size is None and arr._crcs is not None and k < len(arr._crcs):
                    a, b = arr.chunk_range(k)
                    fill = np.zeros((b - a, *arr.shape[1:]), arr.dtype) if arr.dtype.kind in "iufb" else \
                        np.full(b - a, "", dtype=object)
                    if array_crc(fill) != arr._crcs[k]:
                        self._fail(name, k, (a, b), "the chunk file is missing (zarr would read zeros)")

    def chunk_ranges(self) -> list[tuple[int, int]]:
        c, p = self.chunk_points, self.num_points
        return [(s, min(s + c, p)) for s in range(0, p, c)]

    def read_range(self, start: int, stop: int, arrays: Sequence[str] = tuple(POINT_ARRAYS)) -> PointRange:
        """Rows [start, stop) of the named per-point arrays (any range; chunk-aligned is fastest),
        checked against the version's checksums."""
        return read_point_range(self.arrays, start, stop, arrays)

    def iter_chunks(self, arrays: Sequence[str] = ("point_ids", "xyz", "descriptors")) -> Iterator[PointRange]:
        """The version chunk by chunk (memory bounded by one chunk), e.g. to fill a FAISS index."""
        for start, stop in self.chunk_ranges():
            yield self.read_range(start, stop, arrays)

    def transform_arrays(self) -> dict[str, dict[str, np.ndarray]]:
        """{"truncation": Truncation.state(), "global_state": {...}, ...} as stored (checked)."""
        group = self.group
        if TRANSFORM not in group:
            return {}
        out: dict[str, dict[str, np.ndarray]] = {}
        for part_name, part in group[TRANSFORM].groups():
            state = {}
            for name, arr in part.arrays():
                path = f"{TRANSFORM}/{part_name}/{name}"
                view = VerifiedArray(path, arr, self._array_crcs.get(path), self._fail)
                self.arrays.setdefault(path, view)
                state[name] = np.asarray(view[...])
            for key, value in dict(part.attrs.get("strings", {})).items():
                state[key] = np.array(value, dtype=str)
            out[part_name] = state
        return out

    def to_codebook(self) -> Codebook:
        """The whole version in memory as a `pipeline.codebook.Codebook` (every chunk checked)."""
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
        """Read the whole version once, chunk by chunk, and check every checksum (per-point
        arrays, db_global, db_names, transforms). Raises CorruptChunkError naming the first bad
        chunk; returns self."""
        for _ in self.iter_chunks(tuple(POINT_ARRAYS)):
            pass
        for k in range(self.db_global.num_chunks()):
            self.db_global.read_rows(*self.db_global.chunk_range(k))
        self.arrays["db_names"][...]
        self.transform_arrays()
        return self

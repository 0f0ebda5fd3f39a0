"""Names, paths, errors and checksums of the codebook store format (docs/codebook-format.md).

    <root>/fuseloc-store.json          {"format": "fuseloc-codebook-store", "format_version": 1}
    <root>/data/<staging_id>/          one Zarr v3 group per version (arrays + attributes)
    <root>/staging/<staging_id>/       writer.json + done/<chunk>.json while a version is staged
    <root>/versions/<version>.json     the published manifest; its existence is publication
"""
from __future__ import annotations

import json
import secrets
import time
import zlib
from typing import Any

import numpy as np

from ...core.errors import FormatError, FuseLocError

STORE_FORMAT = "fuseloc-codebook-store"
VERSION_FORMAT = "fuseloc-codebook-zarr"
FORMAT_VERSION = 1
STORE_FILE = "fuseloc-store.json"
DATA, STAGING, VERSIONS = "data", "staging", "versions"
DEFAULT_CHUNK_POINTS = 65536
CHECKSUM = "crc32-per-array"

# Per-point arrays, all chunked along points only: name -> (dtype, second axis: None, 3 or "D").
POINT_ARRAYS: dict[str, tuple[np.dtype, int | str | None]] = {
    "point_ids": (np.dtype(np.int64), None),
    "xyz": (np.dtype(np.float64), 3),
    "sums": (np.dtype(np.float32), "D"),
    "counts": (np.dtype(np.int32), None),
    "descriptors": (np.dtype(np.float16), "D"),
}
TRANSFORM = "transform"


class CodebookStoreError(FuseLocError):
    """Base of the store's errors."""


class VersionNotFound(CodebookStoreError, KeyError):
    """No published version of that id in the store."""

    def __str__(self) -> str:  # KeyError would quote the whole message
        return self.args[0]


class EmptyStoreError(VersionNotFound):
    """The store has no published version at all (open(None) / latest on an empty store)."""


class StagingNotFound(CodebookStoreError, KeyError):
    """No staged (unpublished) version of that id: published, aborted or never begun."""

    def __str__(self) -> str:
        return self.args[0]


class MisalignedRangeError(CodebookStoreError, ValueError):
    """A write that does not cover whole chunks (zarr would lose concurrent updates silently)."""


class IncompleteVersionError(CodebookStoreError):
    """publish() with point ranges that were never written."""


class CorruptVersionError(FormatError):
    """A published version's data does not match its recorded checksums or attributes."""


class CorruptChunkError(CorruptVersionError):
    """One chunk of a published version is missing, empty, undecodable or does not match its
    recorded CRC-32: the version must not be used. Raised by `CodebookStore.open` (missing or
    empty chunk files), by every read of the version's arrays (checksums), and by
    `VersionWriter.publish` for a staged chunk that does not read back as written (`staged`
    True, `version` the staging id; the chunk's marker is removed, so a resumed job rewrites it).

    Attributes: `version` (id), `array` (e.g. "descriptors", "db_global",
    "transform/truncation/indices"), `chunk` (index along the first axis), `rows` ([start, stop)
    of the first axis: points for per-point arrays), `file` (the chunk's key inside the version's
    data folder, e.g. "descriptors/c/3/0"), `reason`; `path` (FormatError's) is the data folder."""

    def __init__(self, where: str, *, version: str, array: str, chunk: int, rows: tuple[int, int], file: str,
                 reason: str, staged: bool = False):
        self.version, self.array, self.chunk, self.rows, self.file, self.reason, self.staged = \
            version, array, chunk, (int(rows[0]), int(rows[1])), file, reason, staged
        self.where = str(where)
        unit = "points" if array in POINT_ARRAYS else "rows"
        what = f"staged codebook version {version}" if staged else f"codebook version {version}"
        message = (f"{what} is corrupt: array {array!r}, chunk {chunk} ({unit} {rows[0]}-{rows[1]}), "
                   f"file {array}/{file}: {reason}")
        super().__init__(where, None, message)
        self.args = (f"{self.where}: {message}",)  # a URL as given (Path would fold s3:// into s3:/)

    def __reduce__(self):  # picklable (Ray sends errors between processes)
        return _corrupt_chunk_error, (self.where, dict(version=self.version, array=self.array, chunk=self.chunk,
                                                       rows=self.rows, file=self.file, reason=self.reason,
                                                       staged=self.staged))


def _corrupt_chunk_error(where: str, fields: dict) -> CorruptChunkError:
    return CorruptChunkError(where, **fields)


def version_name(n: int) -> str:
    """Published version ids sort in publication order: v000001, v000002, ..."""
    return f"v{n:06d}"


def version_number(name: str) -> int | None:
    if len(name) >= 2 and name[0] == "v" and name[1:].isdigit():
        return int(name[1:])
    return None


def new_staging_id() -> str:
    return time.strftime("s%Y%m%dT%H%M%SZ-", time.gmtime()) + secrets.token_hex(4)


def utc_now() -> str:
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def to_json(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, indent=1).encode()


def from_json(data: bytes, where: str) -> dict:
    try:
        value = json.loads(data)
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise FormatError(where, None, f"not valid JSON ({e})") from e
    if not isinstance(value, dict):
        raise FormatError(where, None, "expected a JSON object")
    return value


def chunk_checksum(point_ids, xyz, sums, counts, descriptors) -> str:
    """One chunk's checksum: the CRC-32 of each per-point array's rows (POINT_ARRAYS order, as
    little-endian C-order bytes), as 8 hex digits each, joined by '-'.

    Written by the writer into the chunk's marker and the version's attributes, recomputed by
    `CodebookReader.verify` (a reader can prove it got the complete, self-consistent version).
    CRC-32 detects torn or partial data, which is what it is for; it runs ~6x faster than
    BLAKE2b here, which matters when a build checksums every chunk it writes."""
    parts = []
    for name, arr in zip(POINT_ARRAYS, (point_ids, xyz, sums, counts, descriptors)):
        dtype = POINT_ARRAYS[name][0].newbyteorder("<")
        parts.append(f"{zlib.crc32(np.ascontiguousarray(arr, dtype=dtype).data) & 0xFFFFFFFF:08x}")
    return "-".join(parts)


def chunk_key(name: str, index: int) -> str:
    """Zarr v3 default chunk key (separator '/') of per-point array `name`'s chunk `index`."""
    return f"c/{index}" if POINT_ARRAYS[name][1] is None else f"c/{index}/0"


def nd_chunk_key(index: int, ndim: int) -> str:
    """Zarr v3 default chunk key of chunk `index` along the first axis of an array chunked along
    that axis only (`c` for a 0-d array)."""
    return "c" if ndim == 0 else "c/" + "/".join([str(index)] + ["0"] * (ndim - 1))


def array_crc(arr: np.ndarray) -> str:
    """CRC-32 (8 hex digits) of a numeric array's little-endian C-order bytes, or of a string
    array's ASCII JSON list (`json.dumps(list, ensure_ascii=True, separators=(",", ":"))`)."""
    arr = np.asarray(arr)
    if arr.dtype.kind in "iufb":
        data = np.ascontiguousarray(arr, dtype=arr.dtype.newbyteorder("<")).data
    else:  # variable- or fixed-width strings (db_names)
        data = json.dumps([str(x) for x in arr.reshape(-1).tolist()], ensure_ascii=True, separators=(",", ":")).encode()
    return f"{zlib.crc32(data) & 0xFFFFFFFF:08x}"


def chunk_crcs(arr: np.ndarray, chunk_rows: int) -> list[str]:
    """`array_crc` of each chunk of `chunk_rows` rows along the first axis (one for a 0-d array,
    none for an empty one): the `array_checksums` entry of db_global, db_names and transforms."""
    arr = np.asarray(arr)
    if arr.ndim == 0:
        return [array_crc(arr)]
    if arr.size == 0:
        return []
    return [array_crc(arr[s:s + chunk_rows]) for s in range(0, arr.shape[0], max(1, chunk_rows))]

"""Staging one codebook version: chunk-aligned range writes from any number of processes, a
marker per finished chunk (so a killed job resumes), then an atomic publish.

A VersionWriter is a small picklable handle (store root + staging id): send it to Ray tasks or
multiprocessing workers, or re-create it with `CodebookStore.resume(staging_id)`. Each process
opens the zarr arrays itself. Two writers must never touch the same chunk (zarr does no
locking), which is why `write_range` only accepts whole chunks.
"""
from __future__ import annotations

import logging
from typing import TYPE_CHECKING

import numpy as np
import zarr

from ...core.errors import ShapeError
from ...core.shapes import check_shape
from .layout import (
    CHECKSUM,
    POINT_ARRAYS,
    STAGING,
    VERSIONS,
    CodebookStoreError,
    CorruptChunkError,
    IncompleteVersionError,
    MisalignedRangeError,
    chunk_checksum,
    chunk_key,
    from_json,
    to_json,
    utc_now,
    version_name,
    version_number,
)
from .reader import PointRange

if TYPE_CHECKING:
    from .store import CodebookStore

logger = logging.getLogger(__name__)


def finalise_means(sums: np.ndarray, counts: np.ndarray) -> np.ndarray:
    """`[n x D]` float16 descriptors: sums / counts in float32, then rounded (as the reference
    builder in pipeline/codebook.py does, so equal sums give bit-identical descriptors)."""
    descriptors = (sums / counts[:, None].astype(np.float32)).astype(np.float16)
    if not np.all(np.isfinite(descriptors)):
        raise ShapeError("mean descriptors overflow float16 (are the local descriptors normalised?)")
    return descriptors


class VersionWriter:
    """A staged, invisible version. `chunk_ranges()` lists the [start, stop) point ranges to
    write; `write_range` writes whole chunks; `publish()` makes the version visible."""

    def __init__(self, store: "CodebookStore", staging_id: str, record: dict):
        self.store = store
        self.staging_id = staging_id
        self.record = record
        self.num_points = int(record["num_points"])
        self.dim = int(record["dim"])
        self.chunk_points = int(record["chunk_points"])
        self.parent = record.get("parent")
        self._group: zarr.Group | None = None
        self._parent_reader = None

    # pickling: the handle travels, the open zarr group and parent reader do not
    def __getstate__(self):
        state = dict(self.__dict__)
        state["_group"] = state["_parent_reader"] = None
        return state

    def __repr__(self) -> str:
        return (f"VersionWriter({self.staging_id!r}, num_points={self.num_points}, dim={self.dim}, "
                f"chunk_points={self.chunk_points}, parent={self.parent!r})")

    @property
    def data_path(self) -> str:
        return self.record["data"]

    @property
    def _root(self):
        return self.store.root

    def _marker(self, k: int) -> str:
        return f"{STAGING}/{self.staging_id}/done/{k:08d}.json"

    @property
    def group(self) -> zarr.Group:
        if self._group is None:
            self._group = zarr.open_group(self._root.zarr_store(self.data_path, read_only=False), mode="r+")
        return self._group

    # ------------------------------------------------------------------ ranges

    def chunk_ranges(self) -> list[tuple[int, int]]:
        """Every chunk's [start, stop) point range, in order (the last may be shorter)."""
        c, p = self.chunk_points, self.num_points
        return [(s, min(s + c, p)) for s in range(0, p, c)]

    def _chunk_records(self) -> dict[int, dict]:
        records = {}
        for name in self._root.list(f"{STAGING}/{self.staging_id}/done"):
            if name.endswith(".json") and name[:-5].isdigit():
                data = self._root.read_bytes(f"{STAGING}/{self.staging_id}/done/{name}")
                if data is not None:
                    records[int(name[:-5])] = from_json(data, f"{self._root.url}/{self._marker(int(name[:-5]))}")
        return records

    def _is_shared(self, k: int) -> bool:
        if self.parent is None:
            return False
        data = self._root.read_bytes(self._marker(k))
        return data is not None and bool(from_json(data, f"{self._root.url}/{self._marker(k)}").get("shared"))

    def completed_ranges(self) -> list[tuple[int, int]]:
        """Ranges whose marker exists: written (or, in an update, shared with the parent)."""
        done = self._chunk_records()
        return [r for k, r in enumerate(self.chunk_ranges()) if k in done]

    def missing_ranges(self) -> list[tuple[int, int]]:
        """Ranges still to write before publish() succeeds."""
        done = self._chunk_records()
        return [r for k, r in enumerate(self.chunk_ranges()) if k not in done]

    def shared_ranges(self) -> list[tuple[int, int]]:
        """Update writers: ranges whose chunks are (still) the parent's files."""
        done = self._chunk_records()
        return [r for k, r in enumerate(self.chunk_ranges()) if done.get(k, {}).get("shared")]

    def _check_aligned(self, start: int, stop: int) -> None:
        c, p = self.chunk_points, self.num_points
        if not (0 <= start < stop <= p) or start % c or (stop % c and stop != p):
            s = max(0, min(start, p - 1)) // c * c
            raise MisalignedRangeError(
                f"write_range({start}, {stop}) is not chunk-aligned: ranges must start at a multiple of "
                f"chunk_points={c} and end at one or at num_points={p} (e.g. ({s}, {min(s + c, p)})); "
                "two writers touching one chunk would lose updates silently"
            )

    # ------------------------------------------------------------------ writing

    def write_range(self, start: int, stop: int, *, point_ids, xyz, sums, counts) -> None:
        """Write rows [start, stop) (whole chunks) and their fp16 means, then mark the chunks done.

        point_ids `[n]` int (increasing), xyz `[n x 3]`, sums `[n x D]`, counts `[n]` int >= 1,
        n = stop - start. Rewriting a chunk shared with the parent first unlinks it (copy-on-write)."""
        self._check_aligned(start, stop)
        n = stop - start
        point_ids = _as(point_ids, np.int64, "point_ids", (n,), integer=True)
        xyz = _as(xyz, np.float64, "xyz", (n, 3))
        sums = _as(sums, np.float32, "sums", (n, self.dim))
        counts = _as(counts, np.int32, "counts", (n,), integer=True)
        if n > 1 and not np.all(np.diff(point_ids) > 0):
            raise ShapeError(f"point_ids of range ({start}, {stop}) are not strictly increasing")
        if counts.min() < 1:
            bad = int(np.argmin(counts))
            raise ShapeError(f"point {point_ids[bad]} (row {start + bad}) has {counts[bad]} observations: "
                             "every codebook point needs at least one")
        if not (np.all(np.isfinite(sums)) and np.all(np.isfinite(xyz))):
            raise ShapeError(f"sums or xyz of range ({start}, {stop}) contain NaN or infinite values")
        descriptors = finalise_means(sums, counts)

        chunks = range(start // self.chunk_points, (stop - 1) // self.chunk_points + 1)
        for k in chunks:
            shared = self._is_shared(k)
            # A rewritten chunk is not done until its new marker exists: a crash in between
            # must leave it missing, not "done" with half old, half new (or unlinked) files.
            self._root.remove_file(self._marker(k))
            if shared:  # copy-on-write: never write through a link into the parent's file
                for name in POINT_ARRAYS:
                    self._root.unshare(f"{self.data_path}/{name}/{chunk_key(name, k)}")
        group = self.group
        values = {"point_ids": point_ids, "xyz": xyz, "sums": sums, "counts": counts, "descriptors": descriptors}
        for name, value in values.items():
            group[name][start:stop] = value
        for k in chunks:  # markers last: a chunk is done only once all its arrays are written
            s, e = k * self.chunk_points - start, min((k + 1) * self.chunk_points, stop) - start
            rec = {"chunk": k, "start": start + s, "stop": start + e, "shared": False, "written": utc_now(),
                   "checksum": chunk_checksum(*(v[s:e] for v in values.values())),
                   "num_observations": int(counts[s:e].sum(dtype=np.int64)),
                   "first_id": int(point_ids[s]), "last_id": int(point_ids[e - 1])}
            self._root.write_atomic(self._marker(k), to_json(rec))
        logger.debug("%s: wrote points %d-%d", self.staging_id, start, stop)

    def release(self, start: int, stop: int) -> list[int]:
        """Update writers: stop sharing the chunks of [start, stop) (whole chunks) with the parent.
        Their marker goes first, then their files (unlinked: the parent's names stay), so they
        count as missing until written, for jobs whose writer skips written ranges (the map
        update hands touched chunks to the build's reduce). Returns the chunks released."""
        self._check_aligned(start, stop)
        released = []
        for k in range(start // self.chunk_points, (stop - 1) // self.chunk_points + 1):
            if self._is_shared(k):
                self._root.remove_file(self._marker(k))
                for name in POINT_ARRAYS:
                    self._root.unshare(f"{self.data_path}/{name}/{chunk_key(name, k)}")
                released.append(k)
        return released

    def read_range(self, start: int, stop: int, arrays=("point_ids", "xyz", "sums", "counts")) -> PointRange:
        """The parent version's rows [start, min(stop, parent P)) (update writers): what a touched
        range held before the update, for `new = parent + delta`. Reading the parent, not this
        version, keeps a resumed update from adding its delta twice."""
        if self.parent is None:
            raise CodebookStoreError(f"staging {self.staging_id} has no parent version to read from")
        if self._parent_reader is None:
            self._parent_reader = self.store.open(self.parent)
        parent = self._parent_reader
        stop = min(stop, parent.num_points)
        if not 0 <= start < stop:
            raise CodebookStoreError(f"range ({start}, {stop}) holds no point of parent {self.parent} "
                                     f"({parent.num_points} points)")
        return parent.read_range(start, stop, arrays)

    # ------------------------------------------------------------------ publish / abort

    def publish(self) -> str:
        """Make the version visible: check every chunk is done, record checksums and counts in
        the group's attributes, then create `versions/<id>.json` (atomically, only if absent).
        Returns the new version id (v000001, v000002, ... in publication order)."""
        records = self._chunk_records()
        ranges = self.chunk_ranges()
        missing = [r for k, r in enumerate(ranges) if k not in records]
        if missing:
            raise IncompleteVersionError(
                f"cannot publish staging {self.staging_id}: {len(missing)} of {len(ranges)} point ranges were "
                f"never written (first: {missing[:3]}); write them (see missing_ranges()) or abort()"
            )
        chunks = [records[k] for k in range(len(ranges))]
        for k in range(1, len(chunks)):
            if chunks[k]["first_id"] <= chunks[k - 1]["last_id"]:
                raise CodebookStoreError(f"staging {self.staging_id}: point ids are not increasing across chunks "
                                         f"{k - 1} and {k} ({chunks[k - 1]['last_id']} then {chunks[k]['first_id']})")
        already = self.store._version_of_data(self.data_path)
        if already is not None:  # published before a crash that left the staging record behind
            self._root.remove_tree(f"{STAGING}/{self.staging_id}")
            return already
        self._check_written(chunks)
        num_obs = sum(int(c["num_observations"]) for c in chunks)
        group = self.group
        meta = dict(group.attrs["meta"])
        meta["num_observations"] = num_obs
        table = [{key: c[key] for key in ("checksum", "num_observations", "first_id", "last_id")} for c in chunks]
        while True:
            existing = [n for n in map(version_number, self.store._manifest_names()) if n is not None]
            version = version_name(max(existing, default=0) + 1)
            published = utc_now()
            group.attrs.update({"version": version, "published": published, "meta": meta,
                                "num_observations": num_obs, "checksum_algorithm": CHECKSUM, "chunks": table})
            manifest = {"format": "fuseloc-codebook-store-version", "version": version, "data": self.data_path,
                        "parent": self.parent, "num_points": self.num_points, "dim": self.dim,
                        "created": self.record["created"], "published": published}
            if self._root.create_exclusive(f"{VERSIONS}/{version}.json", to_json(manifest)):
                break  # else another publisher took that number: take the next one
        self._root.remove_tree(f"{STAGING}/{self.staging_id}")
        self._group = None
        logger.info("published codebook version %s (%d points, %d observations) in %s",
                    version, self.num_points, num_obs, self._root.url)
        return version

    def _check_written(self, chunks: list[dict]) -> None:
        """Read back every chunk this writer wrote (not those shared with the parent, which keep
        the parent's checksums) and compare with the checksum its marker recorded when the values
        were in memory: a version whose files were damaged between write and publish is never
        published. A bad chunk loses its marker (so `missing_ranges()` lists it and a resumed job
        rewrites it) and raises CorruptChunkError. Costs one read of the written chunks."""
        from .reader import VerifiedArray  # noqa: PLC0415

        try:
            parts = [str(c["checksum"]).split("-") for c in chunks]
        except KeyError as e:
            raise CodebookStoreError(f"staging {self.staging_id}: a chunk marker lacks {e}") from None
        bad: list[int] = []

        def fail(array, chunk, rows, reason):
            bad.append(chunk)
            raise CorruptChunkError(f"{self._root.url}/{self.data_path}", version=self.staging_id, array=array,
                                    chunk=chunk, rows=rows, file=chunk_key(array, chunk), reason=reason, staged=True)

        group = zarr.open_group(self._root.zarr_store(self.data_path, read_only=True), mode="r")
        views = {name: VerifiedArray(name, group[name], [p[i] for p in parts], fail)
                 for i, name in enumerate(POINT_ARRAYS)}
        try:
            for k, (start, stop) in enumerate(self.chunk_ranges()):
                if not chunks[k].get("shared"):
                    for view in views.values():
                        view.read_rows(start, stop)
        except CorruptChunkError:
            for k in bad:
                self._root.remove_file(self._marker(k))
            raise

    def abort(self) -> None:
        """Drop the staged version and its data (the parent's shared chunk files are untouched:
        removing a hard link leaves the other name)."""
        if self.store._version_of_data(self.data_path) is not None:
            raise CodebookStoreError(f"staging {self.staging_id} was published already; use store.remove()")
        self._root.remove_tree(f"{STAGING}/{self.staging_id}")
        self._root.remove_tree(self.data_path)
        self._group = None


def _as(value, dtype, name: str, shape: tuple, integer: bool = False) -> np.ndarray:
    arr = np.asarray(value)
    check_shape(name, arr, shape)
    if integer and arr.dtype.kind not in "iu":
        raise ShapeError(f"{name}: expected integers, got {arr.dtype}")
    if arr.dtype.kind not in "iuf":
        raise ShapeError(f"{name}: expected numbers, got {arr.dtype}")
    if integer and arr.size and np.dtype(dtype).itemsize < arr.dtype.itemsize:
        info = np.iinfo(dtype)
        if arr.min() < info.min or arr.max() > info.max:
            raise ShapeError(f"{name}: values outside {np.dtype(dtype)}")
    return np.ascontiguousarray(arr, dtype=dtype)

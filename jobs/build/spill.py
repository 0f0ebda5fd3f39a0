"""The build's spill folder: shard inputs, per-range partial sums (Arrow), markers, point tables.

    <spill>/build.json                          what is being built (fingerprint, staging id, version)
    <spill>/fit.npz                             the fitted global model and truncation state
    <spill>/shards/shard-000042.npz             a shard's input (image path: names, observations)
    <spill>/shards/shard-000042.done            marker: the shard's partials are all in place
    <spill>/attempts/shard-000042.2             the shard's 2nd start in this run (`start_attempt`)
    <spill>/globals/shard-000042.npz            the shard's database global descriptors (image path)
    <spill>/points/range-000007.npz             point_ids, xyz (and expected counts) of one range
    <spill>/partials/range-000007/shard-000042.arrow     shard 42's partial sums for range 7

A partial file (Arrow IPC file format, uncompressed: ~40x faster to write than Parquet for
float32 columns that do not compress) holds, for every point of its range that the shard observes, the row offset
within the range (`offset` int32), the number of observations (`count` int32) and the sum of
their fused descriptors (`sums`, fixed-size list of D float32). Every file is written under a
temporary name and moved into place with `os.replace`; a shard's `.done` marker is written
last, so a marker means all of the shard's partials (and globals) are complete, and a killed
shard is simply redone: shards are deterministic, so the redo overwrites the same files.
"""
from __future__ import annotations

import json
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.ipc  # noqa: F401  (pa.ipc)

from ...core.errors import FormatError, FuseLocError, ShapeError
from ...core.shapes import check_shape
from ...storage.atomic import atomic_output

PARTIAL_SUFFIX = ".arrow"


class SpillMismatchError(FuseLocError):
    """The spill folder belongs to another build (other inputs or configuration)."""


class WorkerRetriesExceeded(FuseLocError):
    """A shard's worker died on every attempt `BuildConfig.worker_retries` allows."""


def _atomic(path: Path, write) -> Path:
    """Run `write(tmp_path)` and move the result to `path` (readers see all of it or nothing)."""
    with atomic_output(path) as tmp:
        write(str(tmp))  # a str: pa.OSFile does not take a Path
    return path


def _save_npz(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    def write(tmp):
        with open(tmp, "wb") as f:
            np.savez(f, **arrays)
    return _atomic(path, write)


def _load_npz(path: Path) -> dict[str, np.ndarray]:
    try:
        with np.load(path, allow_pickle=False) as data:
            return {k: data[k] for k in data.files}
    except (OSError, ValueError, EOFError) as e:
        raise FormatError(path, None, f"unreadable spill file ({type(e).__name__}: {e})") from None


class SpillDir:
    """Paths and small records of one build's spill folder (see the module doc)."""

    def __init__(self, root: str | Path):
        self.root = Path(root)

    # --- build record
    @property
    def record_path(self) -> Path:
        return self.root / "build.json"

    def read_record(self) -> dict:
        if not self.record_path.is_file():
            return {}
        try:
            return json.loads(self.record_path.read_text())
        except json.JSONDecodeError as e:
            raise FormatError(self.record_path, e.lineno, f"not valid JSON: {e.msg}") from None

    def write_record(self, record: dict) -> None:
        _atomic(self.record_path, lambda tmp: Path(tmp).write_text(json.dumps(record, indent=1, sort_keys=True)))

    def claim(self, fingerprint: str, store_url: str) -> dict:
        """The build record, created for this build or checked to be this build's."""
        record = self.read_record()
        if not record:
            record = {"fingerprint": fingerprint, "store": store_url, "created": time.time()}
            self.write_record(record)
        elif record.get("fingerprint") != fingerprint or record.get("store") != store_url:
            raise SpillMismatchError(
                f"spill folder {self.root} belongs to another build (store {record.get('store')!r}, "
                f"fingerprint {record.get('fingerprint')}; this one: {store_url!r}, {fingerprint}): "
                "delete it or pick another --spill-dir")
        return record

    # --- shards
    def shard_input(self, shard: int) -> Path:
        return self.root / "shards" / f"shard-{shard:06d}.npz"

    def shard_marker(self, shard: int) -> Path:
        return self.root / "shards" / f"shard-{shard:06d}.done"

    def shard_globals(self, shard: int) -> Path:
        return self.root / "globals" / f"shard-{shard:06d}.npz"

    def shard_done(self, shard: int) -> dict | None:
        path = self.shard_marker(shard)
        return json.loads(path.read_text()) if path.is_file() else None

    def mark_shard_done(self, shard: int, **info) -> dict:
        record = {"shard": shard, "token": uuid.uuid4().hex, "finished": time.time(), **info}
        _atomic(self.shard_marker(shard), lambda tmp: Path(tmp).write_text(json.dumps(record)))
        return record

    # --- attempts: the retry bound of the map stage. Ray Data retries a map task whose worker
    # died (and restarts a dead actor) without limit by default, and Ray 2.61 deprecates the
    # per-transform `ray_remote_args` (max_retries, max_restarts, max_task_retries) that bounded
    # it; so each start of an unfinished shard is counted here, in the folder every worker
    # shares, and a shard started more than `worker_retries + 1` times fails with a clear error
    # instead of crashing its worker forever (e.g. out of memory).
    def attempt_path(self, shard: int, attempt: int) -> Path:
        return self.root / "attempts" / f"shard-{shard:06d}.{attempt}"

    def reset_attempts(self) -> None:
        """Forget the starts counted by an earlier run (a re-run gets the whole retry budget)."""
        shutil.rmtree(self.root / "attempts", ignore_errors=True)

    def start_attempt(self, shard: int, worker_retries: int, what: str = "") -> int:
        """Count one more start of unfinished `shard`; returns its number (1: the first start).

        Every earlier start of this run ended without the shard's marker, so its worker died
        (a FuseLocError is reported, not retried). Raises WorkerRetriesExceeded, naming the
        shard and `what` it holds, for a start beyond `worker_retries` retries."""
        (self.root / "attempts").mkdir(parents=True, exist_ok=True)
        attempt = 1
        while True:  # O_EXCL: two workers never get the same number, a killed one leaves no partial count
            try:
                os.close(os.open(self.attempt_path(shard, attempt), os.O_CREAT | os.O_EXCL | os.O_WRONLY))
                break
            except FileExistsError:
                attempt += 1
        if attempt > worker_retries + 1:
            given = self.shard_input(shard)
            raise WorkerRetriesExceeded(
                f"shard {shard}{f' ({what})' if what else ''}: its worker died on each of its {attempt - 1} attempt(s) "
                f"(worker_retries={worker_retries}); a crash that repeats is not transient, e.g. out of memory "
                f"(give workers more memory or put fewer images in a shard)"
                f"{f'; shard input {given}' if given.is_file() else ''}")
        return attempt

    def save_shard_input(self, shard: int, arrays: dict[str, np.ndarray]) -> Path:
        return _save_npz(self.shard_input(shard), arrays)

    def load_shard_input(self, shard: int) -> dict[str, np.ndarray]:
        return _load_npz(self.shard_input(shard))

    def save_globals(self, shard: int, names: np.ndarray, image_ids: np.ndarray, descriptors: np.ndarray) -> Path:
        return _save_npz(self.shard_globals(shard), {"names": np.asarray(names, dtype=str),
                                                     "image_ids": np.asarray(image_ids, np.int64),
                                                     "descriptors": np.asarray(descriptors, np.float32)})

    def load_globals(self, shard: int) -> dict[str, np.ndarray]:
        return _load_npz(self.shard_globals(shard))

    # --- what the driver fitted (global model, truncation): reused by a resumed build
    @property
    def fit_path(self) -> Path:
        return self.root / "fit.npz"

    def save_fit(self, arrays: dict[str, np.ndarray]) -> Path:
        return _save_npz(self.fit_path, arrays)

    def load_fit(self) -> dict[str, np.ndarray] | None:
        return _load_npz(self.fit_path) if self.fit_path.is_file() else None

    # --- point tables
    def points(self, k: int) -> Path:
        return self.root / "points" / f"range-{k:06d}.npz"

    def save_points(self, k: int, point_ids: np.ndarray, xyz: np.ndarray, expected_counts: np.ndarray | None) -> Path:
        arrays = {"point_ids": np.asarray(point_ids, np.int64), "xyz": np.asarray(xyz, np.float64)}
        if expected_counts is not None:
            arrays["expected_counts"] = np.asarray(expected_counts, np.int64)
        return _save_npz(self.points(k), arrays)

    def load_points(self, k: int) -> dict[str, np.ndarray]:
        path = self.points(k)
        if not path.is_file():
            raise FuseLocError(f"spill folder {self.root} lacks the point table of range {k} ({path})")
        return _load_npz(path)

    # --- partials
    def partial(self, k: int, shard: int) -> Path:
        return self.root / "partials" / f"range-{k:06d}" / f"shard-{shard:06d}{PARTIAL_SUFFIX}"

    def partial_files(self, k: int) -> list[Path]:
        folder = self.root / "partials" / f"range-{k:06d}"
        return sorted(folder.glob(f"shard-*{PARTIAL_SUFFIX}")) if folder.is_dir() else []

    # --- observations of skipped (unreadable) images: counted against the tracks, not summed
    def skipped(self, k: int, shard: int) -> Path:
        return self.root / "partials" / f"range-{k:06d}" / f"skipped-shard-{shard:06d}.npz"

    def skipped_counts(self, k: int, n: int) -> np.ndarray:
        """Observations `[n]` int64 per point of range k that skipped images would have added."""
        counts = np.zeros(n, np.int64)
        folder = self.root / "partials" / f"range-{k:06d}"
        for path in sorted(folder.glob("skipped-shard-*.npz")) if folder.is_dir() else []:
            data = _load_npz(path)
            np.add.at(counts, data["offsets"], data["counts"])
        return counts


def preaggregate(dense_idx: np.ndarray, descriptors: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per-point partial sums of one shard's observations.

    dense_idx `[B]` int (row of each observation's point in the sorted point ids),
    descriptors `[B x D]` float32 -> (points `[U]` int64 increasing, counts `[U]` int32,
    sums `[U x D]` float32), U = number of distinct points. Within a point, observations are
    summed in shard order, in float32 (as the reference builder does).
    """
    dense_idx = np.asarray(dense_idx, dtype=np.int64)
    check_shape("dense indices", dense_idx, (None,))
    descriptors = check_shape("fused descriptors", np.asarray(descriptors, dtype=np.float32), (len(dense_idx), None))
    if not len(dense_idx):
        return np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros((0, descriptors.shape[1]), np.float32)
    order = np.argsort(dense_idx, kind="stable")
    sorted_idx = dense_idx[order]
    starts = np.flatnonzero(np.r_[True, sorted_idx[1:] != sorted_idx[:-1]])
    points = sorted_idx[starts]
    counts = np.diff(np.r_[starts, len(sorted_idx)]).astype(np.int32)
    # Level r adds every point's r-th observation: one vectorised add per level (levels = the
    # largest count in the shard, small), much faster than np.add.reduceat over rows.
    group = np.repeat(np.arange(len(points)), counts)
    rank = np.arange(len(sorted_idx)) - np.repeat(starts, counts)
    sums = descriptors[order[starts]]
    for r in range(1, int(counts.max())):
        at = rank == r
        sums[group[at]] += descriptors[order[at]]
    return points, counts, np.ascontiguousarray(sums, dtype=np.float32)


def spill_partials(spill: SpillDir, shard: int, dense_idx: np.ndarray, descriptors: np.ndarray,
                   chunk_points: int, num_points: int) -> list[int]:
    """Pre-aggregate a shard and write one partial file per range it touches; returns the ranges.

    dense_idx `[B]`, descriptors `[B x D]` (see `preaggregate`); range = dense index // chunk_points.
    """
    points, counts, sums = preaggregate(dense_idx, descriptors)
    if len(points) and (points[0] < 0 or points[-1] >= num_points):
        raise ShapeError(f"shard {shard}: point index {points[-1] if points[-1] >= num_points else points[0]} "
                         f"outside the map's {num_points} points")
    ranges = points // chunk_points
    bounds = np.flatnonzero(np.r_[True, ranges[1:] != ranges[:-1], True]) if len(points) else np.zeros(1, np.int64)
    written = []
    for s, e in zip(bounds[:-1], bounds[1:]):
        k = int(ranges[s])
        write_partial(spill.partial(k, shard), (points[s:e] - k * chunk_points).astype(np.int32), counts[s:e], sums[s:e])
        written.append(k)
    return written


def spill_skipped(spill: SpillDir, shard: int, dense_idx: np.ndarray, chunk_points: int) -> list[int]:
    """Record per range how many observations `[B]` (dense indices) a shard's skipped images
    had, so the reduce's track-length check still holds; returns the ranges written."""
    points, counts = np.unique(np.asarray(dense_idx, np.int64), return_counts=True)
    written = []
    for k in np.unique(points // chunk_points):
        at = points // chunk_points == k
        _save_npz(spill.skipped(int(k), shard), {"offsets": points[at] - int(k) * chunk_points, "counts": counts[at]})
        written.append(int(k))
    return written


def write_partial(path: Path, offsets: np.ndarray, counts: np.ndarray, sums: np.ndarray) -> Path:
    """One partial file: offsets `[U]` int32, counts `[U]` int32, sums `[U x D]` float32."""
    d = sums.shape[1]
    table = pa.table({
        "offset": pa.array(offsets, pa.int32()),
        "count": pa.array(counts, pa.int32()),
        "sums": pa.FixedSizeListArray.from_arrays(pa.array(np.ascontiguousarray(sums).reshape(-1)), d),
    })
    def write(tmp):
        with pa.OSFile(tmp, "wb") as sink, pa.ipc.new_file(sink, table.schema) as out:
            out.write_table(table)
    return _atomic(path, write)


def read_partials(paths: list[Path], dim: int) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray]]:
    """(offsets `[U]`, counts `[U]`, sums `[U x D]`) of each partial file, one file at a time."""
    for path in paths:
        try:
            # memory-mapped: the numpy views below read the page cache without a copy, and
            # keep the mapping alive for as long as they are referenced
            with pa.memory_map(str(path), "r") as source:
                table = pa.ipc.open_file(source).read_all()
                offsets = table.column("offset").to_numpy()
                counts = table.column("count").to_numpy()
                sums = table.column("sums").combine_chunks().flatten().to_numpy().reshape(-1, dim)
        except (pa.ArrowException, KeyError, ValueError, OSError) as e:
            raise FormatError(path, None, f"unreadable partial file ({type(e).__name__}: {e})") from None
        yield offsets, counts, sums

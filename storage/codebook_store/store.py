"""The versioned, chunked Zarr codebook store (docs/codebook-format.md is the format spec).

    >>> store = CodebookStore("/maps/aachen")            # or "memory://x", "s3://bucket/maps/aachen"
    >>> writer = store.begin(num_points, dim, meta=meta, db_names=names, db_global=g)  # doctest: +SKIP
    >>> for start, stop in writer.chunk_ranges():          # any processes, disjoint ranges
    ...     writer.write_range(start, stop, point_ids=..., xyz=..., sums=..., counts=...)  # doctest: +SKIP
    >>> version = writer.publish()                          # atomic: v000001, v000002, ...
    >>> codebook = store.open().to_codebook()               # latest published version  # doctest: +SKIP
"""
from __future__ import annotations

import calendar
import json
import logging
import time
from collections.abc import Mapping
from pathlib import Path

import numpy as np
import zarr
from zarr.codecs import BloscCodec

from ...core.codebook import Codebook
from ...core.errors import FormatError, ShapeError
from ...core.shapes import check_shape
from .backend import Root, open_root
from .layout import (
    DATA,
    DEFAULT_CHUNK_POINTS,
    FORMAT_VERSION,
    POINT_ARRAYS,
    STAGING,
    STORE_FILE,
    STORE_FORMAT,
    TRANSFORM,
    VERSION_FORMAT,
    VERSIONS,
    CodebookStoreError,
    CorruptVersionError,
    EmptyStoreError,
    StagingNotFound,
    VersionNotFound,
    chunk_crcs,
    chunk_key,
    from_json,
    new_staging_id,
    to_json,
    utc_now,
    version_number,
)
from .reader import CodebookReader
from .writer import VersionWriter

logger = logging.getLogger(__name__)

# docs/dependencies.md: lz4 costs next to nothing; zstd halves fp16 write speed for ~15% less disk.
COMPRESSOR = BloscCodec(cname="lz4", clevel=5, shuffle="shuffle")
NAMES_CHUNK = 65536


def _fuseloc_version() -> str:
    try:
        from importlib.metadata import version  # noqa: PLC0415

        return version("fuseloc")
    except Exception:  # noqa: BLE001 (running from a source tree without metadata)
        return "unknown"


class CodebookStore:
    """Versions of one map's codebook under a root folder or fsspec URL.

    `storage_options` go to fsspec for URLs (e.g. S3 credentials or endpoint)."""

    def __init__(self, url_or_path: str | Path, *, storage_options: dict | None = None):
        self.root: Root = open_root(url_or_path, storage_options)

    @property
    def url(self) -> str:
        return self.root.url

    def __repr__(self) -> str:
        return f"CodebookStore({self.url!r})"

    # ------------------------------------------------------------------ published versions

    def _manifest_names(self) -> list[str]:
        return [n[:-5] for n in self.root.list(VERSIONS) if n.endswith(".json")]

    def versions(self) -> list[str]:
        """Published version ids, oldest first (ids sort in publication order)."""
        return sorted(n for n in self._manifest_names() if version_number(n) is not None)

    def latest(self) -> str | None:
        """The most recently published version, None for an empty store."""
        versions = self.versions()
        return versions[-1] if versions else None

    def manifest(self, version: str) -> dict:
        """The published manifest of `version` (VersionNotFound if there is none)."""
        data = self.root.read_bytes(f"{VERSIONS}/{version}.json") if version_number(str(version)) is not None else None
        if data is None:
            known = self.versions()
            raise VersionNotFound(f"no codebook version {version!r} in {self.url}; published: "
                                  f"{', '.join(known[-10:]) if known else 'none'}")
        return from_json(data, f"{self.url}/{VERSIONS}/{version}.json")

    def open(self, version: str | None = None) -> CodebookReader:
        """A read-only view of `version` (None: the latest published one).

        Refuses a version whose chunk files are missing or empty (CorruptChunkError, from one
        listing of its data folder); every read through the reader then checks the chunks it
        reads against their recorded CRC-32s (flipped or truncated bytes raise CorruptChunkError
        naming the array and chunk). docs/codebook-format.md, "Integrity"."""
        self._check_store_file()
        if version is None:
            version = self.latest()
            if version is None:
                raise EmptyStoreError(f"no published codebook version in {self.url} (empty store: build a map first)")
        manifest = self.manifest(version)
        where = f"{self.url}/{manifest['data']}"
        try:
            group = zarr.open_group(self.root.zarr_store(manifest["data"], read_only=True), mode="r")
        except (FileNotFoundError, zarr.errors.GroupNotFoundError) as e:
            raise FormatError(where, None, f"version {version} is published but its data is missing ({e})") from e
        except (ValueError, json.JSONDecodeError) as e:  # a damaged zarr.json
            raise CorruptVersionError(where, None, f"version {version}: its metadata cannot be read ({e})") from e
        return CodebookReader(version, group, where, files=self.root.file_sizes(manifest["data"]))

    def _version_of_data(self, data_path: str) -> str | None:
        for v in self.versions():
            try:
                if self.manifest(v)["data"] == data_path:
                    return v
            except VersionNotFound:  # removed meanwhile
                continue
        return None

    # ------------------------------------------------------------------ store marker

    def _check_store_file(self) -> None:
        data = self.root.read_bytes(STORE_FILE)
        if data is None:
            return
        info = from_json(data, f"{self.url}/{STORE_FILE}")
        if info.get("format") != STORE_FORMAT:
            raise FormatError(f"{self.url}/{STORE_FILE}", None, f"not a FuseLoc codebook store (format "
                                                                 f"{info.get('format')!r})")
        if int(info.get("format_version", -1)) > FORMAT_VERSION:
            raise FormatError(f"{self.url}/{STORE_FILE}", None, f"store format version {info['format_version']} "
                                                                 f"is newer than this FuseLoc reads ({FORMAT_VERSION})")

    def _ensure_store_file(self) -> None:
        self._check_store_file()
        self.root.create_exclusive(STORE_FILE, to_json({"format": STORE_FORMAT, "format_version": FORMAT_VERSION,
                                                        "created": utc_now()}))

    # ------------------------------------------------------------------ staging

    def begin(self, num_points: int, dim: int, *, parent: str | None = None, meta: dict,
              chunk_points: int | None = None, db_names=None, db_global: np.ndarray | None = None,
              transform_arrays: Mapping[str, Mapping[str, np.ndarray]] | None = None) -> VersionWriter:
        """Stage a new version of `num_points` points with `dim`-D descriptors (invisible to
        readers until `publish()`).

        meta: the Codebook meta dict (JSON-able). db_names `[M]` str and db_global `[M x G]`
        float16/float32: database images and their untruncated global descriptors.
        transform_arrays: {"truncation": Truncation.state(), "global_state": {...}} (any parts).
        parent: the version this one derives from (recorded only; see begin_update)."""
        num_points, dim = int(num_points), int(dim)
        chunk_points = DEFAULT_CHUNK_POINTS if chunk_points is None else int(chunk_points)
        if num_points < 1 or dim < 1 or chunk_points < 1:
            raise CodebookStoreError(f"num_points ({num_points}), dim ({dim}) and chunk_points ({chunk_points}) "
                                     "must be positive")
        if parent is not None:
            self.manifest(parent)
        try:
            meta = json.loads(json.dumps(meta))
        except (TypeError, ValueError) as e:
            raise CodebookStoreError(f"meta must be JSON-serialisable: {e}") from e
        if not isinstance(meta, dict):
            raise CodebookStoreError("meta must be a dict")
        names, db_global = _check_db(db_names, db_global)
        self._ensure_store_file()
        staging_id = new_staging_id()
        data_path = f"{DATA}/{staging_id}"
        record = {"format": STORE_FORMAT, "staging_id": staging_id, "data": data_path, "num_points": num_points,
                  "dim": dim, "chunk_points": chunk_points, "parent": parent, "created": utc_now()}
        group = zarr.open_group(self.root.zarr_store(data_path, read_only=False), mode="w-")
        group.attrs.update({"format": VERSION_FORMAT, "format_version": FORMAT_VERSION, "meta": meta,
                            "num_points": num_points, "dim": dim, "chunk_points": chunk_points, "parent": parent,
                            "created": record["created"], "fuseloc_version": _fuseloc_version(),
                            "staging_id": staging_id, "num_db_images": len(names),
                            "global_dim": int(db_global.shape[1])})
        for name, (dtype, trailing) in POINT_ARRAYS.items():
            extra = () if trailing is None else ((dim if trailing == "D" else trailing),)
            group.create_array(name, shape=(num_points, *extra), chunks=(chunk_points, *extra), dtype=dtype,
                               compressors=COMPRESSOR, fill_value=0, dimension_names=("point", *("col",) * len(extra)))
        m, g = db_global.shape
        group.create_array("db_global", shape=(m, g), chunks=(max(1, min(m, NAMES_CHUNK)), max(1, g)),
                           dtype=db_global.dtype, compressors=COMPRESSOR, fill_value=0)
        names_arr = group.create_array("db_names", shape=(m,), chunks=(max(1, min(m, NAMES_CHUNK)),), dtype=str)
        if m:
            group["db_global"][...] = db_global
            names_arr[...] = np.asarray(names, dtype=object)
        rows = max(1, min(m, NAMES_CHUNK))
        checksums = {"db_global": chunk_crcs(db_global, rows), "db_names": chunk_crcs(np.asarray(names, dtype=str), rows),
                     **_write_transform(group, transform_arrays or {})}
        group.attrs["array_checksums"] = checksums  # the per-point arrays' are recorded at publish
        self.root.write_atomic(f"{STAGING}/{staging_id}/writer.json", to_json(record))  # last: now resumable
        logger.info("staging %s: %d points x %d, chunks of %d, in %s", staging_id, num_points, dim,
                    chunk_points, self.url)
        return VersionWriter(self, staging_id, record)

    def begin_update(self, parent_version: str, new_num_points: int, *, meta: dict | None = None,
                     db_names=None, db_global: np.ndarray | None = None,
                     transform_arrays: Mapping[str, Mapping[str, np.ndarray]] | None = None) -> VersionWriter:
        """Stage a child of `parent_version` with `new_num_points` points, same dim and chunking.

        Every chunk whose point range is the same in parent and child starts out *shared*: its
        files are hard links to the parent's (local stores; server-side copies on fsspec URLs)
        and it counts as written. Write the touched chunks (and the new ones) with write_range,
        which unlinks a shared chunk before writing (copy-on-write), so the parent's files never
        change. `writer.read_range` reads the parent's rows. meta, db_names/db_global and
        transform_arrays default to the parent's."""
        parent = self.open(parent_version)
        transform = parent.transform_arrays() if transform_arrays is None else transform_arrays
        if db_names is None and db_global is None:
            db_names, db_global = parent.db_names, parent.db_global[...]
        writer = self.begin(new_num_points, parent.dim, parent=parent_version, meta=parent.meta if meta is None else meta,
                            chunk_points=parent.chunk_points, db_names=db_names, db_global=db_global,
                            transform_arrays=transform)
        src, dst = self.manifest(parent_version)["data"], writer.data_path
        c = parent.chunk_points
        shared = 0
        for k, (start, stop) in enumerate(writer.chunk_ranges()):
            if stop != min(start + c, parent.num_points):
                continue  # this chunk's extent differs from the parent's: it must be written
            for name in POINT_ARRAYS:
                key = chunk_key(name, k)
                if self.root.exists(f"{src}/{name}/{key}"):  # zarr leaves all-fill chunks unwritten
                    self.root.share_file(f"{src}/{name}/{key}", f"{dst}/{name}/{key}")
            rec = dict(parent.attrs["chunks"][k], chunk=k, start=start, stop=stop, shared=True, written=utc_now())
            self.root.write_atomic(writer._marker(k), to_json(rec))
            shared += 1
        logger.info("update of %s: %d of %d chunks shared (%s)", parent_version, shared, len(writer.chunk_ranges()),
                    "hard links" if self.root.supports_links else "copies")
        return writer

    def staging(self) -> list[str]:
        """Staging ids of versions begun but neither published nor aborted."""
        return [s for s in self.root.list(STAGING) if self.root.exists(f"{STAGING}/{s}/writer.json")]

    def resume(self, staging_id: str) -> VersionWriter:
        """The writer of a staged version (e.g. after the job that began it was killed);
        `missing_ranges()` says what is left to write."""
        data = self.root.read_bytes(f"{STAGING}/{staging_id}/writer.json")
        if data is None:
            raise StagingNotFound(f"no staged codebook version {staging_id!r} in {self.url} (published, aborted "
                                  f"or never begun); staged: {', '.join(self.staging()) or 'none'}")
        return VersionWriter(self, staging_id, from_json(data, f"{self.url}/{STAGING}/{staging_id}/writer.json"))

    # ------------------------------------------------------------------ convenience

    def write_codebook(self, codebook: Codebook, *, chunk_points: int | None = None,
                       parent: str | None = None) -> str:
        """Publish an in-memory Codebook as a new version; returns its id."""
        codebook.validate()
        writer = self.begin(codebook.num_points, codebook.dim, parent=parent, meta=codebook.meta,
                            chunk_points=chunk_points, db_names=codebook.db_image_names, db_global=codebook.db_global,
                            transform_arrays={"truncation": codebook.truncation_state,
                                              "global_state": codebook.global_state})
        try:
            for start, stop in writer.chunk_ranges():
                writer.write_range(start, stop, point_ids=codebook.point_ids[start:stop], xyz=codebook.xyz[start:stop],
                                   sums=codebook.sums[start:stop], counts=codebook.counts[start:stop])
            return writer.publish()
        except BaseException:
            writer.abort()
            raise

    # ------------------------------------------------------------------ removal

    def remove(self, version: str, *, force: bool = False) -> None:
        """Unpublish `version` and delete its data. The latest version is kept unless `force`.
        Deleting the manifest first makes it vanish for new readers at once; children's shared
        chunks survive (they are separate hard links or copies). Readers that already opened the
        version may fail on chunks they had not read yet."""
        self.manifest(version)
        if version == self.latest() and not force:
            raise CodebookStoreError(f"{version} is the latest version of {self.url}: readers open it by "
                                     "default; pass force=True to remove it anyway")
        data = self.manifest(version)["data"]
        self.root.remove_file(f"{VERSIONS}/{version}.json")
        self.root.remove_tree(data)
        logger.info("removed codebook version %s from %s", version, self.url)

    def gc(self, keep: int = 1, *, stale_staging_s: float | None = None, orphan_age_s: float = 3600.0) -> list[str]:
        """Keep the `keep` newest versions and remove the older ones; delete data folders that no
        manifest or staging record references (crash leftovers) once they are `orphan_age_s` old
        (a `begin` in progress creates its data folder just before its staging record); with
        `stale_staging_s`, abort staged versions begun more than that many seconds ago. Returns
        the removed version ids."""
        if keep < 1:
            raise CodebookStoreError(f"gc(keep={keep}): at least the latest version must be kept")
        removed = self.versions()[:-keep]
        for v in removed:
            self.remove(v, force=True)
        if stale_staging_s is not None:
            for s in self.staging():
                if _age_s(s) > stale_staging_s:
                    logger.info("gc: aborting stale staging %s", s)
                    self.resume(s).abort()
        referenced = {self.manifest(v)["data"] for v in self.versions()}
        referenced |= {f"{DATA}/{s}" for s in self.root.list(STAGING)}
        for name in self.root.list(DATA):
            if f"{DATA}/{name}" not in referenced and _age_s(name) > orphan_age_s:
                logger.info("gc: deleting unreferenced data %s/%s", DATA, name)
                self.root.remove_tree(f"{DATA}/{name}")
        return removed


def _age_s(staging_id: str) -> float:
    """Seconds since the staging id's UTC timestamp (infinite for names without one)."""
    try:
        return time.time() - calendar.timegm(time.strptime(staging_id.split("-")[0], "s%Y%m%dT%H%M%SZ"))
    except ValueError:
        return float("inf")


def _check_db(db_names, db_global) -> tuple[list[str], np.ndarray]:
    """Database names `[M]` and global descriptors `[M x G]` (float16 kept, others -> float32)."""
    names = [] if db_names is None else [str(n) for n in np.asarray(db_names).reshape(-1)]
    if db_global is None:
        if names:
            raise ShapeError(f"db_names lists {len(names)} images but db_global is missing")
        return names, np.zeros((0, 0), np.float32)
    g = np.asarray(db_global)
    if g.dtype.kind != "f":
        raise ShapeError(f"db_global: expected floats, got {g.dtype}")
    check_shape("db_global", g, (len(names), None))
    if len(set(names)) != len(names):
        raise ShapeError("db_names contains duplicate image names")
    return names, g if g.dtype == np.float16 else g.astype(np.float32)


def _write_transform(group: zarr.Group, parts: Mapping[str, Mapping[str, np.ndarray]]) -> dict[str, list[str]]:
    """transform/<part>/<key>: numeric arrays as zarr arrays (one chunk each: they are small);
    string values (e.g. the truncation's name) in <part>'s `strings` attribute, as JSON.
    Returns {"transform/<part>/<key>": [CRC-32]} of the arrays written."""
    checksums: dict[str, list[str]] = {}
    if not parts:
        return checksums
    tgroup = group.create_group(TRANSFORM)
    for part_name, state in parts.items():
        part = tgroup.create_group(part_name)
        strings = {}
        for key, value in state.items():
            arr = np.asarray(value)
            if arr.dtype.kind == "U":
                strings[key] = arr.tolist()
            elif arr.dtype.kind in "biuf":
                a = part.create_array(key, shape=arr.shape, chunks=tuple(max(1, s) for s in arr.shape),
                                      dtype=arr.dtype, compressors=COMPRESSOR, fill_value=0)
                a[...] = arr
                checksums[f"{TRANSFORM}/{part_name}/{key}"] = chunk_crcs(arr, max(1, arr.shape[0]) if arr.ndim else 1)
            else:
                raise ShapeError(f"transform {part_name}/{key}: cannot store dtype {arr.dtype}")
        if strings:
            part.attrs["strings"] = strings
    return checksums


# ----------------------------------------------------------------------------- stages


def import_codebook(codebook_path: str | Path, store_url: str | Path, *, chunk_points: int | None = None,
                    parent: str | None = None) -> str:
    """hloc-style stage: a reference `.npz` codebook (storage.codebook_file) -> a new published
    version in the store at `store_url`. Returns the version id."""
    from ..codebook_file import load_codebook  # noqa: PLC0415

    return CodebookStore(store_url).write_codebook(load_codebook(codebook_path), chunk_points=chunk_points,
                                                   parent=parent)


def export_codebook(store_url: str | Path, out_path: str | Path, version: str | None = None) -> Path:
    """hloc-style stage: one version (None: the latest) -> a reference `.npz` codebook. Returns
    `out_path`."""
    from ..codebook_file import save_codebook  # noqa: PLC0415

    return save_codebook(CodebookStore(store_url).open(version).to_codebook(), out_path)

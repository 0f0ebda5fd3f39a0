"""Integrity on every read: a published codebook version whose chunk files were damaged (bytes
flipped, a file deleted, truncated or emptied) is refused by `CodebookStore.open` or by the read
that meets the damage, with a CorruptChunkError naming the array and the chunk, while the
store's other versions keep loading. A staged version damaged before publication is never
published. Real zarr stores on disk (and fsspec's memory filesystem where marked), damaged the
way a disk, a partial copy or a careless operator damages them.
"""
from __future__ import annotations

import os
import uuid
from pathlib import Path

import numpy as np
import pytest
import zarr
from test_codebook_store import CHUNK, assert_codebooks_equal, begin_for, make_codebook, write_ranges

from fuseloc.core.errors import FuseLocError
from fuseloc.storage.codebook_store import CodebookStore, CorruptChunkError, CorruptVersionError
from fuseloc.storage.codebooks import open_codebook


def damage(path: Path, kind: str) -> None:
    raw = path.read_bytes()
    if kind == "flip":  # 64 bytes inverted inside the compressed payload (after blosc's header)
        b = bytearray(raw)
        b[32:96] = bytes(x ^ 0xFF for x in b[32:96])
        path.write_bytes(bytes(b))
    elif kind == "delete":
        path.unlink()
    elif kind == "truncate":  # blosc decodes the frame's first half into wrong values
        path.write_bytes(raw[: len(raw) // 2])
    elif kind == "truncate-header":  # less than blosc's header: blosc's bare RuntimeError
        path.write_bytes(raw[:10])
    elif kind == "empty":
        path.write_bytes(b"")
    else:
        raise ValueError(kind)


@pytest.fixture
def two_versions(tmp_path):
    """A store on disk with v000001 (seed 0) and v000002 (seed 1), 5 chunks of 64 points each."""
    root = tmp_path / "store"
    store = CodebookStore(root)
    v1 = store.write_codebook(make_codebook(seed=0), chunk_points=CHUNK)
    v2 = store.write_codebook(make_codebook(seed=1), chunk_points=CHUNK)
    return store, root, v1, v2, root / store.manifest(v2)["data"]


def load(store: CodebookStore, version: str | None = None):
    return store.open(version).to_codebook()


@pytest.mark.parametrize("kind", ["flip", "delete", "truncate", "truncate-header", "empty"])
def test_damaged_descriptor_chunk_refuses_the_version(two_versions, kind):
    store, root, v1, v2, data = two_versions
    damage(data / "descriptors/c/2/0", kind)
    with pytest.raises(CorruptChunkError) as info:
        load(store)  # the latest, v2
    e = info.value
    assert isinstance(e, CorruptVersionError) and isinstance(e, FuseLocError)
    assert (e.version, e.array, e.chunk, e.rows, e.file) == (v2, "descriptors", 2, (128, 192), "c/2/0")
    msg = str(e)
    assert f"codebook version {v2} is corrupt: array 'descriptors', chunk 2 (points 128-192)" in msg
    assert "descriptors/c/2/0" in msg and str(data) in msg
    expected = {"flip": ("does not match its checksum", "cannot be decoded"),
                "truncate": ("does not match its checksum", "cannot be decoded"),
                "truncate-header": ("cannot be decoded (RuntimeError: error during blosc decompression",),
                "delete": ("file is missing",), "empty": ("file is empty",)}[kind]
    assert any(reason in e.reason for reason in expected), e.reason
    # every consumer's load path refuses it (the service, `fuseloc localize`, the batch job)
    with pytest.raises(CorruptChunkError, match="chunk 2"):
        open_codebook(root)
    if kind in ("delete", "empty"):  # seen in the listing: refused before any data is read
        with pytest.raises(CorruptChunkError, match="chunk 2"):
            store.open(v2)
    else:  # found by the read that meets it: the chunks before it read fine
        chunks = store.open(v2).iter_chunks()
        assert [len(next(chunks)) for _ in range(2)] == [64, 64]
        with pytest.raises(CorruptChunkError, match="chunk 2"):
            next(chunks)
    # the previous version is untouched and keeps loading
    version, book = open_codebook(root, v1)
    assert version == v1
    assert_codebooks_equal(book, make_codebook(seed=0))


@pytest.mark.parametrize("array, key, rows", [("point_ids", "c/4", (256, 300)), ("xyz", "c/0/0", (0, 64)),
                                               ("sums", "c/3/0", (192, 256)), ("counts", "c/1", (64, 128)),
                                               ("db_global", "c/0/0", (0, 5)), ("db_names", "c/0", (0, 5)),
                                               ("transform/truncation/indices", "c/0", (0, 16)),
                                               ("transform/global_state/vocabulary", "c/0/0", (0, 4))])
def test_every_array_is_checked(two_versions, array, key, rows):
    """Flipped bytes in any array of the version: per-point arrays, the database's global
    descriptors and names (heavy variant), the fitted transforms."""
    store, root, v1, v2, data = two_versions
    damage(data / array / key, "flip")
    with pytest.raises(CorruptChunkError) as info:
        load(store)
    assert (info.value.array, info.value.file, info.value.rows) == (array, key, rows)
    with pytest.raises(CorruptChunkError, match=f"array '{array}'"):
        store.open(v2).verify()
    assert_codebooks_equal(load(store, v1), make_codebook(seed=0))


def test_chunk_swapped_for_another_versions_is_refused(two_versions):
    """A valid chunk file in the wrong place (e.g. a botched copy between versions) decodes fine:
    only its checksum tells."""
    store, root, v1, v2, data = two_versions
    parent = root / store.manifest(v1)["data"]
    (data / "sums/c/1/0").write_bytes((parent / "sums/c/1/0").read_bytes())
    with pytest.raises(CorruptChunkError, match=r"array 'sums', chunk 1 \(points 64-128\).*does not match its checksum"):
        load(store)
    # a read of any range meets it: unaligned, one row, the raw array view
    reader = store.open(v2)
    with pytest.raises(CorruptChunkError):
        reader.read_range(100, 101, ("sums",))
    with pytest.raises(CorruptChunkError):
        reader.sums[70]
    assert np.array_equal(reader.sums[10:20], make_codebook(seed=1).sums[10:20])  # other chunks read


def test_all_zero_chunks_that_zarr_leaves_unwritten_are_fine(tmp_path):
    """Zarr stores no file for a chunk holding only the fill value (0): a missing file is refused
    only where the recorded checksum is not that of zeros."""
    cb = make_codebook()
    cb.xyz[:CHUNK] = 0.0  # chunk 0 of xyz is all zeros
    store = CodebookStore(tmp_path / "store")
    v = store.write_codebook(cb, chunk_points=CHUNK)
    assert not (tmp_path / "store" / store.manifest(v)["data"] / "xyz/c/0/0").exists()
    assert_codebooks_equal(store.open().verify().to_codebook(), cb)


def test_versions_without_recorded_array_checksums_still_load(two_versions):
    """Versions written before db_global/db_names/transform checksums were recorded: their
    per-point arrays are checked as before, the rest is read as is."""
    store, root, v1, v2, data = two_versions
    group = zarr.open_group(data, mode="r+")
    attrs = dict(group.attrs)
    attrs.pop("array_checksums")
    group.attrs.put(attrs)
    assert_codebooks_equal(load(store), make_codebook(seed=1))
    damage(data / "descriptors/c/0/0", "empty")
    with pytest.raises(CorruptChunkError, match="empty"):
        store.open()


def test_damaged_staged_chunk_is_never_published(tmp_path):
    """Bytes flipped in a staged version's chunk between its write and the publish (the issue's
    probe): publish reads back what it wrote, refuses, and drops that chunk's marker so a resumed
    job rewrites it; nothing becomes visible meanwhile."""
    store = CodebookStore(tmp_path / "store")
    cb = make_codebook()
    writer = begin_for(store, cb)
    write_ranges(writer, cb, writer.chunk_ranges())
    damage(tmp_path / "store" / writer.data_path / "descriptors/c/3/0", "flip")
    with pytest.raises(CorruptChunkError) as info:
        writer.publish()
    assert info.value.staged and (info.value.array, info.value.chunk) == ("descriptors", 3)
    assert f"staged codebook version {writer.staging_id} is corrupt" in str(info.value)
    assert store.versions() == []
    resumed = store.resume(writer.staging_id)
    assert resumed.missing_ranges() == [(192, 256)]
    write_ranges(resumed, cb, resumed.missing_ranges())
    v = resumed.publish()
    assert_codebooks_equal(store.open(v).to_codebook(), cb)


def test_missing_chunk_refused_on_an_object_store():
    """The same listing check through fsspec (memory://: the code path of s3:// and gs://)."""
    url = f"memory://fuseloc-integrity-{uuid.uuid4().hex}"
    store = CodebookStore(url)
    try:
        v1 = store.write_codebook(make_codebook(seed=0), chunk_points=CHUNK)
        v2 = store.write_codebook(make_codebook(seed=1), chunk_points=CHUNK)
        store.root.remove_file(f"{store.manifest(v2)['data']}/counts/c/3")
        with pytest.raises(CorruptChunkError, match=r"array 'counts', chunk 3 \(points 192-256\).*missing"):
            store.open()
        assert_codebooks_equal(store.open(v1).to_codebook(), make_codebook(seed=0))
    finally:
        store.root.remove_tree("")


def test_damaged_metadata_is_a_corrupt_version(two_versions):
    store, root, v1, v2, data = two_versions
    (data / "zarr.json").write_bytes(b'{"zarr_format": 3, "node_type": "gro')
    with pytest.raises(CorruptVersionError, match=v2):
        store.open(v2)
    assert os.path.exists(root / store.manifest(v1)["data"])
    assert_codebooks_equal(load(store, v1), make_codebook(seed=0))


def test_the_error_survives_pickling_with_its_fields(two_versions):
    """Ray sends a worker's exception to the driver by pickling it."""
    import pickle

    store, root, v1, v2, data = two_versions
    damage(data / "xyz/c/1/0", "empty")
    with pytest.raises(CorruptChunkError) as info:
        store.open()
    back = pickle.loads(pickle.dumps(info.value))
    assert type(back) is CorruptChunkError and str(back) == str(info.value)
    assert (back.version, back.array, back.chunk, back.rows, back.file) == (v2, "xyz", 1, (64, 128), "c/1/0")
